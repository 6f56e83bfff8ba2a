"""``cvampose train cvae|heads``: train the CVAE on a crop store, then the pose heads on its latents.

The settings flags are generated from :class:`cvampose.train.config.CvaeTrainSettings` and
:class:`~cvampose.train.config.HeadsTrainSettings` (see :mod:`cvampose.settings`); ``--recipe`` picks the
values of a shipped recipe, ``--config`` those of a file, and typed flags win over both. Where files go and
how the run runs (STORE, RUN, ``--out``, ``--heads``, ``--resume``, ``--device``, ``--threads``,
``--loader-workers``, ``--quiet``) are plain arguments, not settings: no recipe names them.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from cvampose.devices import add_device_argument, resolve_device
from cvampose.errors import CvamInputError
from cvampose.recipes import load_recipe
from cvampose.settings_cli import add_stage_arguments, print_config, stage_settings
from cvampose.threads import (
    PER_CORE,
    add_threads_argument,
    check_count,
    configure_threads,
    count_range_text,
    most_per_machine,
)
from cvampose.train.config import CvaeTrainSettings, HeadsTrainSettings, check_resume

_CVAE_EXAMPLE = """Example: cvampose train cvae demo_out/store --out demo_out/run --epochs 30
As published (GPU): cvampose train cvae STORE --out RUN --recipe paper --device cuda --bf16
Continue a killed run: cvampose train cvae --out RUN --resume   (STORE: the run's own)

Several processes: torchrun --nproc_per_node 2 -m cvampose train cvae STORE --out RUN
(--batch-size is the global batch, split over the processes; only rank 0 writes files).
A NUMBER flag whose default is none takes `none` too (e.g. --grad-clip none)."""

_HEADS_EXAMPLE = ("Example: cvampose train heads demo_out/run   (the default recipe, cpu)\n"
                  "As published: cvampose train heads RUN --recipe paper\n"
                  "The label ablation beside the run's heads: cvampose train heads RUN --no-labels --heads heads-nolabels")


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``train cvae`` and ``train heads``."""
    p = sub.add_parser(
        "train",
        help="train the CVAE (train cvae) and then the pose heads (train heads)",
        description="Train the label-embedded CVAE on a crop store, then the rotation/centre/distance heads "
        "on its latent codes. Both follow the paper's schedule (AdamW, ReduceLROnPlateau, early stopping).",
        epilog="Example: cvampose train cvae STORE --out RUN && cvampose train heads RUN",
    )
    tsub = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    c = tsub.add_parser(
        "cvae",
        usage="%(prog)s STORE --out RUN [--resume] [--device DEV] [--threads N] [--loader-workers N] [--quiet] "
        "[--recipe NAME] [--config FILE] [--print-config] [settings ...]",
        help="train the CVAE and extract latents",
        description="Train the CVAE of a preset on STORE/train (validated on STORE/val) into the run folder RUN, "
        "then write the latent codes of every store split to RUN/latents/. The settings (recipe < --config < "
        "flags) go to RUN/config.json.",
        epilog=_CVAE_EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    c.add_argument("store", metavar="STORE", nargs="?",
                   help="crop store (with train/ and val/, optionally test/; with --resume: the run's by default)")
    c.add_argument("--out", metavar="RUN", help="run folder to write (required)")
    c.add_argument("--resume", action="store_true", help="continue the run in --out after a kill (same settings)")
    add_device_argument(c)
    add_threads_argument(c, help="torch CPU threads (default: every available core, or OMP_NUM_THREADS; with "
                         "--resume: the run's); recorded in RUN/config.json")
    c.add_argument("--loader-workers", type=int, default=None, metavar="N",
                   help="DataLoader worker processes (default: 0, the batches are cut in this process; with "
                   f"--resume: the run's) {count_range_text(0)}")
    c.add_argument("--quiet", action="store_true", help="no progress bars or epoch lines")
    add_stage_arguments(c, CvaeTrainSettings, "train_cvae")
    c.set_defaults(func=run)
    h = tsub.add_parser(
        "heads",
        usage="%(prog)s RUN [--heads NAME] [--device DEV] [--threads N] [--quiet] [--recipe NAME] [--config FILE] "
        "[--print-config] [settings ...]",
        help="train the rotation, centre and distance heads on a run's latents",
        description="Train the three label-embedded MLP heads on RUN/latents/train.safetensors, validated on the "
        "val latents, with L1 losses (rotation: between matrices). Writes RUN/HEADS/model.safetensors, "
        "config.json and metrics.csv (HEADS: --heads, default heads).",
        epilog=_HEADS_EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    h.add_argument("run", metavar="RUN", nargs="?", help="run folder written by `cvampose train cvae` (required)")
    h.add_argument("--heads", default="heads", metavar="NAME",
                   help="the heads folder to write inside RUN (default: heads); predict, export read it by this name")
    add_device_argument(h)
    add_threads_argument(h, help="torch CPU threads (default: every available core, or OMP_NUM_THREADS); "
                         "recorded in RUN/HEADS/config.json")
    h.add_argument("--quiet", action="store_true", help="no progress bars or epoch lines")
    add_stage_arguments(h, HeadsTrainSettings, "train_heads")
    h.set_defaults(func=run)


def _saved_run(args: argparse.Namespace) -> dict | None:
    """With ``--resume --out RUN`` and RUN/config.json there: the run's record (store, ``train``, ...)."""
    if not (args.resume and args.out):
        return None
    from cvampose.run.folder import Run  # local: numpy, not when the CLI builds its parser

    run = Run(args.out)
    if not run.config_path.is_file():
        return None
    saved = run.config.values
    if not isinstance(saved.get("train", {}), dict):
        raise CvamInputError(run.config_path, "train", "expected a JSON object")
    return saved


def resolve_cvae(args: argparse.Namespace):
    """The CvaeTrainSettings of a parsed ``train cvae`` command (a resumed run's saved ones under its flags)."""
    saved = _saved_run(args)
    return stage_settings(args, CvaeTrainSettings, "train_cvae", base=saved.get("train") if saved else None)


def resolve_heads(args: argparse.Namespace):
    """The HeadsTrainSettings of a parsed ``train heads`` command."""
    return stage_settings(args, HeadsTrainSettings, "train_heads")


def _required(value, flag: str, what: str):
    if not value:
        raise CvamInputError(None, flag, f"is required ({what})")
    return value


def run(args: argparse.Namespace) -> int:
    """Train what ``args.what`` names (or print its settings with ``--print-config``)."""
    if args.what == "cvae":
        settings = resolve_cvae(args)  # checked, --print-config or not (cvampose.settings_cli.resolve_settings)
        _check_run_options(args)
        if args.print_config:
            print_config(settings, "train cvae", args.recipe)
            return 0
        return _run_cvae(args, settings)
    settings = resolve_heads(args)
    _check_run_options(args)
    if args.print_config:
        print_config(settings, "train heads", args.recipe)
        return 0
    return _run_heads(args, settings)


def _check_run_options(args: argparse.Namespace) -> None:
    """The run-time flags as the command would refuse them, checked before ``--print-config`` prints: the
    thread and loader-worker counts, the device, the heads name, and a ``--resume`` of no run."""
    from cvampose.run.folder import Run, heads_name  # local: numpy, not when the CLI builds its parser

    if args.threads is not None:
        check_count(args.threads, "--threads")
    resolve_device(args.device)
    if args.what == "heads":
        heads_name(args.heads)
        return
    if args.loader_workers is not None:
        check_count(args.loader_workers, "--loader-workers", low=0)
    if args.resume and args.out and not Run(args.out).config_path.is_file():
        raise CvamInputError(Path(args.out), "--resume", "holds no run to resume (no config.json): drop --resume "
                             "to start a run there")


def _run_cvae(args: argparse.Namespace, settings) -> int:
    # local: numpy, not when the CLI builds its parser
    from cvampose.checks import check_output_dir
    from cvampose.run.folder import Run

    out = _required(args.out, "--out", "the run folder to write")
    saved = _saved_run(args)
    store = _required(args.store or (saved or {}).get("store"), "STORE", "the crop store to train on")
    settings.validate()
    recorded = (saved or {}).get("train", {})
    if saved is not None:
        check_resume(saved, settings, store, Run(out).config_path)
    loader_workers = args.loader_workers if args.loader_workers is not None else recorded.get("loader_workers", 0)
    if args.loader_workers is None and isinstance(loader_workers, int) and loader_workers > most_per_machine():
        # the run's own count, from a larger machine: the batches are the same with any count
        logging.getLogger("cvampose").warning("%d loader workers recorded, %d here (%d per core)", loader_workers,
                                              most_per_machine(), PER_CORE)
        loader_workers = most_per_machine()
    check_count(loader_workers, "--loader-workers", low=0)
    check_output_dir(out, "--out", inputs=(store,))
    resolve_device(args.device)  # refused before any work
    # a resumed run keeps its thread count (another count sums in another order), unless --threads says
    threads = configure_threads(args.threads) if args.threads is not None else \
        configure_threads(recorded.get("threads"), recorded=True)
    # local: torch loads when the command runs (not when the CLI builds its parser), after the checks
    from cvampose.train.cvae import train_cvae

    summary = train_cvae(settings, store, out, resume=args.resume, device=args.device, threads=threads,
                         loader_workers=loader_workers, progress=not args.quiet,
                         recipe=load_recipe(args.recipe).identity())  # the default recipe's too
    if not args.quiet:
        print(f"cvae: {summary['epochs']} epochs ({summary['stop_reason']}), best val loss "
              f"{summary['best_val_loss']:.6g} at epoch {summary['best_epoch']}; latents {summary['latents']}; "
              f"run folder {out}")
    return 0


def _run_heads(args: argparse.Namespace, settings) -> int:
    # local: numpy, not when the CLI builds its parser
    from cvampose.checks import check_output_dir
    from cvampose.run.folder import Run, heads_name

    run_dir = _required(args.run, "RUN", "the run folder written by `cvampose train cvae`")
    settings.validate()
    name = heads_name(args.heads)
    check_output_dir(Run(run_dir).heads_dir(name), "--heads")
    resolve_device(args.device)
    threads = configure_threads(args.threads)
    # local: torch loads when the command runs (not when the CLI builds its parser), after the checks
    from cvampose.train.heads import train_heads

    summary = train_heads(settings, run_dir, name, device=args.device, threads=threads, progress=not args.quiet)
    if not args.quiet:
        parts = ", ".join(f"{k}: {v['epochs']} epochs, val {v['best_val']:.4g}" for k, v in summary["heads"].items())
        print(f"heads ({name}): {parts}; {summary['seconds']:.1f} s")
    return 0
