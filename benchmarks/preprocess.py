"""Benchmark `cvampose preprocess` on the demo-like synthetic dataset: crops/s with and without targets.

Prints one JSON object. Timings on a shared machine are noisy; the with/without ratio is measured in the
same run. Usage: python benchmarks/preprocess.py [DATASET] [--quick] [--workers 2] [--size 128]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its reaped children (the Pool workers)."""
    import resource

    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def _store_bytes(split_dir: Path) -> int:
    return sum(p.stat().st_size for p in split_dir.iterdir() if p.is_file())


def build_frames(root: Path, n_images: int, seed: int = 0) -> None:
    """A BOP train_pbr split of ``n_images`` 640x480 jpg frames with 8 primitive objects each (LM camera),
    GT boxes from the projected vertices (visib_fract 1): realistic sizes for crop/decoding cost."""
    import numpy as np
    import trimesh
    from scipy.spatial.transform import Rotation

    from cvampose.bop import files, layout
    from cvampose.bop.images import write_rgb
    from cvampose.bop.models import compute_object_info, save_model_ply
    from cvampose.bop.records import Camera, GtInfo, GtPose, ObjectModel, SceneCamera

    rng = np.random.default_rng(seed)
    K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
    W, H = 640, 480
    files.write_camera(layout.camera_path(root), Camera(K, W, H, 1.0))
    meshes = [trimesh.creation.box(extents=(80, 50, 30)), trimesh.creation.cylinder(30, 90),
              trimesh.creation.icosphere(3, 40), trimesh.creation.capsule(60, 25),
              trimesh.creation.cone(35, 80), trimesh.creation.annulus(20, 40, 30),
              trimesh.creation.box(extents=(120, 30, 30)), trimesh.creation.cylinder(45, 40)]
    models, infos = {}, {}
    for obj_id, m in zip((1, 5, 6, 8, 9, 10, 11, 12), meshes):
        col = np.tile(rng.integers(40, 255, (1, 3)).astype(np.uint8), (len(m.vertices), 1))
        model = ObjectModel(obj_id, np.asarray(m.vertices, float), np.asarray(m.faces, np.int64), col)
        save_model_ply(layout.model_path(root, obj_id), model)
        models[obj_id] = model
        infos[obj_id] = compute_object_info(model)
    files.write_models_info(layout.models_info_path(root), infos)
    cams, gts, gtis = {}, {}, {}
    for im in range(n_images):
        cams[im] = SceneCamera(K, 1.0)
        gts[im], gtis[im] = [], []
        for obj_id, model in models.items():
            R = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
            z = rng.uniform(400, 1500)
            t = np.array([rng.uniform(-0.3, 0.3) * z, rng.uniform(-0.2, 0.2) * z, z])
            p = (model.vertices @ R.T + t) @ K.T
            uv = p[:, :2] / p[:, 2:]
            x0, y0 = np.clip(np.floor(uv.min(0)), 0, [W - 1, H - 1])
            x1, y1 = np.clip(np.ceil(uv.max(0)), 1, [W, H])
            box = np.array([x0, y0, max(x1 - x0, 1), max(y1 - y0, 1)])
            gts[im].append(GtPose(obj_id, R, t))
            gtis[im].append(GtInfo(box, box, 1000, 1000, 1000, 1.0))
        img = rng.integers(0, 255, (H // 8, W // 8, 3), dtype=np.uint8)
        img = np.kron(img, np.ones((8, 8, 1), np.uint8))  # blocky texture: jpg decode cost of a real frame
        write_rgb(layout.rgb_path(root, "train_pbr", 0, im, ".jpg"), img)
    files.write_scene_camera(layout.scene_camera_path(root, "train_pbr", 0), cams)
    files.write_scene_gt(layout.scene_gt_path(root, "train_pbr", 0), gts)
    files.write_scene_gt_info(layout.scene_gt_info_path(root, "train_pbr", 0), gtis)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Example: python benchmarks/preprocess.py --quick")
    ap.add_argument("--quick", action="store_true", help="a small dataset (about 10 s)")
    ap.add_argument("dataset", metavar="DATASET", nargs="?", default=None,
                    help="an existing BOP dataset (default: generate the demo preset)")
    ap.add_argument("--train-images", type=int, default=None, help="images to generate (default 40, quick 12)")
    ap.add_argument("--workers", type=int, default=2, metavar="N", help="processes (default 2)")
    ap.add_argument("--size", type=int, default=128)
    args = ap.parse_args(argv)

    from cvampose.data.preprocess import PreprocessConfig, preprocess_gt

    tmp = tempfile.TemporaryDirectory(prefix="cvam-bench-pre-")
    work = Path(tmp.name)
    gen_s = None
    n = args.train_images or (12 if args.quick else 40)
    source = args.dataset
    if args.dataset is None:
        t0 = time.perf_counter()
        try:
            from cvampose.synth.generate import SynthConfig, generate_dataset

            cfg = SynthConfig.preset_config("demo", train_images=n, test_images=2)
            generate_dataset(work / "data", cfg, workers=args.workers, progress=False)
            source = f"synth demo preset, {n} train images"
        except Exception as exc:  # the generator is not usable: build LM-like frames here instead
            print(f"benchmark: cvampose.synth unavailable ({type(exc).__name__}: {exc}); building frames",
                  file=sys.stderr)
            build_frames(work / "data_frames", n)
            work_data = work / "data_frames"
            source = f"hand-built 640x480 jpg frames, 8 primitive objects, {n} images"
        else:
            work_data = work / "data"
        gen_s = time.perf_counter() - t0
        dataset = work_data
    else:
        dataset = Path(args.dataset)

    out: dict = {"dataset": source,
                 "workers": args.workers, "size": args.size, "cpu_count": os.cpu_count(),
                 "note": "wall-clock on a shared CPU: noisy"}
    if gen_s is not None:
        out["generate_s"] = round(gen_s, 1)
    runs = (("with_targets", True, 2), ("with_targets_supersample1", True, 1), ("without_targets", False, 2))
    for name, targets, ss in runs:
        # the settings the README's figures were measured with (padded crops, centred allocentric targets)
        cfg = PreprocessConfig(size=args.size, border="pad", interpolation="auto", target_view="allocentric",
                               clean_targets=targets, target_supersample=ss)
        store = work / f"store_{name}"
        c0 = _cpu_seconds()
        t0 = time.perf_counter()
        mans = preprocess_gt(dataset, "train_pbr", store, config=cfg, workers=args.workers, progress=False,
                             overwrite=True)
        dt = time.perf_counter() - t0
        cpu = _cpu_seconds() - c0
        count = mans["train"]["count"] + mans["val"]["count"]
        nbytes = _store_bytes(store / "train") + _store_bytes(store / "val")
        out[name] = {"crops": count, "seconds": round(dt, 2), "crops_per_s": round(count / dt, 1),
                     "cpu_ms_per_crop": round(1000 * cpu / max(count, 1), 2),
                     # what `workers` idle cores would give: less sensitive to other users of the CPU
                     "crops_per_s_if_cores_idle": round(args.workers * count / max(cpu, 1e-9), 1),
                     "store_mb_per_1000_crops": round(nbytes / max(count, 1) * 1000 / 2**20, 2)}
    out["target_render_cost_ratio"] = round(out["without_targets"]["crops_per_s"] / out["with_targets"]["crops_per_s"], 2)
    out["meets_150_crops_per_s_with_targets"] = out["with_targets"]["crops_per_s"] >= 150
    print(json.dumps(out, indent=2))
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
