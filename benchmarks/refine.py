"""Refinement on the validation crops: AR of the unrefined, the verified and the refined poses, and its seconds.

For each method (cvam: the heads' pose and its candidates; lut: the LUT's neighbours) on a seeded subset of
the store's val rows (held-out crops of the training split, whose GT pose, box and K the store keeps):
AR_MSSD, AR_MSPD and their mean of the poses before the refinement, after the verification alone and after
the whole refinement, with the seconds and renders per detection of each
(:func:`cvampose.inference.val_refine.refinement_val_scores`). Settings as ``cvampose predict``'s refinement:
the run's recipe, then ``--recipe``, ``--config FILE`` and the typed flags. Prints one JSON object, with the
CPU it ran on.

Without RUN and DATASET (as ``benchmarks/run_all.py`` runs it) it generates a tiny dataset, its store and a
run of random weights in a temporary folder: the seconds are the refinement's, the AR figures mean nothing.

Example: python benchmarks/refine.py RUN DATASET --rows 300 --methods cvam lut --workers 2 [--max-renders 100]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

GENERATED_TRAIN_IMAGES = 6  # the generated dataset's images (8 objects each, half their crops to val)


def tiny_inputs(folder: Path, train_images: int = GENERATED_TRAIN_IMAGES, seed: int = 0) -> tuple[Path, Path]:
    """(run, dataset) under ``folder``: a generated dataset of ``train_images`` train_pbr images, its store
    (16 px crops, half of them to val) and a run of random weights (smoke CVAE, a 512-cell grid head) with the
    latents of both store splits."""
    import torch

    from cvampose.data.config import PreprocessConfig
    from cvampose.data.preprocess import preprocess_gt
    from cvampose.data.store import CropStore
    from cvampose.models.coding import HeadCoding
    from cvampose.models.cvae import build_cvae
    from cvampose.models.heads import HeadsConfig, PoseHeads
    from cvampose.run.checkpoint import heads_config_dict, save_module
    from cvampose.synth.generate import SynthConfig, generate_dataset
    from cvampose.train.latents import extract_latents

    dataset, store, run = folder / "synlmo", folder / "store", folder / "run"
    synth = dataclasses.replace(SynthConfig.preset_config("tiny"), train_images=train_images, test_images=0, seed=seed)
    generate_dataset(dataset, synth, workers=1, progress=False)
    prep = dataclasses.replace(PreprocessConfig(), size=16, border="pad", clean_targets=False, val_fraction=0.5,
                               seed=seed)
    preprocess_gt(dataset, "train_pbr", store, config=prep, workers=1, progress=False)
    objects = CropStore(store / "train").objects
    torch.manual_seed(seed)
    cvae = build_cvae("smoke", len(objects))
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"store": str(store), "objects": objects, "crop_size": 16,
                                                 "border": "pad", "cvae": cvae.config.to_dict()}))
    save_module(run / "cvae" / "model.safetensors", cvae)
    hc = HeadsConfig(latent_dim=cvae.config.latent_dim, num_labels=len(objects), rotation_head="grid",
                     rotation_cells=512)
    meta = CropStore(store / "train").meta
    coding = HeadCoding().fit(meta["bbox"].astype(float), meta["K"], meta["centre"], meta["t"])
    save_module(run / "heads" / "model.safetensors", PoseHeads(hc))
    (run / "heads" / "config.json").write_text(json.dumps(heads_config_dict(hc, coding)))
    extract_latents(cvae, store, run, splits=("train", "val"), progress=False)
    return run, dataset


def run_recipe(run: Path) -> str | None:
    """The shipped recipe the run was trained with, or None."""
    from cvampose.recipes import recipe_names
    from cvampose.run.folder import Run

    name = (Run.open(run).config.value("recipe", {}) or {}).get("name")
    return name if name in recipe_names() else None


def main(argv: list[str] | None = None) -> int:
    from cvampose.refine.config import RefineSettings
    from cvampose.settings_cli import add_stage_arguments, explicit_values, print_config, resolve_settings

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.rsplit("\n\n", 1)[-1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", nargs="?", type=Path, help="a trained run folder (default: a generated one)")
    ap.add_argument("dataset", nargs="?", type=Path, help="the BOP dataset its store was cut from")
    ap.add_argument("--rows", type=int, default=300, help="val rows (seeded subset; default 300, --quick 20)")
    ap.add_argument("--seed", type=int, default=0, help="the subset's seed")
    ap.add_argument("--methods", nargs="+", choices=("cvam", "lut"), default=["cvam", "lut"])
    ap.add_argument("--heads", default="heads", help="the run's heads (RUN/NAME/)")
    ap.add_argument("--workers", type=int, default=1, help="processes that refine, an image each at a time")
    ap.add_argument("--quick", action="store_true", help="20 rows")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    add_stage_arguments(ap.add_argument_group("refinement (recipe section refine; it always refines here)"),
                        RefineSettings, "refine", skip=("refine",))
    args = ap.parse_args(argv)
    if (args.run is None) != (args.dataset is None):
        ap.error("give both RUN and DATASET, or neither (a generated run)")
    rows = 20 if args.quick and args.rows == ap.get_default("rows") else args.rows

    from cvampose.hardware import cpu_model, cpu_ticks, steal_share
    from cvampose.inference.val_refine import refinement_val_scores

    generated = args.run is None
    recipe = args.recipe or (None if generated else run_recipe(args.run))
    settings = resolve_settings(RefineSettings, "refine", recipe, explicit_values(args, RefineSettings), args.config)
    if args.print_config:
        print_config(settings, "benchmarks/refine.py", recipe)
        return 0
    import torch

    with tempfile.TemporaryDirectory(prefix="refine_bench_") as tmp:
        run, dataset = tiny_inputs(Path(tmp)) if generated else (args.run, args.dataset)

        out: dict = {"cpu": cpu_model(), "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                     "run": "generated (random weights)" if generated else str(run),
                     "dataset": "generated" if generated else str(dataset), "rows": rows, "seed": args.seed,
                     "workers": args.workers, "recipe": recipe, "settings": None, "methods": {}}
        before, t0 = cpu_ticks(), time.perf_counter()
        for method in args.methods:
            print(f"refine: {method} on {rows} val rows ...", file=sys.stderr, flush=True)
            res = refinement_val_scores(run, dataset, method=method, settings=settings, rows=rows, seed=args.seed,
                                        workers=args.workers, progress=True, heads=args.heads)
            out["settings"] = res.pop("settings")
            out["methods"][method] = res
        out["seconds"] = round(time.perf_counter() - t0, 1)
        steal = steal_share(before, cpu_ticks())
        out["steal"] = None if steal is None else round(steal, 3)
    print(json.dumps(out, indent=2))
    if args.out:
        from cvampose.fileio import write_json

        write_json(args.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
