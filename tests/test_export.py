"""`cvampose export`: one ONNX graph (encoder + heads) that ONNX Runtime runs like PyTorch; its JSON decodes it."""

import json

import numpy as np
import pytest
import torch

from cvampose.cli import main

K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
OBJECTS = [1, 5, 8]


def make_run(run, preset="smoke", rotation="allocentric", rotation_head="regress"):
    """A run folder (config, CVAE, heads) with random weights and random BatchNorm statistics, so that the
    export has to carry every parameter and running statistic to agree with PyTorch."""
    from cvampose.models.coding import HeadCoding
    from cvampose.models.cvae import build_cvae
    from cvampose.models.heads import HeadsConfig, PoseHeads
    from cvampose.run.checkpoint import heads_config_dict, save_module

    torch.manual_seed(0)
    cvae = build_cvae(preset, len(OBJECTS))
    for m in cvae.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.1, 0.1)
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps({"store": str(run / "store"), "objects": OBJECTS,
                                                 "crop_size": cvae.config.input_size, "border": "pad",
                                                 "cvae": cvae.config.to_dict()}))
    save_module(run / "cvae" / "model.safetensors", cvae)
    hc = HeadsConfig(latent_dim=cvae.config.latent_dim, num_labels=len(OBJECTS), rotation_head=rotation_head,
                     rotation_cells=512, rotation_hypotheses=4)
    boxes = np.array([[100, 80, 60, 60], [300, 200, 40, 50.0], [200, 300, 80, 70]])
    coding = HeadCoding(rotation=rotation).fit(boxes, K, boxes[:, :2] + boxes[:, 2:] / 2,
                                               np.array([[0, 0, 500], [0, 0, 800.0], [10, 0, 600]]))
    save_module(run / "heads" / "model.safetensors", PoseHeads(hc))
    (run / "heads" / "config.json").write_text(json.dumps(heads_config_dict(hc, coding)))
    return run


ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("export")
    run = make_run(tmp / "run")
    out = tmp / "model.onnx"
    assert main(["export", str(run), "--out", str(out)]) == 0
    return tmp, run, out


