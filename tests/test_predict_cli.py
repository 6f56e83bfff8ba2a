"""`cvampose predict`: CSV naming, per-image time, run objects only, both methods; built on a tiny BOP folder."""

import json

import numpy as np
import pytest
import torch

from cvampose.cli import main

K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
W, H = 160, 120
RUN_OBJECTS = [1, 5]


def _cube(obj_id, half, color):
    from cvampose.bop.records import ObjectModel

    v = np.array([[x, y, z] for x in (-half, half) for y in (-half, half) for z in (-half, half)], float)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return ObjectModel(obj_id=obj_id, vertices=v, faces=f, vertex_colors=np.tile(np.array(color, np.uint8), (8, 1)))


def make_dataset(root):
    """A 160×120 BOP folder: objects 1, 5, 6 (cubes), test scene 2 with 2 images, targets, detections.
    Returns (root, detections path)."""
    from cvampose.bop import files
    from cvampose.bop.detections import write_detections
    from cvampose.bop.images import write_rgb
    from cvampose.bop.models import compute_object_info, save_model_ply
    from cvampose.bop.records import Camera, Detection, GtInfo, GtPose, SceneCamera, TestTarget

    files.write_camera(root / "camera.json", Camera(K=K, width=W, height=H))
    infos = {}
    for o, half, col in ((1, 20, (200, 50, 50)), (5, 15, (50, 200, 50)), (6, 25, (50, 50, 200))):
        m = _cube(o, half, col)
        for sub in ("models", "models_eval"):
            save_model_ply(root / sub / f"obj_{o:06d}.ply", m)
        infos[o] = compute_object_info(m)
    files.write_models_info(root / "models" / "models_info.json", infos)
    files.write_models_info(root / "models_eval" / "models_info.json", infos)
    scene = root / "test" / "000002"
    rng = np.random.default_rng(0)
    gts, gtinfo, cams, targets, dets = {}, {}, {}, [], []
    poses = {0: [(1, [-80, 0, 600]), (5, [60, 20, 500])], 1: [(1, [0, -30, 700]), (6, [90, 40, 800])]}
    for im, items in poses.items():
        write_rgb(scene / "rgb" / f"{im:06d}.png", rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        cams[im] = SceneCamera(K=K, depth_scale=1.0)
        gts[im] = [GtPose(obj_id=o, R_m2c=np.eye(3), t_m2c=np.array(t, float)) for o, t in items]
        gtinfo[im] = []
        for o, t in items:
            c = (K @ np.array(t, float))
            c = c[:2] / c[2]
            box = np.array([c[0] - 15, c[1] - 15, 30, 30])
            gtinfo[im].append(GtInfo(bbox_obj=box, bbox_visib=box, px_count_all=900, px_count_valid=900,
                                     px_count_visib=900 if o == 1 else 450, visib_fract=1.0 if o == 1 else 0.5))
            targets.append(TestTarget(scene_id=2, im_id=im, obj_id=o, inst_count=1))
            for k, score in ((0, 0.9), (1, 0.3)):  # two detections per instance (the second jittered)
                dets.append(Detection(scene_id=2, im_id=im, obj_id=o, score=score, bbox_xywh=box + 2 * k, time=0.01))
    files.write_scene_gt(scene / "scene_gt.json", gts)
    files.write_scene_gt_info(scene / "scene_gt_info.json", gtinfo)
    files.write_scene_camera(scene / "scene_camera.json", cams)
    files.write_test_targets(root / "test_targets_bop19.json", targets)
    det_path = root / "detections" / "det_test.json"
    write_detections(det_path, dets)
    return root, det_path


def make_run(run, store_root):
    """A run folder for objects 1, 5 with a smoke CVAE, random heads, a train store meta and its latents."""
    from cvampose.models.coding import HeadCoding
    from cvampose.models.cvae import build_cvae
    from cvampose.models.heads import HeadsConfig, PoseHeads
    from cvampose.run.checkpoint import heads_config_dict, save_module, save_tensors

    torch.manual_seed(0)
    cvae = build_cvae("smoke", len(RUN_OBJECTS))
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps({"store": str(store_root), "objects": RUN_OBJECTS, "crop_size": 16,
                                                 "border": "pad", "cvae": cvae.config.to_dict()}))
    save_module(run / "cvae" / "model.safetensors", cvae)
    hc = HeadsConfig(latent_dim=cvae.config.latent_dim, num_labels=len(RUN_OBJECTS))
    heads = PoseHeads(hc)
    boxes = np.array([[0, 0, 30, 30], [50, 40, 20, 25.0], [10, 60, 40, 30]])
    coding = HeadCoding().fit(boxes, K, boxes[:, :2] + boxes[:, 2:] / 2, np.array([[0, 0, 500], [0, 0, 800.0], [10, 0, 600]]))
    save_module(run / "heads" / "model.safetensors", heads)
    (run / "heads" / "config.json").write_text(json.dumps(heads_config_dict(hc, coding)))
    n = 6
    (store_root / "train").mkdir(parents=True, exist_ok=True)
    np.savez(store_root / "train" / "meta.npz", obj_id=np.array([1, 1, 1, 5, 5, 5], np.int32),
             label=np.array([0, 0, 0, 1, 1, 1], np.int32), R=np.stack([np.eye(3)] * n),
             t=np.c_[np.zeros((n, 2)), np.linspace(400, 900, n)], bbox=np.tile([0, 0, 30, 30.0], (n, 1)),
             K=np.stack([K] * n))
    g = torch.Generator().manual_seed(1)
    save_tensors(run / "latents" / "train.safetensors",
                 {"mu": torch.randn(n, cvae.config.latent_dim, generator=g), "logvar": torch.zeros(n, cvae.config.latent_dim),
                  "index": torch.arange(n)})
    return run


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pred")
    root, det = make_dataset(tmp / "tinyds")
    run = make_run(tmp / "run", tmp / "store")
    return tmp, root, det, run


