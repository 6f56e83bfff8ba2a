"""``cvampose train cvae|heads``: train the CVAE on a crop store, then the pose heads on its latents.

The flags are generated from :class:`cvampose.train.config.CvaeTrainSettings` and
:class:`~cvampose.train.config.HeadsTrainSettings` (see :mod:`cvampose.settings`); ``--recipe`` picks the
values of a shipped recipe, ``--config`` those of a file, and typed flags win over both.
"""

from __future__ import annotations

import argparse
from pathlib import Path

_CVAE_EXAMPLE = """Example: cvampose train cvae --store demo_out/store --out demo_out/run --epochs 30
As published (GPU): cvampose train cvae --store STORE --out RUN --recipe paper --device cuda --bf16

Several processes: torchrun --nproc_per_node 2 -m cvampose train cvae --store STORE --out RUN
(--batch-size is the global batch, split over the processes; only rank 0 writes files).
A NUMBER flag whose default is none takes `none` too (e.g. --grad-clip none)."""

_HEADS_EXAMPLE = ("Example: cvampose train heads --run demo_out/run   (the default recipe, cpu)\n"
                  "As published: cvampose train heads --run RUN --recipe paper")


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``train cvae`` and ``train heads``."""
    from cvampose.settings import add_stage_arguments
    from cvampose.train.config import CvaeTrainSettings, HeadsTrainSettings

    p = sub.add_parser(
        "train",
        help="train the CVAE (train cvae) and then the pose heads (train heads)",
        description="Train the label-embedded CVAE on a crop store, then the rotation/centre/distance heads "
        "on its latent codes. Both follow the paper's schedule (AdamW, ReduceLROnPlateau, early stopping).",
        epilog="Example: cvampose train cvae --store STORE --out RUN && cvampose train heads --run RUN",
    )
    tsub = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    c = tsub.add_parser(
        "cvae",
        help="train the CVAE and extract latents",
        description="Train the CVAE of a preset on STORE/train (validated on STORE/val) into the run folder RUN, "
        "then write the latent codes of every store split to RUN/latents/. The settings (recipe < --config < "
        "flags) go to RUN/config.json.",
        epilog=_CVAE_EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_stage_arguments(c, CvaeTrainSettings, "train_cvae")
    c.set_defaults(func=run)
    h = tsub.add_parser(
        "heads",
        help="train the rotation, centre and distance heads on a run's latents",
        description="Train the three label-embedded MLP heads on RUN/latents/train.safetensors, validated on the "
        "val latents, with L1 losses (rotation: between matrices). Writes RUN/<out-name>/model.safetensors, "
        "config.json and metrics.csv.",
        epilog=_HEADS_EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_stage_arguments(h, HeadsTrainSettings, "train_heads")
    h.set_defaults(func=run)


def resolve_cvae(args: argparse.Namespace):
    """The CvaeTrainSettings of a parsed ``train cvae`` command (a resumed run's saved ones under its flags)."""
    from cvampose.settings import stage_settings
    from cvampose.train.config import CvaeTrainSettings

    return stage_settings(args, CvaeTrainSettings, "train_cvae", base=_resumed_settings(args))


def _resumed_settings(args: argparse.Namespace) -> dict | None:
    """With ``--resume --out RUN`` typed and RUN/config.json there: the run's saved ``train`` settings."""
    from cvampose.settings import explicit_values
    from cvampose.train.config import CvaeTrainSettings

    typed = explicit_values(args, CvaeTrainSettings)
    if not (typed.get("resume") and typed.get("out") and (Path(typed["out"]) / "config.json").is_file()):
        return None
    from cvampose.errors import CvamInputError
    from cvampose.fileio import read_json

    saved = read_json(Path(typed["out"]) / "config.json").get("train", {})
    if not isinstance(saved, dict):
        raise CvamInputError(Path(typed["out"]) / "config.json", "train", "expected a JSON object")
    return {k: v for k, v in saved.items() if k not in ("resume", "world_size", "quiet")}


def resolve_heads(args: argparse.Namespace):
    """The HeadsTrainSettings of a parsed ``train heads`` command."""
    from cvampose.settings import stage_settings
    from cvampose.train.config import HeadsTrainSettings

    return stage_settings(args, HeadsTrainSettings, "train_heads")


def _auto_threads(settings) -> None:
    """Without --threads, a CPU run takes every available core (passive waits; :mod:`cvampose.threads`); the
    count is recorded with the settings, so --resume continues with the same one."""
    if settings.threads is None and settings.device != "cuda":
        from cvampose.threads import default_threads

        settings.threads = default_threads()


def _require(settings, names: tuple[str, ...]) -> None:
    from cvampose.errors import CvamInputError

    for name in names:
        if not getattr(settings, name):
            raise CvamInputError(None, name, f"--{name} is required (as a flag or in --config)")


def run(args: argparse.Namespace) -> int:
    """Train what ``args.what`` names (or print its settings with ``--print-config``)."""
    from cvampose.checks import check_output_dir
    from cvampose.settings import print_config
    from cvampose.train.config import check_resume

    if args.what == "cvae":
        settings = resolve_cvae(args)
        if args.print_config:
            print_config(settings, "train cvae", args.recipe)
            return 0
        _require(settings, ("store", "out"))
        settings.validate()
        base = _resumed_settings(args)
        if base is not None:
            check_resume(base, settings, Path(settings.out) / "config.json")
        check_output_dir(settings.out, "--out", inputs=(settings.store,))
        _auto_threads(settings)
        from cvampose.recipes import load_recipe
        from cvampose.train.cvae import train_cvae

        summary = train_cvae(settings, recipe=load_recipe(args.recipe).identity())  # the default one too
        if not settings.quiet:
            print(f"cvae: {summary['epochs']} epochs ({summary['stop_reason']}), best val loss "
                  f"{summary['best_val_loss']:.6g} at epoch {summary['best_epoch']}; latents {summary['latents']}; "
                  f"run folder {settings.out}")
        return 0
    settings = resolve_heads(args)
    if args.print_config:
        print_config(settings, "train heads", args.recipe)
        return 0
    _require(settings, ("run",))
    settings.validate()
    check_output_dir(Path(settings.run) / settings.out_name, "--out-name")
    _auto_threads(settings)
    from cvampose.train.heads import train_heads

    summary = train_heads(settings)
    if not settings.quiet:
        parts = ", ".join(f"{k}: {v['epochs']} epochs, val {v['best_val']:.4g}" for k, v in summary["heads"].items())
        print(f"heads ({settings.out_name}): {parts}; {summary['seconds']:.1f} s")
    return 0
