"""The method on a dataset its settings were never tuned on, with the plain commands and default flags.

Six meshes unlike the embedded objects (built here from trimesh primitives, vertex-coloured, in mm), a
dataset from the synthetic generator with them (``synth --models``; other seed, fewer images: ~900 training
crops per object), then exactly what a new user types:

    preprocess --size 64 · train cvae --preset compact --epochs 30 · train heads · predict (cvam, lut) · evaluate

Prints JSON: AR, AR_VSD, AR_MSSD, AR_MSPD of CVAM-Pose and of the LUT as predict gives them by default (refined
with the dataset's meshes: the cpu recipe) and with --no-refine (``cvam_unrefined``, ``lut_unrefined``), the
crops per object, stage seconds.
Extra ``train cvae`` flags after ``--`` (e.g. ``-- --pose-weight 0``) compare settings on the same data.

    python benchmarks/unseen_dataset.py --out /tmp/unseen [--train-images 1000] [--seed 7] [-- FLAGS]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def _coloured(mesh, rgb) -> "object":
    """The mesh with one colour per vertex, shaded along its longest axis so that its parts differ."""
    v = np.asarray(mesh.vertices)
    axis = np.argmax(np.ptp(v, axis=0))
    ramp = (v[:, axis] - v[:, axis].min()) / max(np.ptp(v[:, axis]), 1e-9)
    base = np.asarray(rgb, float)[None]
    cols = np.clip(base * (0.55 + 0.45 * ramp[:, None]) + 40 * (1 - ramp[:, None]), 0, 255)
    mesh.visual.vertex_colors = np.concatenate([cols, np.full((len(v), 1), 255)], 1).astype(np.uint8)
    return mesh


def make_meshes(out: Path) -> list[Path]:
    """Six asymmetric-to-symmetric objects (roughly 60–160 mm) as PLY files ``obj_XX.ply``."""
    import trimesh
    from trimesh import creation

    def moved(m, t, R=None):
        m = m.copy()
        if R is not None:
            m.apply_transform(R)
        m.apply_translation(t)
        return m

    rot = trimesh.transformations.rotation_matrix
    shapes = {
        "mug": [creation.cylinder(30, 80, sections=32), moved(creation.torus(22, 6), (38, 0, 0), rot(np.pi / 2, (1, 0, 0)))],
        "hammer": [creation.box((20, 20, 140)), moved(creation.box((70, 26, 26)), (18, 0, 70))],
        "bracket": [creation.box((90, 20, 20)), moved(creation.box((20, 20, 70)), (-35, 0, 45)),
                    moved(creation.box((20, 50, 20)), (35, 15, 0))],
        "bottle": [creation.cylinder(25, 100, sections=32), moved(creation.cylinder(10, 40, sections=24), (0, 0, 70)),
                   moved(creation.box((30, 8, 30)), (0, 27, 0))],
        "duck": [creation.icosphere(3, 40), moved(creation.icosphere(3, 24), (38, 0, 35)),
                 moved(creation.cone(10, 30, sections=16), (58, 0, 35), rot(np.pi / 2, (0, 1, 0)))],
        "tray": [creation.box((120, 80, 12)), moved(creation.cylinder(12, 30, sections=24), (35, 20, 20))],
    }
    colours = [(220, 60, 50), (90, 90, 210), (230, 200, 40), (60, 180, 90), (240, 140, 30), (150, 80, 190)]
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, ((name, parts), rgb) in enumerate(zip(shapes.items(), colours), start=1):
        mesh = trimesh.util.concatenate(parts)
        mesh.apply_translation(-mesh.bounds.mean(axis=0))
        path = out / f"obj_{k:02d}_{name}.ply"
        _coloured(mesh, rgb).export(path)
        paths.append(path)
    return paths


def run_pipeline(out: Path, train_images: int, seed: int, cvae_flags: list[str], name: str = "run") -> dict:
    """Make the dataset (kept and reused by later calls) and run the plain commands into ``out/name``;
    returns the JSON summary."""
    from cvampose.cli import main as cli

    data, store, run = out / "unseen", out / "store", out / name
    det = data / "detections" / "synth-detector_test.json"
    seconds: dict[str, float] = {}

    def stage(name: str, argv: list[str]) -> None:
        t0 = time.perf_counter()
        code = cli(argv)
        seconds[name] = round(time.perf_counter() - t0, 1)
        if code != 0:
            raise SystemExit(f"unseen_dataset: stage {name} failed (exit {code})")

    make_meshes(out / "meshes")
    stage("synth", ["synth", str(data), "--models", str(out / "meshes"), "--train-images", str(train_images),
                    "--seed", str(seed), "--quiet"])
    stage("preprocess", ["preprocess", str(data), "--split", "train_pbr", "--out", str(store), "--size", "64",
                         "--quiet"])
    stage("preprocess-test", ["preprocess", str(data), "--split", "test", "--detections", str(det), "--out",
                              str(store), "--size", "64", "--quiet"])
    stage("train-cvae", ["train", "cvae", str(store), "--out", str(run), "--preset", "compact",
                         "--epochs", "30", "--quiet", *cvae_flags])
    stage("train-heads", ["train", "heads", str(run), "--quiet"])
    result: dict = {"train_images": train_images, "seed": seed, "cvae_flags": cvae_flags}
    for method in ("cvam", "lut"):  # as predict runs by default (refined: the cpu recipe), then --no-refine
        for name, extra in ((method, []), (f"{method}-unrefined", ["--no-refine"])):
            csv = run / "results" / f"{name}_unseen-test.csv"
            stage(f"predict-{name}", ["predict", str(run), str(data), "--split", "test", "--detections", str(det),
                                      "--out", str(csv), "--method", method, *extra])
            ev = run / "eval" / f"{name}.json"
            stage(f"evaluate-{name}", ["evaluate", str(data), str(csv), "--split", "test", "--out", str(ev)])
            scores = json.loads(ev.read_text())
            result[name.replace("-", "_")] = {k: scores[k] for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")}
    manifest = json.loads((store / "train" / "manifest.json").read_text())
    result["train_crops_per_object"] = manifest["per_object"]
    heads_cfg = json.loads((run / "heads" / "config.json").read_text())
    heads = heads_cfg["results"]
    result["heads_val"] = {k: {m: v for m, v in r.items() if m.startswith("val_")} for k, r in heads.items()}
    result["val_score"] = heads_cfg.get("val_score")  # AR_MSSD / AR_MSPD on val: heads and LUT
    result["stage_seconds"] = seconds
    return result


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Example: python benchmarks/unseen_dataset.py --out /tmp/unseen")
    ap.add_argument("--out", required=True)
    ap.add_argument("--train-images", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--name", default="run", help="run folder under --out (to compare flags on the same data)")
    args = ap.parse_args(argv)
    print(json.dumps(run_pipeline(Path(args.out), args.train_images, args.seed, extra, args.name), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
