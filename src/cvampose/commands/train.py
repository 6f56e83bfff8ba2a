"""``cvampose train cvae|heads``: train the CVAE on a crop store, then the pose heads on its latents."""

from __future__ import annotations

import argparse

_CVAE_EXAMPLE = """Example: cvampose train cvae --store demo_out/store --out demo_out/run --preset compact --epochs 30

Several processes: torchrun --nproc_per_node 2 -m cvampose train cvae --store STORE --out RUN
(--batch-size is the global batch, split over the processes; only rank 0 writes files)."""

_HEADS_EXAMPLE = ("Example: cvampose train heads --run demo_out/run --epochs 200\n"
                  "As published (small heads, full batch): cvampose train heads --run RUN --batch-size 0 "
                  "--rotation-hidden 128,64,32,16 --translation-hidden 128,64,32,16,8,4 --epochs 2000")


def add_parser(sub: argparse._SubParsersAction) -> None:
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
        "then write the latent codes of every store split to RUN/latents/. A JSON --config file may give any "
        "flag (keys are flag names); flags typed explicitly win. The merged settings go to RUN/config.json.",
        epilog=_CVAE_EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    # Defaults are None so that explicitly typed flags can be told apart from config-file values.
    c.add_argument("--store", help="crop store root (with train/ and val/, optionally test/)")
    c.add_argument("--out", help="run folder to write")
    c.add_argument("--preset", choices=["compact", "paper", "smoke"], help="CVAE preset (default compact)")
    c.add_argument("--epochs", type=int, help="epoch cap (default: compact 30, paper 1000, smoke 3)")
    c.add_argument("--alpha", type=float, help="KL weight of the ELBO (default 0.1)")
    c.add_argument("--latent-dim", type=int, help="latent size n (default: the preset's, 256)")
    c.add_argument("--label-embedding", choices=["layerwise", "input"],
                   help="layerwise (paper) or input (original CVAE)")
    c.add_argument("--device", choices=["cpu", "cuda"], help="compute device (default: cuda if available)")
    c.add_argument("--batch-size", type=int, help="global batch size (default 128)")
    c.add_argument("--lr", type=float, help="learning rate (default 1e-4)")
    c.add_argument("--workers", type=int, help="DataLoader worker processes (default 0)")
    c.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None, help="bfloat16 autocast")
    c.add_argument("--augment", action=argparse.BooleanOptionalAction, default=None,
                   help="augment training inputs (default on)")
    c.add_argument("--resume", action="store_true", default=None, help="continue the run in --out after a kill")
    c.add_argument("--lr-schedule", choices=["plateau", "cosine"],
                   help="plateau (default, published): ReduceLROnPlateau on the val loss; cosine: half-cosine decay "
                   "from --lr to 1e-6 at the --epochs cap (for a fixed, short budget)")
    c.add_argument("--patience", type=int, help="ReduceLROnPlateau patience in epochs (default 50)")
    c.add_argument("--early-stop", type=int, help="early-stop window once lr is minimal (default 50)")
    c.add_argument("--bootstrap", type=float, help="fraction of largest pixel errors in the training loss (0.25)")
    c.add_argument("--grad-clip", type=float, metavar="NORM",
                   help="clip the global gradient norm to NORM (default off; the demo uses 1000, ~3x the compact "
                   "preset's typical norm late in training)")
    c.add_argument("--pose-weight", type=float, metavar="W",
                   help="train small pose heads on mu with the CVAE and add W x their L1 loss (default 0: the "
                   "published two-stage method)")
    c.add_argument("--jitter-shift", type=float, metavar="S",
                   help="move each training box's centre by N(0, S x its side) (default 0; needs a store made with "
                   "preprocess --context); match S to the detector's box error")
    c.add_argument("--jitter-scale", type=float, metavar="S",
                   help="scale each training box's sides by exp(N(0, S)) (default 0; needs --context crops)")
    c.add_argument("--seed", type=int, help="random seed (default 0)")
    c.add_argument("--threads", type=int, help="torch CPU threads (default: one per core that is free at the "
                   "start, so that a busy neighbour process does not stall every layer)")
    c.add_argument("--config", help="JSON file of settings (keys are flag names)")
    c.add_argument("--quiet", action="store_true", default=None, help="no progress bars or epoch lines")
    c.set_defaults(func=run)

    h = tsub.add_parser(
        "heads",
        help="train the rotation, centre and distance heads on a run's latents",
        description="Train the three label-embedded MLP heads (minibatches of 1024 by default; --batch-size 0: "
        "the whole training set in one step, as published) on RUN/latents/train.safetensors, validated on the "
        "val latents, with L1 losses (rotation: between matrices). Writes RUN/<out-name>/model.safetensors, "
        "config.json and metrics.csv.",
        epilog=_HEADS_EXAMPLE,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    h.add_argument("--run", help="run folder written by `cvampose train cvae`")
    h.add_argument("--no-labels", action="store_true", default=None, help="heads without the label input (ablation)")
    h.add_argument("--epochs", type=int, help="epoch cap per head (default 200)")
    h.add_argument("--batch-size", type=int, help="rows per step (default 1024; 0 = full batch, as published)")
    h.add_argument("--rotation-hidden", help="hidden widths of the rotation head (default 512,256,128,64; "
                   "published 128,64,32,16)")
    h.add_argument("--translation-hidden", help="hidden widths of the centre and distance heads (default "
                   "512,256,128,64,32,16; published 128,64,32,16,8,4)")
    h.add_argument("--coding", choices=["normalized", "paper"], help="bbox/target coding (default normalized)")
    h.add_argument("--rotation-loss", choices=["symmetric", "l1"],
                   help="symmetric (default): L1 to the closest symmetric equivalent of the GT rotation, "
                   "symmetries from the store's source models_info.json; l1: the published plain L1")
    h.add_argument("--rotation-frame", choices=["allocentric", "camera"],
                   help="allocentric (default): the rotation head predicts R relative to the viewing ray through "
                   "the box centre, which is what the crop shows; camera: R_m2c as published")
    h.add_argument("--latent-sampling", choices=["posterior", "mean"],
                   help="posterior (default): train on one draw z = mu + sigma*eps per crop and epoch (predict from "
                   "mu); mean: train on mu as published")
    h.add_argument("--out-name", help="sub-folder of RUN for these heads (default heads)")
    h.add_argument("--device", choices=["cpu", "cuda"], help="compute device (default: cuda if available)")
    h.add_argument("--lr", type=float, help="learning rate (default 3e-3)")
    h.add_argument("--patience", type=int, help="ReduceLROnPlateau patience in epochs (default 20; full batch 500)")
    h.add_argument("--early-stop", type=int, help="early-stop window once lr is minimal (default 40; full batch 1000)")
    h.add_argument("--seed", type=int, help="random seed (default 0)")
    h.add_argument("--threads", type=int, help="torch CPU threads (default: one per core that is free at the start)")
    h.add_argument("--config", help="JSON file of settings (keys are flag names)")
    h.add_argument("--quiet", action="store_true", default=None, help="no progress bars or epoch lines")
    h.set_defaults(func=run)


def _explicit(args: argparse.Namespace, skip=("func", "command", "what", "config")) -> dict:
    return {k: v for k, v in vars(args).items() if k not in skip and v is not None}


def _auto_threads(settings) -> None:
    """Without --threads, a CPU run takes one thread per free core, measured now (:mod:`cvampose.threads`);
    the count is recorded with the settings, so --resume continues with the same one."""
    if settings.threads is None and settings.device != "cuda":
        from cvampose.threads import choose_threads, free_cores

        settings.threads = choose_threads(free=free_cores())


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cvampose.errors import CvamInputError
    from cvampose.checks import check_output_dir
    from cvampose.train.config import CvaeTrainSettings, HeadsTrainSettings, check_resume, merge_settings

    explicit = _explicit(args)
    if args.what == "cvae":
        base = None
        if explicit.get("resume") and explicit.get("out") and (Path(explicit["out"]) / "config.json").is_file():
            from cvampose.fileio import read_json

            saved = read_json(Path(explicit["out"]) / "config.json").get("train", {})
            base = {k: v for k, v in saved.items() if k not in ("resume", "world_size", "quiet")}
        settings = merge_settings(CvaeTrainSettings, explicit, args.config, base=base)
        for name in ("store", "out"):
            if not getattr(settings, name):
                raise CvamInputError(None, name, f"--{name} is required (as a flag or in --config)")
        settings.validate()
        if base is not None:
            check_resume(base, settings, Path(explicit["out"]) / "config.json")
        check_output_dir(settings.out, "--out", inputs=(settings.store,))
        _auto_threads(settings)
        from cvampose.train.cvae import train_cvae

        summary = train_cvae(settings)
        if not settings.quiet:
            print(f"cvae: {summary['epochs']} epochs ({summary['stop_reason']}), best val loss "
                  f"{summary['best_val_loss']:.6g} at epoch {summary['best_epoch']}; latents {summary['latents']}; "
                  f"run folder {settings.out}")
        return 0
    settings = merge_settings(HeadsTrainSettings, explicit, args.config)
    if not settings.run:
        raise CvamInputError(None, "run", "--run is required (as a flag or in --config)")
    settings.validate()
    check_output_dir(Path(settings.run) / settings.out_name, "--out-name")
    _auto_threads(settings)
    from cvampose.train.heads import train_heads

    summary = train_heads(settings)
    if not settings.quiet:
        parts = ", ".join(f"{k}: {v['epochs']} epochs, val {v['best_val']:.4g}" for k, v in summary["heads"].items())
        print(f"heads ({settings.out_name}): {parts}; {summary['seconds']:.1f} s")
    return 0
