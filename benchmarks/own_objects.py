"""Your own objects from CAD models in one command: ``cvampose demo --models`` on meshes the project did not make,
then the run on a separate dataset of the same objects, as a user with their own images would use it.

Six meshes built here from trimesh primitives (mm), like T-LESS parts: four with no colour in the file (the
generator gives each one plain colour), two vertex-coloured, written as a BOP ``models/`` folder
(``obj_000001.ply`` ..., ``models_info.json`` with the one symmetry they have declared). Then:

    cvampose demo --models MESHES --out OUT/demo --size 1x            (check, calibrate, all the stages)
    cvampose synth OUT/own --models MESHES --seed 7 --train-images 0      (other images, same objects)
    cvampose predict OUT/demo/run OUT/own ... (cvam, lut) · cvampose evaluate ...
    Predictor.from_run(OUT/demo/run) on one test image with its detector boxes

Prints JSON: the demo's AR and val scores (heads and LUT), its minutes, the check's warnings, the AR of both
methods on the separate test dataset, the poses the Predictor returned, the CPU and the commands.

    python benchmarks/own_objects.py --out own_out [--size 1x] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def _painted(mesh, rgb, axis: int) -> None:
    """Vertex colours: ``rgb`` shaded from dark to bright along ``axis`` (so the two ends differ)."""
    v = np.asarray(mesh.vertices)
    ramp = (v[:, axis] - v[:, axis].min()) / max(float(np.ptp(v[:, axis])), 1e-9)
    cols = np.clip(np.asarray(rgb, float)[None] * (0.5 + 0.5 * ramp[:, None]), 0, 255)
    mesh.visual.vertex_colors = np.c_[cols, np.full(len(v), 255)].astype(np.uint8)


def make_models(out: Path) -> Path:
    """Six part-like meshes (about 60-150 mm) as a BOP models folder ``out`` with ``models_info.json``."""
    import trimesh
    from trimesh import creation

    from cvampose.bop.files import write_models_info
    from cvampose.bop.models import compute_object_info, load_model

    def at(m, t, R=None):
        m = m.copy()
        if R is not None:
            m.apply_transform(R)
        m.apply_translation(t)
        return m

    rot = trimesh.transformations.rotation_matrix
    parts = {  # name: (pieces, vertex colour or None, the ramp's axis, continuous symmetry axis or None)
        "connector": ([creation.box((70, 40, 24)), at(creation.cylinder(9, 22, sections=32), (22, 8, 22)),
                       at(creation.box((16, 12, 10)), (-30, -14, 16))], None, 0, None),
        "plug": ([creation.cylinder(18, 50, sections=48), at(creation.box((56, 14, 8)), (10, 0, -21)),
                  at(creation.cylinder(5, 24, sections=24), (0, 0, 37))], None, 0, None),
        "bracket": ([creation.box((90, 20, 12)), at(creation.box((12, 20, 60)), (-39, 0, 36)),
                     at(creation.cylinder(6, 14, sections=24), (30, 0, 13))], None, 0, None),
        "knob": ([creation.cylinder(26, 18, sections=64), at(creation.cone(20, 34, sections=64), (0, 0, 9)),
                  at(creation.cylinder(8, 20, sections=48), (0, 0, -19))], None, 0, (0.0, 0.0, 1.0)),
        "mug": ([creation.cylinder(32, 84, sections=48),
                 at(creation.torus(24, 6, major_sections=48, minor_sections=16), (40, 0, 0), rot(np.pi / 2, (1, 0, 0)))],
                (210, 70, 50), 2, None),
        "sprayer": ([creation.cylinder(24, 90, sections=48), at(creation.cylinder(9, 30, sections=32), (0, 0, 60)),
                     at(creation.box((36, 10, 10)), (16, 0, 72))], (60, 120, 210), 2, None),
    }
    out.mkdir(parents=True, exist_ok=True)
    infos = {}
    for obj_id, (name, (pieces, rgb, axis, sym_axis)) in enumerate(parts.items(), start=1):
        mesh = trimesh.util.concatenate(pieces)
        mesh.apply_translation(-mesh.bounds.mean(axis=0))
        if rgb is not None:
            _painted(mesh, rgb, axis)
        path = out / f"obj_{obj_id:06d}.ply"
        mesh.export(path)
        model = load_model(path, obj_id)
        continuous = [(np.asarray(sym_axis), np.zeros(3))] if sym_axis is not None else []  # through the origin
        infos[obj_id] = compute_object_info(model, symmetries_continuous=continuous)
    write_models_info(out / "models_info.json", infos)
    return out


def _cli(argv: list[str], seconds: dict[str, float], name: str) -> str:
    """Run one ``cvampose`` command; its stdout (a failure exits with its code)."""
    from cvampose.cli import main as cli

    buf = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(buf):
        code = cli(argv)
    seconds[name] = round(time.perf_counter() - t0, 1)
    if name == "demo":
        sys.stderr.write(buf.getvalue())  # its lines and AR table; stdout is this script's JSON
    if code != 0:
        raise SystemExit(f"own_objects: `cvampose {' '.join(argv)}` failed (exit {code})")
    return buf.getvalue()


def run(out: Path, size: str, quick: bool, test_seed: int = 7) -> dict:
    """Make the meshes, run the demo on them, then predict and evaluate a separate dataset of them."""
    from cvampose.hardware import cpu_model

    models = make_models(out / "meshes")
    demo, test = out / "demo", out / "own"  # "own": the DATASET part of the results file names
    seconds: dict[str, float] = {}
    demo_argv = ["demo", "--models", str(models), "--out", str(demo), *(["--quick"] if quick else ["--size", size])]
    _cli(demo_argv, seconds, "demo")
    synth_argv = ["synth", str(test), "--models", str(models), "--seed", str(test_seed), "--train-images", "0",
                  *(["--preset", "tiny"] if quick else []), "--quiet"]
    _cli(synth_argv, seconds, "synth-test")
    det = test / "detections" / "synth-detector_test.json"
    result: dict = {"cpu": cpu_model(), "cores": os.cpu_count(), "commands": [f"cvampose {' '.join(demo_argv)}", f"cvampose {' '.join(synth_argv)}"]}
    for method in ("cvam", "lut"):
        csv = out / "results" / f"{method}_own-test.csv"
        predict = ["predict", str(demo / "run"), str(test), "--split", "test", "--detections", str(det), "--out",
                   str(csv), "--method", method]
        _cli(predict, seconds, f"predict-{method}")
        ev = out / "eval" / f"{method}.json"
        _cli(["evaluate", str(test), str(csv), "--split", "test", "--out", str(ev), "--quiet"], seconds,
             f"evaluate-{method}")
        scores = json.loads(ev.read_text())
        result.setdefault("test", {})[method] = {k: scores[k] for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")}
        result["test"]["targets"] = scores.get("n_targets")
        if method == "cvam":
            result["commands"].append(f"cvampose {' '.join(predict)}")
    result["predictor_poses"] = _predictor_poses(demo / "run", test, det)
    summary = json.loads((demo / "summary.json").read_text())
    result["demo"] = {"size": summary["size"], "minutes": summary["actual_minutes"]["total"],
                      "predicted_minutes": (summary.get("predicted_minutes") or {}).get("total"),
                      "stage_seconds": summary["stage_seconds"], "threads": summary["threads_used"],
                      **{m: summary[m] for m in ("cvam", "lut")}, **summary["models"]}
    result["seconds"] = seconds
    return result


def _predictor_poses(run: Path, dataset: Path, detections: Path) -> int:
    """The README's Python example on the first test image: how many poses the Predictor returns."""
    from cvampose import Predictor
    from cvampose.bop.dataset import BopDataset
    from cvampose.bop.detections import read_detections
    from cvampose.bop.images import read_rgb

    data = BopDataset(dataset, split="test")
    dets = read_detections(detections)
    scene, im = dets[0].scene_id, dets[0].im_id
    boxes = [{"obj_id": d.obj_id, "bbox": d.bbox_xywh, "score": d.score}
             for d in dets if (d.scene_id, d.im_id) == (scene, im)]
    poses = Predictor.from_run(run, device="cpu").predict(read_rgb(data.rgb_path(scene, im)), boxes,
                                                          data.annotations(scene, im).camera.K)
    assert all(np.isfinite(p["t"]).all() and p["t"][2] > 0 for p in poses), "a pose off the camera"
    return len(poses)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Example: python benchmarks/own_objects.py --out own_out --size 1x")
    ap.add_argument("--out", required=True, help="output folder (meshes, demo, test dataset, results)")
    ap.add_argument("--size", default="1x", help="the demo's size (default 1x)")
    ap.add_argument("--quick", action="store_true", help="the quick demo and a tiny test dataset (seconds)")
    args = ap.parse_args(argv)
    print(json.dumps(run(Path(args.out), args.size, args.quick), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
