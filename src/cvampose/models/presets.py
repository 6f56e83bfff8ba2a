"""CVAE configuration and named presets (`paper`, `compact`, `smoke`).

`CvaeConfig` holds every number that shapes the network, so ``Cvae(dataclasses.asdict(config))`` (e.g.
read back from a run's ``config.json``) rebuilds the identical module. The ``paper`` preset is exactly
the published network (DESIGN.md, "The published network"): 94.2 M parameters with 8 labels, 33.1 GFLOP
for the encoder and 46.4 GFLOP for a full forward pass per 128×128 crop.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

LABEL_EMBEDDINGS = ("layerwise", "input")


@dataclass
class CvaeConfig:
    """The shape of one label-embedded CVAE (encoder E(x, y), decoder D(z, y))."""

    input_size: int = 128
    """Side of the square input crop and of the reconstruction, pixels."""
    num_labels: int = 8
    """L, the number of objects: the one-hot label has L entries and adds L label-map channels."""
    latent_dim: int = 256
    """n, the size of mu, log var and z."""
    label_embedding: str = "layerwise"
    """'layerwise' (paper: label maps/vector before every encoder stage, decoder conv and dense layer) or
    'input' (Sohn et al.'s original CVAE: label only at the first layer of the encoder and of the decoder)."""
    kernel_size: int = 5
    """Side of every (non-skip) convolution kernel; odd, 'same' padding."""
    image_channels: int = 3
    """Channels of the input crop and of the reconstruction (RGB)."""
    stem_channels: int = 128
    """Output channels of the stride-2 stem convolution."""
    stage_channels: tuple[int, ...] = (128, 256, 256, 512, 512)
    """Output channels of each residual stage of the encoder."""
    stage_strides: tuple[int, ...] = (1, 2, 2, 2, 2)
    """Stride of the first block of each stage (the others have stride 1)."""
    blocks_per_stage: int = 2
    """Residual blocks (two convolutions each) per stage."""
    dense_dim: int = 1024
    """Width of the encoder's hidden dense layer (flatten → dense_dim → mu, log var)."""
    decoder_dense_dim: int = 1024
    """Width of the decoder's first dense layer (z → decoder_dense_dim → start map)."""
    decoder_start_channels: int = 512
    """Channels of the decoder's reshaped start map (its side is input_size / 2**(len(decoder_channels)+1))."""
    decoder_channels: tuple[int, ...] = (512, 256, 256, 128)
    """Output channels of the decoder's upsample+conv layers before the last one (which outputs
    image_channels through a sigmoid)."""

    def __post_init__(self) -> None:
        # JSON gives lists; keep tuples so asdict → JSON → CvaeConfig round-trips to an equal config.
        self.stage_channels = tuple(int(c) for c in self.stage_channels)
        self.stage_strides = tuple(int(s) for s in self.stage_strides)
        self.decoder_channels = tuple(int(c) for c in self.decoder_channels)
        self.validate()

    # --- derived sizes ---------------------------------------------------------------------------
    @property
    def encoder_output_size(self) -> int:
        """Side of the encoder's last feature map (stem stride 2, then each stage's stride)."""
        size = self.input_size // 2
        for s in self.stage_strides:
            size //= s
        return size

    @property
    def decoder_start_size(self) -> int:
        """Side of the decoder's reshaped start map (one nearest ×2 per decoder conv)."""
        return self.input_size // 2 ** (len(self.decoder_channels) + 1)

    def validate(self) -> None:
        """Raise ValueError naming the field when the numbers do not make a consistent network."""

        def bad(name: str, problem: str) -> None:
            raise ValueError(f"{name}: {problem}")

        for name in ("input_size", "num_labels", "latent_dim", "kernel_size", "image_channels",
                     "stem_channels", "blocks_per_stage", "dense_dim", "decoder_dense_dim",
                     "decoder_start_channels"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                bad(name, f"must be a positive integer, got {v!r}")
        if self.label_embedding not in LABEL_EMBEDDINGS:
            bad("label_embedding", f"must be one of {', '.join(LABEL_EMBEDDINGS)}, got {self.label_embedding!r}")
        if self.kernel_size % 2 != 1:
            bad("kernel_size", f"must be odd ('same' padding), got {self.kernel_size}")
        if not self.stage_channels:
            bad("stage_channels", "needs at least one stage")
        if len(self.stage_strides) != len(self.stage_channels):
            bad("stage_strides", f"needs one stride per stage ({len(self.stage_channels)}), got "
                f"{len(self.stage_strides)}")
        if any(s not in (1, 2) for s in self.stage_strides):
            bad("stage_strides", f"each stride must be 1 or 2, got {self.stage_strides}")
        if any(c < 1 for c in self.stage_channels + self.decoder_channels):
            bad("stage_channels", "channel counts must be positive")
        down = 2 * 2 ** sum(1 for s in self.stage_strides if s == 2)
        if self.input_size % down:
            bad("input_size", f"must be divisible by {down} (the encoder's total stride), got {self.input_size}")
        up = 2 ** (len(self.decoder_channels) + 1)
        if self.input_size % up:
            bad("input_size", f"must be divisible by {up} (the decoder's total upsampling), got {self.input_size}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists); ``CvaeConfig(**d)`` reads it back."""
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "CvaeConfig":
        """Build from a (JSON) dict; an unknown key raises ValueError naming it."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown CVAE config field (known: {', '.join(sorted(names))})")
        return cls(**dict(d))


# The published network (DESIGN.md). 128×128 input, 5 residual stages, 5×5 kernels.
_PAPER = dict(
    input_size=128, latent_dim=256, label_embedding="layerwise", kernel_size=5, stem_channels=128,
    stage_channels=(128, 256, 256, 512, 512), stage_strides=(1, 2, 2, 2, 2), blocks_per_stage=2,
    dense_dim=1024, decoder_dense_dim=1024, decoder_start_channels=512, decoder_channels=(512, 256, 256, 128),
)

# The same design at 64×64 for 2 CPU cores, chosen by measurement (see the models/ commit log and
# benchmarks): stem stride 2 + 3 strided stages = 4 downsampling levels to a 4×4×128 map, 4 nearest ×2
# upsampling levels back, 3×3 kernels, one block per stage. Training at batch 128 on 2 threads is
# dominated by per-layer overhead (BN, SiLU, small-channel conv backward), not FLOPs, so halving the widths
# below these bought only ~15 % more crops/s. 2.95 M parameters with 8 labels; 0.030 GFLOP per crop for
# the encoder, 0.070 for a full forward pass layer by layer as published.
_COMPACT = dict(
    input_size=64, latent_dim=256, label_embedding="layerwise", kernel_size=3, stem_channels=16,
    stage_channels=(32, 64, 128), stage_strides=(2, 2, 2), blocks_per_stage=1,
    dense_dim=512, decoder_dense_dim=512, decoder_start_channels=128, decoder_channels=(64, 32, 16),
)

# Tiny, for tests: milliseconds per step.
_SMOKE = dict(
    input_size=16, latent_dim=8, label_embedding="layerwise", kernel_size=3, stem_channels=4,
    stage_channels=(4, 8), stage_strides=(1, 2), blocks_per_stage=1,
    dense_dim=16, decoder_dense_dim=16, decoder_start_channels=8, decoder_channels=(8,),
)

PRESETS: dict[str, dict[str, Any]] = {"paper": _PAPER, "compact": _COMPACT, "smoke": _SMOKE}
"""Named presets: field values of CvaeConfig (num_labels comes from the data)."""


def preset_config(preset: str, num_labels: int, **overrides: Any) -> CvaeConfig:
    """The CvaeConfig of a named preset with ``num_labels`` and any field overrides.

    An unknown preset or field raises ValueError naming it (the CLI wraps it in CvamInputError).
    """
    if preset not in PRESETS:
        raise ValueError(f"preset: unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    names = {f.name for f in dataclasses.fields(CvaeConfig)}
    for key in overrides:
        if key not in names:
            raise ValueError(f"{key}: unknown CVAE config field (known: {', '.join(sorted(names))})")
    values = dict(PRESETS[preset])
    values["num_labels"] = num_labels
    values.update({k: v for k, v in overrides.items()})
    return CvaeConfig(**values)


__all__ = ["CvaeConfig", "PRESETS", "LABEL_EMBEDDINGS", "preset_config"]