def _crops(n, size, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def test_graph_and_description(exported):
    from cvampose.inference.export import sources_of
    from cvampose.run.folder import Run

    tmp, run, out = exported
    onnx.checker.check_model(onnx.load(str(out)))
    meta = json.loads(out.with_suffix(".json").read_text())
    _, coding = Run(run).load_heads()
    assert meta["objects"] == OBJECTS and meta["input_size"] == 16 and meta["rotation_frame"] == "allocentric"
    assert meta["coding"] == coding.to_dict() and meta["crop"]["border"] == "pad"
    assert meta["normalisation"]["scale"] == pytest.approx(1 / 255) and meta["sources"] == sources_of(run)
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["crops", "labels", "box_features"]
    assert [o.name for o in sess.get_outputs()] == ["rot6d", "centre", "distance"]


@pytest.mark.parametrize("n", [1, 5])
def test_onnx_runtime_matches_pytorch_on_the_same_crops(exported, n):
    """Same uint8 crops, labels and boxes through the torch Predictor's path and through ONNX Runtime."""
    from cvampose.inference.export import OnnxPoseSession
    from cvampose.inference.predict import Predictor
    from cvampose.models.heads import heads_poses

    _, run, out = exported
    pred = Predictor.from_run(run, device="cpu")
    crops = _crops(n, 16, seed=n)
    labels = np.arange(n) % len(OBJECTS)
    boxes = np.c_[np.linspace(50, 400, n), np.linspace(40, 300, n), np.full(n, 60.0), np.linspace(40, 90, n)]
    feat, _ = pred.coding.encode_inputs(boxes, K)
    sess = OnnxPoseSession(out)
    y = np.eye(len(OBJECTS), dtype=np.float32)[labels]
    x = crops.transpose(0, 3, 1, 2).astype(np.float32) / 255
    got = sess.run_codes(x, y, feat)
    with torch.inference_mode():
        mu, _ = pred.cvae.encode(pred._to_input(crops), pred._labels_onehot(labels))
        ref = pred.heads.predict(mu, torch.as_tensor(feat, dtype=torch.float32), pred._labels_onehot(labels))
        R_ref, c_ref, t_ref = heads_poses(pred.heads, pred.coding, mu, pred._labels_onehot(labels), boxes, K)
    for a, b in zip(got, (ref["r6"], ref["centre"], ref["dist"])):
        assert a.shape == tuple(b.shape)
        np.testing.assert_allclose(a, b.numpy(), atol=1e-4, rtol=0)
    R, c, t = sess.poses(crops, labels, boxes, K)
    np.testing.assert_allclose(R, R_ref, atol=1e-4)
    np.testing.assert_allclose(c, c_ref, atol=1e-3)
    np.testing.assert_allclose(t, t_ref, rtol=1e-4)


def test_predictor_onnx_backend_exports_once_and_follows_the_weights(tmp_path):
    from cvampose.errors import CvamInputError
    from cvampose.inference.predict import Predictor
    from cvampose.run.checkpoint import save_module
    from cvampose.run.folder import Run

    run = make_run(tmp_path / "run", rotation="camera")
    rgb = np.random.default_rng(3).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    dets = [{"obj_id": 5, "bbox": [200, 150, 60, 80], "score": 0.9}, {"obj_id": 8, "bbox": [400, 100, 90, 70]}]
    torch_poses = Predictor.from_run(run, device="cpu").predict(rgb, dets, K)
    p = Predictor.from_run(run, device="cpu", backend="onnx")
    path = run / "export" / "heads.onnx"
    assert p.backend == "onnx" and path.is_file()
    for a, b in zip(p.predict(rgb, dets, K), torch_poses):
        np.testing.assert_allclose(a["R"], b["R"], atol=1e-4)
        np.testing.assert_allclose(a["t"], b["t"], rtol=1e-4)
    stamp = path.stat().st_mtime_ns
    Predictor.from_run(run, device="cpu", backend="onnx")
    assert path.stat().st_mtime_ns == stamp  # fresh: reused
    old = tmp_path / "old.onnx"
    old.write_bytes(path.read_bytes())
    old.with_suffix(".json").write_bytes(path.with_suffix(".json").read_bytes())
    heads, _ = Run(run).load_heads()
    with torch.no_grad():
        heads.distance.out.bias += 1.0
    save_module(run / "heads" / "model.safetensors", heads)
    moved = Predictor.from_run(run, device="cpu", backend="onnx").predict(rgb, dets, K)
    assert path.stat().st_mtime_ns != stamp  # stale: exported again
    assert not np.allclose(moved[0]["t"], torch_poses[0]["t"])
    with pytest.raises(CvamInputError, match="old.json.*sources"):
        Predictor.from_run(run, device="cpu", backend="onnx", onnx_path=old)
    with pytest.raises(CvamInputError, match="--backend"):
        Predictor.from_run(run, device="cpu", backend="onnx", method="lut")
    with pytest.raises(ValueError, match="objects"):
        Predictor(p.cvae, p.heads, p.coding, OBJECTS[::-1], 16, onnx_session=p.onnx)


@pytest.mark.parametrize("head", ["grid", "hypotheses"])
def test_heads_that_pick_a_rotation_export_a_graph_that_gives_their_pose(head, tmp_path, capsys, monkeypatch):
    """Issue 29, class 8: a grid or hypotheses rotation head exports (rot6d (batch, 6), the head's own choice),
    ONNX Runtime gives the torch poses on a batch of another size than the trace's, and `predict --backend
    onnx` takes the graph; a graph of other shapes is refused before anything is written."""
    from cvampose.errors import CvamInputError
    from cvampose.inference.export import check_exported_shapes
    from cvampose.inference.predict import Predictor

    run = make_run(tmp_path / "run", rotation_head=head)
    out = tmp_path / "m.onnx"
    assert main(["export", str(run), "--out", str(out)]) == 0, capsys.readouterr().err
    assert "max |ONNX - torch|" in capsys.readouterr().out
    rgb = np.random.default_rng(3).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    dets = [{"obj_id": o, "bbox": [50 + 90 * i, 150, 60, 80], "score": 0.9} for i, o in enumerate(OBJECTS * 2)]
    torch_poses = Predictor.from_run(run, device="cpu").predict(rgb, dets, K)
    onnx_poses = Predictor.from_run(run, device="cpu", backend="onnx", onnx_path=out).predict(rgb, dets, K)
    for a, b in zip(onnx_poses, torch_poses, strict=True):
        np.testing.assert_allclose(a["R"], b["R"], atol=1e-4)
        np.testing.assert_allclose(a["t"], b["t"], rtol=1e-4)
    fixed = tmp_path / "fixed.onnx"  # a graph traced without a dynamic batch: (2, 6)
    from cvampose.inference.export import INPUTS, OUTPUTS, PoseGraph, load_run_networks

    nets = load_run_networks(run, "heads", "cpu")
    args = (torch.rand(2, 3, 16, 16), torch.eye(3)[:2], torch.randn(2, 4))
    torch.onnx.export(PoseGraph(nets.cvae, nets.heads).eval(), args, str(fixed), dynamo=False,
                      input_names=list(INPUTS), output_names=list(OUTPUTS), opset_version=17)
    with pytest.raises(CvamInputError, match=r"fixed.onnx: inputs.crops: .*\[2, 3, 16, 16\], not \[batch, 3, 16, 16\]"):
        check_exported_shapes(fixed, 16, 3)
    import cvampose.inference.export

    monkeypatch.setattr(cvampose.inference.export, "_export_graph", lambda graph, args, path: path.write_bytes(fixed.read_bytes()))
    bad = tmp_path / "bad.onnx"
    assert main(["export", str(run), "--out", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.onnx: inputs.crops" in err[0] and "do not export" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fixed.onnx", "m.json", "m.onnx", "run"]  # nothing left


def test_bad_input_is_one_line(exported, tmp_path, capsys):
    _, run, out = exported
    assert main(["export", str(run), "--out", str(tmp_path / "model.txt")]) == 2
    assert main(["export", str(tmp_path / "nope"), "--out", str(tmp_path / "m.onnx")]) == 2
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(out.read_bytes())
    bad.with_suffix(".json").write_text("{\"format\": \"other\"}")
    from cvampose.errors import CvamInputError
    from cvampose.inference.export import OnnxPoseSession

    with pytest.raises(CvamInputError, match="bad.json.*format"):
        OnnxPoseSession(bad)
    errs = capsys.readouterr().err.strip().splitlines()
    assert len(errs) == 2 and "model.txt" in errs[0] and "nope" in errs[1]


def test_the_json_alone_decodes_the_graph(exported):
    """Feed and decode the graph from FILE.json's numbers and formulas only (no HeadCoding): the Predictor's
    poses for the same crops."""
    from cvampose.inference.predict import Predictor
    from cvampose.models.view_ray import view_ray_rotation

    _, run, out = exported
    meta = json.loads(out.with_suffix(".json").read_text())
    cod = meta["coding"]
    assert cod["mode"] == "normalized" and "K[0,0]" in meta["box_features_formula"]
    rgb = np.random.default_rng(5).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    dets = [{"obj_id": 8, "bbox": [200, 150, 60, 80]}, {"obj_id": 1, "bbox": [420, 90, 90, 70]}]
    ref = Predictor.from_run(run, device="cpu").predict(rgb, dets, K)
    from cvampose.data.crop import crop_and_resize

    box = np.array([d["bbox"] for d in dets], float)
    x, y, w, h = box.T
    crops = np.stack([crop_and_resize(rgb, b, meta["input_size"], border=meta["crop"]["border"]) for b in box])
    feat = np.stack([(x + w / 2 - K[0, 2]) / K[0, 0], (y + h / 2 - K[1, 2]) / K[1, 1], w / K[0, 0], h / K[1, 1]], 1)
    feed = {"crops": (crops.transpose(0, 3, 1, 2) * meta["normalisation"]["scale"]).astype(np.float32),
            "labels": np.eye(len(meta["objects"]), dtype=np.float32)[[meta["objects"].index(8), 0]],
            "box_features": ((feat - cod["feat_mean"]) / np.array(cod["feat_std"])).astype(np.float32)}
    r6, centre, dist = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"]).run(None, feed)
    a = r6[:, :3] / np.linalg.norm(r6[:, :3], axis=1, keepdims=True)
    b = r6[:, 3:] - (a * r6[:, 3:]).sum(1, keepdims=True) * a
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    R = view_ray_rotation(K, box) @ np.stack([a, b, np.cross(a, b)], axis=2)  # rotation_frame allocentric
    c = centre * cod["centre_std"] + np.array(cod["centre_mean"])
    d = dist[:, 0] * cod["distance_std"][0] + cod["distance_mean"][0]
    s = np.maximum(w, h)
    cx, cy = x + w / 2 + c[:, 0] * s, y + h / 2 + c[:, 1] * s
    tz = d * (K[0, 0] + K[1, 1]) / 2 / s
    t = np.stack([(cx - K[0, 2]) * tz / K[0, 0], (cy - K[1, 2]) * tz / K[1, 1], tz], 1)
    for j, p in enumerate(ref):
        np.testing.assert_allclose(R[j], p["R"], atol=1e-4)
        np.testing.assert_allclose(t[j], p["t"], rtol=1e-4)
