"""The label-embedded conditional VAE (DESIGN.md point 2 and "The published network").

Encoder: stride-2 stem, residual stages (two k×k convs per block, each conv → SiLU → BatchNorm), flatten,
dense + SiLU, two dense heads for mu and log var. Decoder: two dense layers (SiLU), reshape, BatchNorm,
then nearest ×2 upsampling + k×k conv (SiLU + BatchNorm, the last one sigmoid). With
``label_embedding="layerwise"`` the one-hot label y is concatenated as constant maps before every encoder
stage and every decoder conv, and as a vector before every dense layer; with ``"input"`` only at the
stem and at the decoder's first dense layer (Sohn et al.).

Label maps are views of a (B, L, 1, 1) tensor expanded to (B, L, H, W) (no per-call allocation beyond the
concatenation itself) and take the feature's dtype, so channels_last and bf16 autocast work unchanged.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from cvampose.models.presets import CvaeConfig, preset_config


def _label_maps(y: Tensor, like: Tensor) -> Tensor:
    """y (B, L) as constant maps (B, L, H, W) shaped like ``like`` (a stride-0 view, like's dtype)."""
    return y.to(like.dtype)[:, :, None, None].expand(-1, -1, like.shape[2], like.shape[3])


def _cat_labels(x: Tensor, y: Tensor | None) -> Tensor:
    """Concatenate label maps (or vector) of y to x along channels; x unchanged when y is None."""
    if y is None:
        return x
    if x.dim() == 4:
        return torch.cat((x, _label_maps(y, x)), dim=1)
    return torch.cat((x, y.to(x.dtype)), dim=1)


_PHASE_CACHE: dict[tuple[int, str], Tensor] = {}


def _phase_matrices(k: int, like: Tensor) -> Tensor:
    """A (2, K, k) 0/1 matrices, K = 2·ceil(r/2)+1, r = k//2: A[p, e+R, d+r] = 1 iff floor((p+d)/2) = e,
    i.e. which low-resolution tap a k-tap filter offset d reads after nearest ×2 upsampling, for output
    phase p."""
    key = (k, str(like.device))
    A = _PHASE_CACHE.get(key)
    if A is None:
        r = k // 2
        R = (r + 1) // 2
        A = torch.zeros(2, 2 * R + 1, k)
        for p in range(2):
            for d in range(-r, r + 1):
                A[p, (p + d) // 2 + R, d + r] = 1.0
        A = A.to(like.device)
        _PHASE_CACHE[key] = A
    return A.to(like.dtype)


def upsample_conv(x: Tensor, conv: nn.Conv2d) -> Tensor:
    """Exactly ``conv(F.interpolate(x, scale_factor=2, mode="nearest"))`` for a stride-1, 'same'-padded
    odd-kernel conv, computed at the low resolution: one conv with 4·C_out channels (one filter per
    output phase, its k×k taps summed onto the low-resolution pixels they read) + pixel_shuffle. It never
    materialises the upsampled input and, for k = 5, needs 9/25 of the multiply-adds."""
    w = conv.weight  # (O, C, k, k)
    k = w.shape[-1]
    A = _phase_matrices(k, w)
    K = A.shape[1]
    # W4[o, py, px, c, e, f] = sum_{d,g} A[py, e, d] A[px, f, g] w[o, c, d, g]
    w4 = torch.einsum("ped,qfg,ocdg->opqcef", A, A, w).reshape(w.shape[0] * 4, w.shape[1], K, K)
    b4 = None if conv.bias is None else conv.bias.repeat_interleave(4)
    return F.pixel_shuffle(F.conv2d(x, w4, b4, padding=K // 2), 2)


LOGVAR_MIN, LOGVAR_MAX = -30.0, 10.0


class ConvAct(nn.Module):
    """k×k convolution ('same' padding) → SiLU → BatchNorm, the published layer order."""

    def __init__(self, cin: int, cout: int, k: int, stride: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x: Tensor) -> Tensor:
        return self.bn(F.silu(self.conv(x)))


class ResidualBlock(nn.Module):
    """Two ConvAct layers plus a skip: identity on the first ``feat_channels`` input channels (label
    channels dropped) when the shape is kept, else a strided 1×1 conv + SiLU over the whole input."""

    def __init__(self, cin: int, feat_channels: int, cout: int, k: int, stride: int):
        super().__init__()
        self.feat_channels = feat_channels
        self.conv1 = ConvAct(cin, cout, k, stride)
        self.conv2 = ConvAct(cout, cout, k, 1)
        if stride == 1 and feat_channels == cout:
            self.skip = None
        else:
            self.skip = nn.Conv2d(cin, cout, 1, stride=stride)

    def forward(self, x: Tensor) -> Tensor:
        out = self.conv2(self.conv1(x))
        if self.skip is None:
            skip = x if x.shape[1] == self.feat_channels else x[:, : self.feat_channels]
        else:
            skip = F.silu(self.skip(x))
        return out + skip


class Stage(nn.Module):
    """``blocks`` residual blocks; the first has the stage's stride and may see the label maps."""

    def __init__(self, cin: int, labels: int, cout: int, k: int, stride: int, blocks: int):
        super().__init__()
        self.blocks = nn.ModuleList(
            [ResidualBlock(cin + labels, cin, cout, k, stride)]
            + [ResidualBlock(cout, cout, cout, k, 1) for _ in range(blocks - 1)]
        )

    def forward(self, x: Tensor) -> Tensor:
        for block in self.blocks:
            x = block(x)
        return x


class Encoder(nn.Module):
    """E(x, y) → (mu, logvar), each (B, latent_dim)."""

    def __init__(self, cfg: CvaeConfig):
        super().__init__()
        L = cfg.num_labels
        lw = L if cfg.label_embedding == "layerwise" else 0
        self.layerwise = cfg.label_embedding == "layerwise"
        k = cfg.kernel_size
        self.stem = ConvAct(cfg.image_channels + L, cfg.stem_channels, k, stride=2)
        stages = []
        cin = cfg.stem_channels
        for cout, stride in zip(cfg.stage_channels, cfg.stage_strides):
            stages.append(Stage(cin, lw, cout, k, stride, cfg.blocks_per_stage))
            cin = cout
        self.stages = nn.ModuleList(stages)
        flat = cin * cfg.encoder_output_size**2
        self.dense = nn.Linear(flat + lw, cfg.dense_dim)
        self.fc_mu = nn.Linear(cfg.dense_dim + lw, cfg.latent_dim)
        self.fc_logvar = nn.Linear(cfg.dense_dim + lw, cfg.latent_dim)

    def forward(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        yl = y if self.layerwise else None
        h = self.stem(_cat_labels(x, y))
        for stage in self.stages:
            h = stage(_cat_labels(h, yl))
        h = F.silu(self.dense(_cat_labels(h.flatten(1), yl)))
        h = _cat_labels(h, yl)
        # log sigma^2 is clamped to [-30, 10] (sigma <= 148): a spike beyond it overflowed exp() under bf16 and
        # blew up a demo run (train KL 12,335 in one epoch); healthy codes stay far inside (sigma ~0.5).
        return self.fc_mu(h), self.fc_logvar(h).clamp(LOGVAR_MIN, LOGVAR_MAX)


class Decoder(nn.Module):
    """D(z, y) → recon (B, image_channels, S, S) in [0, 1]."""

    def __init__(self, cfg: CvaeConfig):
        super().__init__()
        L = cfg.num_labels
        lw = L if cfg.label_embedding == "layerwise" else 0
        self.layerwise = cfg.label_embedding == "layerwise"
        self.start_channels = cfg.decoder_start_channels
        self.start_size = cfg.decoder_start_size
        k = cfg.kernel_size
        self.dense1 = nn.Linear(cfg.latent_dim + L, cfg.decoder_dense_dim)
        self.dense2 = nn.Linear(cfg.decoder_dense_dim + lw, self.start_channels * self.start_size**2)
        self.bn = nn.BatchNorm2d(self.start_channels)
        convs = []
        cin = self.start_channels
        for cout in cfg.decoder_channels:
            convs.append(ConvAct(cin + lw, cout, k))
            cin = cout
        self.convs = nn.ModuleList(convs)
        self.out = nn.Conv2d(cin + lw, cfg.image_channels, k, padding=k // 2)
        self.phase_conv = True
        """Compute each nearest ×2 + conv exactly at the low resolution (:func:`upsample_conv`); False
        runs the layers literally as published (same weights, same function, more FLOPs and memory)."""

    def forward(self, z: Tensor, y: Tensor) -> Tensor:
        yl = y if self.layerwise else None
        h = F.silu(self.dense1(_cat_labels(z, y)))
        h = F.silu(self.dense2(_cat_labels(h, yl)))
        h = self.bn(h.view(h.shape[0], self.start_channels, self.start_size, self.start_size))
        if self.phase_conv:
            # label maps are constant, so upsample(cat(h, maps)) == cat(upsample(h), maps): concatenate
            # at the low resolution and let upsample_conv do the rest.
            for layer in self.convs:
                h = layer.bn(F.silu(upsample_conv(_cat_labels(h, yl), layer.conv)))
            return torch.sigmoid(upsample_conv(_cat_labels(h, yl), self.out))
        for layer in self.convs:
            h = layer(_cat_labels(F.interpolate(h, scale_factor=2.0, mode="nearest"), yl))
        h = _cat_labels(F.interpolate(h, scale_factor=2.0, mode="nearest"), yl)
        return torch.sigmoid(self.out(h))


class Cvae(nn.Module):
    """The label-embedded CVAE; ``Cvae(config)`` or ``Cvae(asdict(config))`` builds the same module."""

    def __init__(self, config: CvaeConfig | Mapping[str, Any]):
        super().__init__()
        if not isinstance(config, CvaeConfig):
            config = CvaeConfig.from_dict(config)
        self.config = dataclasses.replace(config)
        self.encoder = Encoder(self.config)
        self.decoder = Decoder(self.config)

    def _check(self, x: Tensor, y: Tensor) -> None:
        c = self.config
        if y.dim() != 2 or y.shape[1] != c.num_labels:
            raise ValueError(f"y: expected one-hot labels (B, {c.num_labels}), got {tuple(y.shape)}")
        if x is not None and (x.dim() != 4 or tuple(x.shape[1:]) != (c.image_channels, c.input_size, c.input_size)):
            raise ValueError(
                f"x: expected (B, {c.image_channels}, {c.input_size}, {c.input_size}), got {tuple(x.shape)}"
            )

    def encode(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        """x (B, 3, S, S) in [0, 1], y (B, L) one-hot → (mu, logvar), each (B, latent_dim)."""
        self._check(x, y)
        return self.encoder(x, y)

    def decode(self, z: Tensor, y: Tensor) -> Tensor:
        """z (B, latent_dim), y (B, L) → reconstruction (B, 3, S, S) in [0, 1] (sigmoid)."""
        self._check(None, y)
        return self.decoder(z, y)

    @staticmethod
    def reparameterize(mu: Tensor, logvar: Tensor) -> Tensor:
        """z = mu + sigma * eps, eps ~ N(0, I)."""
        return mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)

    def forward(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """→ (recon, mu, logvar). Decodes a reparameterised sample in training mode and mu in eval mode
        (so validation is deterministic)."""
        mu, logvar = self.encode(x, y)
        z = self.reparameterize(mu, logvar) if self.training else mu
        return self.decode(z, y), mu, logvar


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters (BatchNorm running stats excluded)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def build_cvae(preset: str, num_labels: int, **overrides: Any):
    """Build the Cvae of a named preset (``paper``, ``compact``, ``smoke``) for ``num_labels`` objects.

    ``overrides`` replace CvaeConfig fields (e.g. ``latent_dim=128, label_embedding="input"``); None
    values are ignored so CLI flags can be passed through unchanged.
    """
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return Cvae(preset_config(preset, num_labels, **overrides))