@pytest.mark.parametrize("method", ["cvam", "lut"])
def test_predict_folder_naming_time_and_objects(setup, method):
    from cvampose.bop.results import read_results_csv

    tmp, root, det, run = setup
    out = tmp / f"res_{method}"
    rc = main(["predict", str(run), str(root), "--split", "test", "--detections", str(det),
               "--out", str(out) + "/", "--method", method, "--quiet", "--no-refine"])
    assert rc == 0
    csv = out / f"{method}_tinyds-test.csv"
    assert csv.is_file()
    est = read_results_csv(csv)
    # object 6 is in the dataset but not in the run: ignored; 2 detections per instance of objects 1 and 5
    assert sorted({e.obj_id for e in est}) == [1, 5]
    assert len(est) == 6
    for im in (0, 1):
        times = {e.time for e in est if e.im_id == im}
        assert len(times) == 1 and next(iter(times)) > 0
    assert all(np.isfinite(e.t_m2c).all() and np.isfinite(e.R_m2c).all() for e in est)
    if method == "lut":  # box centre → projected centre; the codebook's identity carried along the viewing rays
        from cvampose.bop.dataset import BopDataset
        from cvampose.models.view_ray import view_ray_rotation

        meta = np.load(tmp / "store" / "train" / "meta.npz")
        R_train_ray = view_ray_rotation(meta["K"][0], meta["bbox"][:1])[0]
        K_test = BopDataset(root, split="test").annotations(2, 0).camera.K
        for e in est:
            uv = K_test @ e.t_m2c
            centre_box = np.array([[uv[0] / uv[2] - 1, uv[1] / uv[2] - 1, 2, 2]])
            assert np.allclose(e.R_m2c, view_ray_rotation(K_test, centre_box)[0] @ R_train_ray.T, atol=1e-6)


def test_predict_explicit_file_and_score_min(setup):
    from cvampose.bop.results import read_results_csv

    tmp, root, det, run = setup
    out = tmp / "explicit.csv"
    assert main(["predict", str(run), str(root), "--detections", str(det), "--out", str(out),
                 "--score-min", "0.5", "--quiet"]) == 0
    est = read_results_csv(out)
    assert len(est) == 3 and all(e.score == pytest.approx(0.9) for e in est)


def test_predict_missing_heads_is_input_error(setup, capsys):
    tmp, root, det, run = setup
    rc = main(["predict", str(run), str(root), "--detections", str(det),
               "--out", str(tmp / "x.csv"), "--heads", "nope", "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0]


def test_predict_backend_onnx_gives_the_torch_poses(setup, capsys):
    pytest.importorskip("onnxruntime")
    from cvampose.bop.results import read_results_csv

    tmp, root, det, run = setup
    args = ["predict", str(run), str(root), "--detections", str(det), "--quiet"]
    assert main(args + ["--out", str(tmp / "torch.csv"), "--device", "cpu", "--no-refine"]) == 0
    assert main(args + ["--out", str(tmp / "onnx.csv"), "--backend", "onnx"]) == 0
    assert "onnx on cpu" in capsys.readouterr().out
    a, b = read_results_csv(tmp / "torch.csv"), read_results_csv(tmp / "onnx.csv")
    assert [(e.im_id, e.obj_id) for e in a] == [(e.im_id, e.obj_id) for e in b] and len(a) == 6
    for x, y in zip(a, b):
        np.testing.assert_allclose(y.R_m2c, x.R_m2c, atol=1e-4)
        np.testing.assert_allclose(y.t_m2c, x.t_m2c, rtol=1e-4)
    assert main(args + ["--out", str(tmp / "x.csv"), "--backend", "onnx", "--method", "lut"]) == 2
    assert main(args + ["--out", str(tmp / "x.csv"), "--onnx", str(tmp / "m.onnx")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "--backend" in err[0] and "--onnx" in err[1]
