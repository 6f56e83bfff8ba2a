"""Bad input never gets a traceback or a wrong number (issue 15): one test per class of user mistake, each
through the commands as a user types them (``cvampose.cli.main`` in-process), asserting exit code 2, one
stderr line naming the file / flag / field, and no output left that looks complete."""

from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import within
from cvampose.cli import main
from cvampose.errors import CvamInputError


def _build(root: Path) -> dict[str, Path]:
    """A real tiny pipeline: synth (6 + 2 images), store (16 px), a 1-epoch smoke CVAE, heads, a results CSV."""
    ds, store, run = root / "ds", root / "store", root / "run"
    det = ds / "detections" / "synth-detector_test.json"
    steps = [
        ["synth", str(ds), "--preset", "tiny", "--train-images", "6", "--test-images", "2", "--workers", "1",
         "--quiet", "--json"],
        ["preprocess", str(ds), "--split", "train_pbr", "--out", str(store), "--size", "16",
         "--target-supersample", "1", "--workers", "1", "--quiet"],
        ["preprocess", str(ds), "--split", "test", "--detections", str(det), "--out", str(store), "--size", "16",
         "--workers", "1", "--quiet"],
        ["train", "cvae", str(store), "--out", str(run), "--preset", "smoke", "--epochs", "1",
         "--threads", "1", "--quiet"],
        ["train", "heads", str(run), "--epochs", "1", "--threads", "1", "--quiet",
         "--rotation-decoder", "head"],  # the ONNX backend's tests need heads the graph decodes as torch does
        ["predict", str(run), str(ds), "--detections", str(det), "--out", str(run) + "/results/",
         "--quiet"],
    ]
    for argv in steps:
        assert main(argv) == 0, argv
    return {"root": root, "ds": ds, "store": store, "run": run, "det": det,
            "csv": run / "results" / "cvam_ds-test.csv"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> dict[str, Path]:
    return _build(tmp_path_factory.mktemp("bad_input"))


def fails(capsys, argv: list[str], *names: str) -> str:
    """Run ``cvampose ARGV``: exit 2, exactly one stderr line, no traceback, every name in that line."""
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse's own refusals (unknown choice, not a number)
        rc = exc.code
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (argv, err)
    assert "Traceback" not in err
    last = lines[-1]
    if not lines[0].startswith("usage:"):  # argparse prints its usage before its one error line
        assert len(lines) == 1, err
    for name in names:
        assert name in last, (name, last)
    return last


def copy(tiny: dict, key: str, tmp_path: Path) -> Path:
    dst = tmp_path / key
    shutil.copytree(tiny[key], dst)
    return dst


def predict_argv(run, ds, out, method="cvam", det=None, refine=False) -> list:
    """``predict`` of a tiny run (unrefined unless ``refine``: these probes are about the heads' poses)."""
    det = det or Path(ds) / "detections" / "synth-detector_test.json"
    return ["predict", run, ds, "--detections", det, "--out", out, "--method", method, "--quiet",
            *([] if refine else ["--no-refine"])]


def _rows(csv: Path) -> list[str]:
    return csv.read_text().splitlines()


def _write_rows(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


# -------------------------------------------------------------------------------------------- class 1


def test_output_paths_are_checked_before_the_work(tiny, tmp_path, capsys):
    ds, run, csv = tiny["ds"], tiny["run"], tiny["csv"]
    camera = (ds / "camera.json").read_bytes()
    fails(capsys, predict_argv(run, ds, ds / "camera.json"), "camera.json", "--out", "input folder")
    assert (ds / "camera.json").read_bytes() == camera  # never write into an input dataset
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    fails(capsys, predict_argv(run, ds, a_file / "x.csv"), "--out", "is a file")
    fails(capsys, ["evaluate", ds, tmp_path, "--quiet"], "RESULTS", "folder")
    fails(capsys, ["evaluate", ds, csv, "--out", tmp_path, "--quiet"], "--out", "folder")
    fails(capsys, ["evaluate", ds, csv, "--out", ds / "eval.json", "--quiet"], "--out", "input folder")
    fails(capsys, ["preprocess", ds, "--out", a_file, "--size", "16", "--quiet"], "--out", "is a file")
    fails(capsys, ["preprocess", ds, "--out", ds / "store", "--size", "16", "--quiet"], "--out", "input folder")
    fails(capsys, ["synth", a_file / "ds", "--preset", "tiny", "--quiet"], "DATASET")
    fails(capsys, ["train", "cvae", tiny["store"], "--out", a_file, "--preset", "smoke"], "--out")
    fails(capsys, ["report", run, "--out", a_file, "--quiet"], "--out")
    fails(capsys, ["demo", "--out", a_file], "--out")
    fails(capsys, ["ablate", "alpha", "--demo-dir", a_file], "--demo-dir")
    assert a_file.read_text() == "x"


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root may write anywhere")
def test_unwritable_output_folder(tiny, tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        fails(capsys, predict_argv(tiny["run"], tiny["ds"], locked / "x.csv"), "--out", "not writable")
        fails(capsys, ["preprocess", tiny["ds"], "--out", locked / "s", "--quiet"], "--out", "not writable")
    finally:
        locked.chmod(0o700)


# -------------------------------------------------------------------------------------------- class 2


def _rotation_rows(csv: Path, R: np.ndarray) -> list[str]:
    lines = _rows(csv)
    cols = lines[1].split(",")
    cols[4] = " ".join(repr(float(v)) for v in np.asarray(R).reshape(-1))
    return [lines[0], ",".join(cols), *lines[2:]]


def test_not_a_rotation_is_refused_with_the_line(tiny, tmp_path, capsys):
    ds, csv = tiny["ds"], tiny["csv"]
    R0 = np.array([float(v) for v in _rows(csv)[1].split(",")[4].split()]).reshape(3, 3)
    for bad in (np.zeros((3, 3)), -R0, 3 * R0, R0 @ np.diag([1, 1, -1])):
        p = _write_rows(tmp_path / "bad.csv", _rotation_rows(csv, bad))
        fails(capsys, ["evaluate", ds, p, "--quiet", "--out", tmp_path / "e.json"], "bad.csv", "line 2", "R")
        assert not (tmp_path / "e.json").exists()
    # float32-style rounding as in published results files (|R^T R - I| ~ 1e-2) still reads
    from cvampose.bop.results import read_results_csv

    rounded = np.round(R0 + 0.003 * np.sign(R0), 2)
    p = _write_rows(tmp_path / "ok.csv", _rotation_rows(csv, rounded))
    assert len(read_results_csv(p)) == len(_rows(csv)) - 1


@pytest.mark.parametrize("change, field", [("reflect", "cam_R_m2c"), ("behind", "cam_t_m2c")])
def test_gt_pose_that_is_not_a_pose_is_refused_everywhere(tiny, tmp_path, capsys, change, field):
    ds = copy(tiny, "ds", tmp_path)
    gt_path = ds / "test" / "000002" / "scene_gt.json"
    gt = json.loads(gt_path.read_text())
    first = gt[next(iter(gt))][0]
    if change == "reflect":
        first["cam_R_m2c"] = [-v for v in first["cam_R_m2c"]]
    else:
        first["cam_t_m2c"][2] = -abs(first["cam_t_m2c"][2])
    gt_path.write_text(json.dumps(gt))
    fails(capsys, ["inspect", ds, "--quiet"], "scene_gt.json", field)
    det = ds / "detections" / "synth-detector_test.json"
    fails(capsys, ["preprocess", ds, "--split", "test", "--detections", det, "--out", tmp_path / "s", "--size",
                   "16", "--workers", "1", "--quiet"], "scene_gt.json", field)
    assert not (tmp_path / "s" / "test" / "manifest.json").exists()
    fails(capsys, ["evaluate", ds, tiny["csv"], "--workers", "1", "--quiet"], "scene_gt.json", field)


# -------------------------------------------------------------------------------------------- class 3


def _edit_json(path: Path, fn) -> None:
    obj = json.loads(path.read_text())
    fn(obj)
    path.write_text(json.dumps(obj))


def test_run_folder_files_from_outside(tiny, tmp_path, capsys):
    ds = tiny["ds"]
    cases = [
        ("config.json", lambda p: p.write_bytes(b"\x89PNG\x00\xff\xfe"), ["config.json", "UTF-8"]),
        ("config.json", lambda p: p.write_text("[1, 2]"), ["config.json", "JSON object"]),
        ("config.json", lambda p: _edit_json(p, lambda c: c["cvae"].update(latent_dim="8")), ["cvae.latent_dim"]),
        ("config.json", lambda p: _edit_json(p, lambda c: c.update(objects="1,5")), ["objects"]),
        ("config.json", lambda p: _edit_json(p, lambda c: c.update(border="mirror")), ["border"]),
        ("heads/config.json", lambda p: _edit_json(p, lambda c: c["heads"].update(activation="swish")),
         ["heads.activation"]),
        ("heads/config.json", lambda p: _edit_json(p, lambda c: c["coding"].update(feat_std=[0, 1, 1, 1])),
         ["coding"]),
        ("cvae/model.safetensors", lambda p: p.write_bytes(p.read_bytes()[:200]), ["model.safetensors"]),
    ]
    for i, (name, damage, names) in enumerate(cases):
        run = tmp_path / f"run{i}"
        shutil.copytree(tiny["run"], run)
        damage(run / name)
        out = tmp_path / f"out{i}.csv"
        fails(capsys, predict_argv(run, ds, out), *names)
        assert not out.exists()


def test_lut_latents_from_outside(tiny, tmp_path, capsys):
    import pickle

    for i, damage in enumerate([lambda p: p.write_bytes(p.read_bytes()[:100]),
                                lambda p: p.write_bytes(pickle.dumps({"mu": [1.0]}))]):
        run = tmp_path / f"run{i}"
        shutil.copytree(tiny["run"], run)
        damage(run / "latents" / "train.safetensors")
        fails(capsys, predict_argv(run, tiny["ds"], tmp_path / "x.csv", method="lut"), "train.safetensors")
        assert not (tmp_path / "x.csv").exists()


def test_store_files_from_outside(tiny, tmp_path, capsys):
    cases = [
        (lambda s: (s / "train" / "manifest.json").write_text("42"), ["manifest.json", "JSON object"]),
        (lambda s: _edit_json(s / "train" / "manifest.json", lambda m: m.update(count="many")), ["count"]),
        (lambda s: _edit_json(s / "val" / "manifest.json", lambda m: m.update(objects=[1, "5"])), ["objects"]),
        (lambda s: (s / "train" / "meta.npz").write_bytes(b"PK\x03\x04garbage"), ["meta.npz"]),
        (lambda s: _edit_meta(s / "train" / "meta.npz", label=-1), ["meta.npz", "label"]),
        (lambda s: (s / "train" / "inputs.npy").write_bytes((s / "train" / "inputs.npy").read_bytes()[:300]),
         ["inputs.npy"]),
    ]
    for i, (damage, names) in enumerate(cases):
        store = tmp_path / f"store{i}"
        shutil.copytree(tiny["store"], store)
        damage(store)
        fails(capsys, ["train", "cvae", store, "--out", tmp_path / f"run{i}", "--preset", "smoke",
                       "--quiet"], *names)
        assert not (tmp_path / f"run{i}" / "config.json").exists()


def _edit_meta(path: Path, **first_row) -> None:
    meta = dict(np.load(path))
    for k, v in first_row.items():
        meta[k][0] = v
    np.savez(path, **meta)


def test_resume_state_that_is_not_json(tiny, tmp_path, capsys):
    from safetensors.torch import load_file, save_file

    run = copy(tiny, "run", tmp_path)
    state = run / "cvae" / "state.safetensors"
    save_file(load_file(str(state)), str(state), metadata={"state": "{not json"})
    fails(capsys, ["train", "cvae", tiny["store"], "--out", run, "--resume", "--epochs", "2", "--quiet"],
          "state.safetensors", "state")


# -------------------------------------------------------------------------------------------- class 4


@pytest.mark.parametrize("flag, value", [("--lr", "nan"), ("--lr", "0"), ("--bootstrap", "0"), ("--bootstrap", "2"),
                                         ("--bootstrap", "-1"), ("--alpha", "-1"), ("--alpha", "nan"),
                                         ("--patience", "-1"), ("--seed", "-1"), ("--grad-clip", "inf"),
                                         ("--device", "tpu")])
def test_cvae_flags_refused_before_anything_is_written(tiny, tmp_path, capsys, flag, value):
    out = tmp_path / "run"
    fails(capsys, ["train", "cvae", tiny["store"], "--out", out, "--preset", "smoke", flag, value,
                   "--quiet"], flag)
    assert not out.exists()


def test_other_flags(tiny, tmp_path, capsys):
    fails(capsys, ["train", "heads", tiny["run"], "--lr", "inf", "--heads", "h2"], "--lr")
    fails(capsys, ["train", "heads", tiny["run"], "--seed", "-3", "--heads", "h2"], "--seed")
    assert not (tiny["run"] / "h2").exists()
    fails(capsys, predict_argv(tiny["run"], tiny["ds"], tmp_path / "x.csv") + ["--device", "tpu"], "--device")
    fails(capsys, predict_argv(tiny["run"], tiny["ds"], tmp_path / "x.csv") + ["--score-min", "nan"], "--score-min")
    fails(capsys, ["synth", tmp_path / "d", "--preset", "tiny", "--seed", "-1", "--quiet"], "--seed")
    a_file = tmp_path / "f"
    a_file.write_text("")
    fails(capsys, ["synth", tmp_path / "d", "--preset", "tiny", "--preview", a_file / "p.png", "--quiet"], "--preview")
    assert not (tmp_path / "d").exists()
    fails(capsys, ["preprocess", tiny["ds"], "--out", tmp_path / "s", "--score-min", "nan", "--quiet"], "--score-min")
    fails(capsys, ["preprocess", tiny["ds"], "--out", tmp_path / "s", "--visib-min", "nan", "--quiet"], "--visib-min")
    fails(capsys, ["evaluate", tiny["ds"], tiny["csv"], "--workers", "0"], "--workers")


# -------------------------------------------------------------------------------------------- class 5


def _first_test_image(ds: Path) -> Path:
    return sorted((ds / "test" / "000002" / "rgb").iterdir())[0]


@pytest.mark.parametrize("damage", ["truncate", "resize"])
def test_broken_or_mis_sized_image_is_an_error_everywhere(tiny, tmp_path, capsys, damage):
    import cv2

    ds = copy(tiny, "ds", tmp_path)
    img = _first_test_image(ds)
    if damage == "truncate":
        img.write_bytes(img.read_bytes()[: len(img.read_bytes()) // 2])
    else:
        cv2.imwrite(str(img), cv2.resize(cv2.imread(str(img)), (320, 240)))
    det = ds / "detections" / "synth-detector_test.json"
    store = tmp_path / "s"
    fails(capsys, ["preprocess", ds, "--split", "test", "--detections", det, "--out", store, "--size", "16",
                   "--workers", "1", "--quiet"], img.name)
    assert not (store / "test" / "manifest.json").exists()
    fails(capsys, predict_argv(tiny["run"], ds, tmp_path / "x.csv"), img.name)
    assert not (tmp_path / "x.csv").exists()
    fails(capsys, ["inspect", ds, "--rgb-sample", "100", "--quiet"], img.name)
    assert main(["preprocess", str(ds), "--split", "test", "--detections", str(det), "--out", str(store), "--size",
                 "16", "--workers", "1", "--quiet", "--skip-broken"]) == 0
    manifest = json.loads((store / "test" / "manifest.json").read_text())
    assert manifest["skipped"]["unreadable_image"] > 0
    capsys.readouterr()


def test_zero_camera_and_garbage_model(tiny, tmp_path, capsys):
    ds = copy(tiny, "ds", tmp_path)
    cam = ds / "test" / "000002" / "scene_camera.json"
    _edit_json(cam, lambda c: c[next(iter(c))].update(cam_K=[0.0] * 9))
    fails(capsys, ["inspect", ds, "--quiet"], "scene_camera.json", "cam_K")
    fails(capsys, predict_argv(tiny["run"], ds, tmp_path / "x.csv"), "scene_camera.json", "cam_K")
    ds2 = tmp_path / "ds2"
    shutil.copytree(tiny["ds"], ds2)
    (ds2 / "models" / "obj_000005.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\nx y\n")
    fails(capsys, ["inspect", ds2, "--quiet"], "obj_000005.ply")


# -------------------------------------------------------------------------------------------- class 6


def test_hostile_sizes(tiny, tmp_path, capsys):
    ds = copy(tiny, "ds", tmp_path)
    det = ds / "detections" / "synth-detector_test.json"
    dets = json.loads(det.read_text())
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    fails(capsys, predict_argv(tiny["run"], ds, tmp_path / "x.csv", det=deep), "deep.json", "deep")
    long_num = tmp_path / "long.json"
    long_num.write_text(json.dumps(dets).replace(str(dets[0]["scene_id"]), "9" * 5000, 1))
    fails(capsys, predict_argv(tiny["run"], ds, tmp_path / "x.csv", det=long_num), "long.json")
    dets[0]["bbox"] = [0, 0, 1e7, 1e7]
    dets[1]["bbox"] = [100, 100, 1, 1]
    det.write_text(json.dumps(dets))
    out = tmp_path / "y.csv"
    assert main([str(a) for a in predict_argv(tiny["run"], ds, out)]) == 0  # skipped with a warning each
    err = capsys.readouterr().err
    assert "over 4x" in err and "under 2" in err and "Traceback" not in err
    assert len(_rows(out)) == len(_rows(tiny["csv"])) - 2


# -------------------------------------------------------------------------------------------- class 7


def test_stale_heads_and_latents_after_a_new_cvae(tiny, tmp_path, capsys):
    from safetensors.torch import load_file, save_file

    run = copy(tiny, "run", tmp_path)
    model = run / "cvae" / "model.safetensors"
    tensors = load_file(str(model))
    save_file({k: v + 0.01 if v.is_floating_point() else v for k, v in tensors.items()}, str(model))
    fails(capsys, predict_argv(run, tiny["ds"], tmp_path / "x.csv"), "heads", "cvae_sha1", "train heads")
    fails(capsys, predict_argv(run, tiny["ds"], tmp_path / "x.csv", method="lut"), "train.safetensors", "cvae_sha1")
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.parametrize("flags, field", [(["--lr", "0.5"], "train.lr"), (["--seed", "7"], "train.seed"),
                                          (["--augment"], "train.augment"), (["--alpha", "0.3"], "train.alpha")])
def test_resume_with_changed_settings_is_refused(tiny, tmp_path, capsys, flags, field):
    run = copy(tiny, "run", tmp_path)
    config = (run / "config.json").read_bytes()
    fails(capsys, ["train", "cvae", "--out", run, "--resume", "--epochs", "2", "--quiet", *flags], field)
    assert (run / "config.json").read_bytes() == config


def test_resume_with_another_store_is_refused(tiny, tmp_path, capsys):
    run, store = copy(tiny, "run", tmp_path), copy(tiny, "store", tmp_path)
    fails(capsys, ["train", "cvae", store, "--out", run, "--resume", "--quiet"], "config.json", "store")


def test_preprocess_rebuilds_after_its_input_changed_and_locks_the_store(tiny, tmp_path, capsys):
    from cvampose.data.store import store_lock

    ds = copy(tiny, "ds", tmp_path)
    det = ds / "detections" / "synth-detector_test.json"
    argv = ["preprocess", str(ds), "--split", "test", "--detections", str(det), "--out", str(tmp_path / "s"),
            "--size", "16", "--workers", "1"]
    assert main(argv) == 0
    capsys.readouterr()
    assert main(argv) == 0
    assert "already complete" in capsys.readouterr().err
    gt = ds / "test" / "000002" / "scene_gt_info.json"
    _edit_json(gt, lambda g: g[next(iter(g))][0].update(visib_fract=0.5))
    assert main(argv) == 0
    assert "already complete" not in capsys.readouterr().err
    with store_lock(tmp_path / "s"):
        fails(capsys, argv, "another `cvampose preprocess`")


# -------------------------------------------------------------------------------------------- class 8


@pytest.mark.parametrize("which, method", [("cvae/model.safetensors", "cvam"), ("heads/model.safetensors", "cvam"),
                                           ("latents/train.safetensors", "lut")])
def test_non_finite_weights_are_refused_at_load(tiny, tmp_path, capsys, which, method):
    from safetensors.torch import load_file, save_file

    run = copy(tiny, "run", tmp_path)
    path = run / which
    tensors = load_file(str(path))
    name = next(k for k, v in tensors.items() if v.is_floating_point() and v.numel() > 1)
    tensors[name] = tensors[name].clone()
    tensors[name].view(-1)[0] = float("nan")
    save_file(tensors, str(path))
    out = tmp_path / "x.csv"
    fails(capsys, predict_argv(run, tiny["ds"], out, method=method), path.name, name)
    assert not out.exists()


# -------------------------------------------------------------------------------------------- class 9


def test_python_api_names_the_detection_and_field(tiny):
    from cvampose.inference.predict import Predictor

    pred = Predictor.from_run(tiny["run"], device="cpu")
    rgb = np.zeros((480, 640, 3), np.uint8)
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
    obj = pred.objects[0]
    good = {"obj_id": obj, "bbox": [100, 100, 50, 60], "score": 0.9}
    cases = [
        ([{**good, "bbox": ["a", "b", "c", "d"]}], K, "detections[0].bbox"),
        ([good, {**good, "score": "high"}], K, "detections[1].score"),
        ([[obj, [1, 2, 3, 4], 0.5]], K, "detections[0]"),
        ([None], K, "detections[0]"),
        ([{**good, "obj_id": obj + 0.7}], K, "detections[0].obj_id"),
        ([{**good, "bbox": [1, 2, 3]}], K, "detections[0].bbox"),
        ([good], np.diag([572.4, 573.6, 0.0]), "K"),
        ([good], np.eye(2), "K"),
        (None, K, "detections"),
    ]
    for dets, KK, field in cases:
        with pytest.raises(CvamInputError) as info:
            pred.predict(rgb, dets, KK)
        assert field in str(info.value)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = pred.predict(rgb, [{**good, "bbox": [100, 100, 1, 1]}, good], K)
    assert len(out) == 1 and len(caught) == 1 and "under 2" in str(caught[0].message)


# -------------------------------------------------------------------------------------------- class 10


def test_report_stops_on_broken_inputs_without_a_page(tiny, tmp_path, capsys):
    from safetensors.torch import load_file, save_file

    run = copy(tiny, "run", tmp_path)
    fails(capsys, ["report", run, tmp_path / "nope", "--quiet"], "nope", "DATASET")
    assert not (run / "report" / "report.md").exists()
    path = run / "cvae" / "model.safetensors"
    tensors = load_file(str(path))
    save_file({k: torch.full_like(v, float("nan")) if v.is_floating_point() else v for k, v in tensors.items()},
              str(path))
    fails(capsys, ["report", run, tiny["ds"], "--quiet"], "model.safetensors")
    assert not (run / "report" / "report.md").exists()


# -------------------------------------------------------------------------------------------- class 11


def test_stores_that_disagree(tiny, tmp_path, capsys):
    ds, det = tiny["ds"], tiny["det"]
    store = tmp_path / "s"
    common = ["--size", "16", "--workers", "1", "--quiet"]
    assert main(["preprocess", str(ds), "--split", "train_pbr", "--out", str(store), "--objects", "1,5",
                 "--target-supersample", "1", *common]) == 0
    assert main(["preprocess", str(ds), "--split", "test", "--detections", str(det), "--out", str(store),
                 *common]) == 0  # takes the train split's objects
    assert json.loads((store / "test" / "manifest.json").read_text())["objects"] == [1, 5]
    assert main(["preprocess", str(ds), "--split", "test", "--detections", str(det), "--out", str(store),
                 "--objects", "1,5,6", "--overwrite", *common]) == 0
    capsys.readouterr()
    fails(capsys, ["train", "cvae", store, "--out", tmp_path / "run", "--preset", "smoke", "--quiet"],
          "test", "manifest.json", "objects")
    assert not (tmp_path / "run" / "config.json").exists()


# -------------------------------------------------------------------------------------------- the sweep
# A property-style sweep: a few hundred seeded mutations of the tiny dataset, store, run and results CSV
# (truncations, wrong types, NaN/Inf, numbers too large for a float or too long to parse, wrong shapes), each
# fed to the command that reads it. Every one must end in exit 2 with one line naming the file, never a
# traceback, and leave nothing behind that looks complete. Files are mutated in place and restored.

BAD_TOKENS = ['"x"', "null", "true", "[]", "{}", "NaN", "Infinity", "-Infinity", "1e400", "9" * 5000, "[1, 2]"]


def _leaves(obj, path=()):
    """Every (path, value) of a JSON tree whose value is a number, string, bool or null."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, (*path, i))
    else:
        yield path, obj


def _with_token(obj, path, token: str) -> str:
    """``obj`` as JSON text with the leaf at ``path`` replaced by the raw ``token``."""
    import copy as _copy

    obj = _copy.deepcopy(obj)
    node = obj
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = "@@SWEEP@@"
    return json.dumps(obj).replace('"@@SWEEP@@"', token)


def _json_mutations(path: Path, rng, n_leaves: int, keep=lambda leaf_path: True):
    """(description, new bytes) of ``path``: leaves swapped for bad tokens, and truncations."""
    text = path.read_text()
    obj = json.loads(text)
    leaves = [p for p, _ in _leaves(obj) if keep(p)]
    for j in rng.choice(len(leaves), size=min(n_leaves, len(leaves)), replace=False):
        token = BAD_TOKENS[int(rng.integers(len(BAD_TOKENS)))]
        yield f"{path.name} {leaves[j]} = {token[:12]}", _with_token(obj, leaves[j], token).encode()
    body = text.rstrip()
    for cut in rng.integers(0, len(body) - 1, size=2):
        yield f"{path.name} cut at {cut}", body[: int(cut)].encode()
    yield f"{path.name} binary", b"\xff\xfe\x00garbage"


def _csv_mutations(csv: Path, rng, n: int):
    """(description, new bytes) of a results CSV: one bad cell per mutation, truncations, a bad header."""
    lines = _rows(csv)
    bad = {
        "id": ["x", "1.5", "", "nan", "1e400", "9" * 30],
        "score": ["x", "nan", "inf", "1e400", "", "1 2"],
        "R": ["0 0 0 0 0 0 0 0 0", "3 0 0 0 3 0 0 0 3", "1 0 0 0 1 0 0 0 -1", "1 0 0 0 1 0 0 0", "1 " * 10,
              "nan 0 0 0 1 0 0 0 1", "x 0 0 0 1 0 0 0 1", "1e400 0 0 0 1 0 0 0 1"],
        "t": ["1 2", "1 2 3 4", "nan 0 500", "0 0 inf", "x 0 500", ""],
        "time": ["x", "nan", "inf", ""],
    }
    kinds = ["id", "id", "id", "score", "R", "t", "time"]
    for _ in range(n):
        row = int(rng.integers(1, len(lines)))
        col = int(rng.integers(len(kinds)))
        values = bad[kinds[col]]
        cells = lines[row].split(",")
        cells[col] = values[int(rng.integers(len(values)))]
        out = [*lines[:row], ",".join(cells), *lines[row + 1:]]
        yield f"csv line {row + 1} col {col} = {cells[col][:12]!r}", ("\n".join(out) + "\n").encode()
    last = lines[-1]
    for cut in rng.integers(0, last.rindex(","), size=3):
        yield f"csv last line cut at {cut}", ("\n".join([*lines[:-1], last[: int(cut)]]) + "\n").encode()
    yield "csv header", ("\n".join(["scene_id,im_id,obj,score,R,t,time", *lines[1:]]) + "\n").encode()
    yield "csv binary", b"\xff\xfe" + csv.read_bytes()


def _array_mutations(split_dir: Path, rng):
    """(path, description, new bytes) of a store split's arrays: truncations, wrong dtypes/shapes, NaN poses."""
    import io

    for name in ("inputs.npy", "targets.npy"):
        data = (split_dir / name).read_bytes()
        for cut in (10, 128, int(rng.integers(129, len(data) - 1))):
            yield split_dir / name, f"{name} cut at {cut}", data[:cut]
    meta = dict(np.load(split_dir / "meta.npz"))
    changes = {
        "label float": ("label", meta["label"].astype(np.float32)),
        "label short": ("label", meta["label"][:-1]),
        "label out of range": ("label", meta["label"] + 100),
        "bbox shape": ("bbox", meta["bbox"][:, :3]),
        "R nan": ("R", np.where(np.arange(len(meta["R"]))[:, None, None] == 0, np.nan, meta["R"])),
        "R scaled": ("R", meta["R"] * 3),
        "t behind": ("t", meta["t"] * np.array([1, 1, -1])),
        "K missing": ("K", None),
    }
    for what, (col, value) in changes.items():
        m = dict(meta)
        if value is None:
            del m[col]
        else:
            m[col] = value
        buf = io.BytesIO()
        np.savez(buf, **m)
        yield split_dir / "meta.npz", f"meta.npz {what}", buf.getvalue()
    yield split_dir / "meta.npz", "meta.npz cut", (split_dir / "meta.npz").read_bytes()[:200]


def _sweep_cases(tiny: dict, ds: Path, rng):
    """(file to mutate, description, bytes, argv, name the error line must hold, output that must not appear)."""
    run, store, root = tiny["run"], tiny["store"], tiny["root"]
    inspect = ["inspect", ds, "--rgb-sample", "0", "--quiet"]
    scene = ds / "test" / "000002"
    for path in (ds / "camera.json", scene / "scene_gt.json", scene / "scene_gt_info.json",
                 scene / "scene_camera.json", ds / "models" / "models_info.json", ds / "test_targets_bop19.json",
                 ds / "detections" / "synth-detector_test.json"):
        for what, data in _json_mutations(path, rng, 20):
            yield path, what, data, inspect, path.name, None
    csv_out = root / "sweep_eval.json"
    for what, data in _csv_mutations(tiny["csv"], rng, 80):
        yield tiny["csv"], what, data, ["evaluate", ds, tiny["csv"], "--quiet", "--out", csv_out], "csv", csv_out
    train_argv = ["train", "cvae", store, "--out", root / "sweep_run", "--preset", "smoke", "--quiet"]
    used = ("objects", "size", "count")
    for split in ("train", "val"):
        path = store / split / "manifest.json"
        for what, data in _json_mutations(path, rng, 8, keep=lambda p: p[0] in used):
            yield path, what, data, train_argv, "manifest.json", root / "sweep_run" / "config.json"
        for path, what, data in _array_mutations(store / split, rng):
            yield path, what, data, train_argv, path.name, root / "sweep_run" / "config.json"
    out = root / "sweep.csv"
    pred = predict_argv(run, tiny["ds"], out)
    keep = lambda p: p[0] in ("objects", "crop_size", "border", "cvae")  # what predict reads from the run
    for what, data in _json_mutations(run / "config.json", rng, 30, keep=keep):
        yield run / "config.json", what, data, pred, "config.json", out
    for what, data in _json_mutations(run / "heads" / "config.json", rng, 30, keep=lambda p: p[0] in ("heads", "coding")):
        yield run / "heads" / "config.json", what, data, pred, "config.json", out
    for name in ("cvae/model.safetensors", "heads/model.safetensors"):
        data = (run / name).read_bytes()
        for cut in (0, 7, 100, int(rng.integers(101, len(data) - 1))):
            yield run / name, f"{name} cut at {cut}", data[:cut], pred, "model.safetensors", out


@pytest.mark.slow
def test_sweep_of_mutations_never_tracebacks(tiny, tmp_path, capsys):
    ds = tmp_path / "ds"  # a copy without model files: inspect then reads only the JSON (fast)
    shutil.copytree(tiny["ds"], ds, ignore=shutil.ignore_patterns("*.ply"))
    rng = np.random.default_rng(15)
    n = 0
    for path, what, data, argv, name, output in _sweep_cases(tiny, ds, rng):
        original = path.read_bytes()
        path.write_bytes(data)
        try:
            line = fails(capsys, argv, name)
        except AssertionError as exc:
            raise AssertionError(f"mutation {what}: {exc}") from None
        finally:
            path.write_bytes(original)
        assert output is None or not output.exists(), what
        assert line, what
        n += 1
    assert n >= 300


# -------------------------------------------------------------------------------- issue 29 (third sweep)


def runs(argv: list) -> bool:
    """``cvampose ARGV`` (paths as strings) exits 0."""
    return main([str(a) for a in argv]) == 0


def _hypotheses_of(csv: Path) -> list[dict]:
    return json.loads((csv.parent / (csv.stem + "_hypotheses.json")).read_text())["estimates"]


def test_hypotheses_are_one_ranking_bounded_by_the_head(tiny, tmp_path, capsys):
    """Classes 1 and 2: `predict --hypotheses K` gives the first K of one ranking (K = 3 is the first 3 of the
    head's maximum, K = 1 is the CSV's pose to the bit), and a K past the head's maximum is one line naming
    the flag and the maximum, with nothing written; the API the same, numpy integers included."""
    from cvampose.bop.results import read_results_csv
    from cvampose.inference.predict import Predictor

    run, ds = tiny["run"], tiny["ds"]
    top = Predictor.from_run(run, device="cpu").max_hypotheses()
    assert top == 147  # the cpu recipe's 4,096-cell grid: its modes every row has
    files = {}
    for k in (1, 3, top):
        files[k] = tmp_path / f"k{k}" / "cvam_ds-test.csv"
        assert runs(predict_argv(run, ds, files[k]) + ["--hypotheses", str(k)])
    rows = read_results_csv(files[1])
    first, three, every = (_hypotheses_of(files[k]) for k in (1, 3, top))
    assert len(first) == len(three) == len(every) == len(rows) > 0
    for row, a, b, c in zip(rows, first, three, every):
        assert [len(x["hypotheses"]) for x in (a, b, c)] == [1, 3, top]
        assert np.array_equal(np.reshape(a["hypotheses"][0]["R"], (3, 3)), row.R_m2c)  # the CSV's pose
        assert b["hypotheses"] == c["hypotheses"][:3] and a["hypotheses"] == c["hypotheses"][:1]
        R = np.reshape([h["R"] for h in c["hypotheses"]], (-1, 3, 3))
        cos = (np.einsum("aij,bij->ab", R, R) - 1) / 2  # distinct modes: no copies at probability 0
        assert (cos - 2 * np.eye(len(R))).max() < 0.9999
        assert all(0 < h["probability"] <= 1 for h in c["hypotheses"])
    out = tmp_path / "over" / "cvam_ds-test.csv"
    with within(60):  # an unbounded K would take memory for ever
        fails(capsys, predict_argv(run, ds, out) + ["--hypotheses", str(top + 1)], "--hypotheses", f"<= {top}",
              "4,096")
        fails(capsys, predict_argv(run, ds, out) + ["--hypotheses", "1000000000"], "--hypotheses", f"<= {top}")
    assert not out.parent.exists()
    pred = Predictor.from_run(run, device="cpu")
    rgb = np.zeros((480, 640, 3), np.uint8)
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
    det = [{"obj_id": pred.objects[0], "bbox": [100, 100, 50, 60], "score": 0.9}]
    one = pred.predict(rgb, det, K, hypotheses=np.int64(1), refine=False)[0]
    assert np.array_equal(one["hypotheses"][0]["R"], one["R"])
    for bad in (top + 1, 10**9, "3", np.float64(3.0)):
        with pytest.raises(CvamInputError, match="hypotheses"), within(60):
            pred.predict(rgb, det, K, hypotheses=bad)


def test_vis_checks_its_hypotheses_file_as_a_results_csv(tiny, tmp_path, capsys):
    """Class 4: a hypotheses file is checked as a results CSV is (a rotation, finite, probabilities in [0, 1])
    and must be the CSV's own (every row, in order, at the row's t): one line each, nothing drawn; a file too
    large for the CSV's rows is refused before it is parsed."""
    run, ds = tiny["run"], tiny["ds"]
    csv = tmp_path / "good" / "cvam_ds-test.csv"
    assert runs(predict_argv(run, ds, csv) + ["--hypotheses", "3"])
    hyp = csv.parent / "cvam_ds-test_hypotheses.json"
    good = json.loads(hyp.read_text())
    other = tmp_path / "other" / "cvam_ds-test.csv"  # a stale file of another run on the same detections
    assert runs(["train", "heads", run, "--heads", "heads-other", "--epochs", "2", "--min-steps", "0", "--seed", "7",
                 "--threads", "1", "--quiet", "--rotation-decoder", "head"])
    assert runs(predict_argv(run, ds, other) + ["--hypotheses", "3", "--heads", "heads-other"])
    shutil.rmtree(run / "heads-other")
    vis_out = tmp_path / "vis"

    def mutated(change) -> Path:
        data = json.loads(json.dumps(good))
        change(data)
        path = tmp_path / "bad_hypotheses.json"
        path.write_text(json.dumps(data))
        return path

    def h0(data):
        return data["estimates"][0]["hypotheses"][0]

    cases = [
        (lambda d: h0(d).update(R=[float("nan")] * 9), "estimates[0].hypotheses[0].R", "not finite"),
        (lambda d: h0(d).update(R=(5 * np.eye(3)).reshape(-1).tolist()), "hypotheses[0].R", "not a rotation"),
        (lambda d: h0(d).update(probability=7.5), "hypotheses[0].probability", "[0, 1]"),
        (lambda d: h0(d).update(t=[1e30, 1e30, 1e30]), "hypotheses[0].t", "another prediction"),
        (lambda d: h0(d).update(t=[float("inf"), 0, 1]), "hypotheses[0].t", "not finite"),
        (lambda d: h0(d).update(R=["1"] * 9), "hypotheses[0]", "9 numbers"),
        (lambda d: d["estimates"][0].update(hypotheses=[]), "estimates[0].hypotheses", "1 to"),
        (lambda d: d["estimates"].pop(), "estimates", "match"),
        (lambda d: [e.update(scene_id=e["scene_id"] + 100) for e in d["estimates"]], "estimates", "0 match"),
    ]
    for change, *names in cases:
        fails(capsys, ["vis", ds, csv, "--out", vis_out, "--quiet", "--hypotheses", mutated(change)], *names)
    fails(capsys, ["vis", ds, csv, "--out", vis_out, "--quiet", "--hypotheses",
                   other.parent / "cvam_ds-test_hypotheses.json"], "another prediction")
    big = tmp_path / "big_hypotheses.json"
    with open(big, "wb") as f:
        f.truncate(len(_rows(csv)) * 1024 * 1024 + 10**6)  # sparse: larger than the CSV's rows can take
    fails(capsys, ["vis", ds, csv, "--out", vis_out, "--quiet", "--hypotheses", big], "big_hypotheses.json", "bytes")
    assert not vis_out.exists()
    assert runs(["vis", ds, csv, "--out", vis_out, "--n", "1", "--quiet", "--hypotheses", hyp])


def test_a_results_csv_and_its_hypotheses_are_one_output(tiny, tmp_path, capsys, monkeypatch):
    """Class 9: `predict --hypotheses` on a full disk leaves neither file new; predicting into a CSV without
    --hypotheses removes the hypotheses of the CSV it replaces; `--out NAME_hypotheses.json` is refused."""
    import errno

    run, ds = tiny["run"], tiny["ds"]
    csv = tmp_path / "cvam_ds-test.csv"
    hyp = tmp_path / "cvam_ds-test_hypotheses.json"
    assert runs(predict_argv(run, ds, csv) + ["--hypotheses", "2"])
    before = csv.read_bytes(), hyp.read_bytes()
    real_write_text = Path.write_text

    def full_disk(self, text, *args, **kwargs):
        if "_hypotheses" in self.name:  # the hypotheses file's temporary file
            raise OSError(errno.ENOSPC, "No space left on device", str(self))
        return real_write_text(self, text, *args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(Path, "write_text", full_disk)
        fails(capsys, predict_argv(run, ds, csv) + ["--hypotheses", "5"], "cvam_ds-test_hypotheses.json",
              "no space left")
    assert (csv.read_bytes(), hyp.read_bytes()) == before  # the old pair, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == [csv.name, hyp.name]  # no temporary file left
    assert runs(predict_argv(run, ds, csv))
    assert csv.exists() and not hyp.exists()  # no stale hypotheses beside the new CSV
    assert "removed" in capsys.readouterr().err
    fails(capsys, predict_argv(run, ds, tmp_path / "a_hypotheses.json"), "--out", "a.csv")
    assert not (tmp_path / "a_hypotheses.json").exists()


def test_no_output_goes_into_a_bop_dataset(tiny, tmp_path, capsys):
    """Class 9: no command writes into a BOP dataset folder, its own input or not (export, demo)."""
    other = copy(tiny, "ds", tmp_path)  # a dataset that is no input of these commands
    before = sorted(str(p) for p in other.rglob("*"))
    fails(capsys, ["export", tiny["run"], "--out", other / "test" / "000002" / "m.onnx"], "--out", "BOP dataset")
    fails(capsys, ["demo", "--out", other, "--quick"], "--out", "BOP dataset")
    fails(capsys, ["demo", "--out", other / "demo", "--quick"], "--out", "BOP dataset")
    fails(capsys, ["report", tiny["run"], "--out", other / "report", "--quiet"], "--out", "BOP dataset")
    assert sorted(str(p) for p in other.rglob("*")) == before


def test_one_rule_for_numbers_in_the_python_api(tiny):
    """Class 10: numpy numbers are numbers, strings are not, wherever the API takes numbers."""
    from cvampose.inference.predict import Predictor

    pred = Predictor.from_run(tiny["run"], device="cpu")
    rgb = np.zeros((480, 640, 3), np.uint8)
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
    good = {"obj_id": pred.objects[0], "bbox": [100, 100, 50, 60], "score": 0.9}
    ref = pred.predict(rgb, [good], K)[0]
    numpy_det = {"obj_id": np.int32(pred.objects[0]), "bbox": np.array([100, 100, 50, 60], np.float32),
                 "score": np.float32(0.9)}
    same = pred.predict(rgb, [numpy_det], K.astype(np.float32), hypotheses=np.int64(1))[0]
    assert np.allclose(same["R"], ref["R"]) and np.allclose(same["t"], ref["t"])
    for det, KK, field in (({**good, "bbox": ["1", "2", "3", "4"]}, K, "detections[0].bbox"),
                           ({**good, "bbox": np.array(["1", "2", "3", "4"])}, K, "detections[0].bbox"),
                           ({**good, "bbox": [100, 100, "50", 60]}, K, "detections[0].bbox"),
                           ({**good, "bbox": [True, 1, 2, 3]}, K, "detections[0].bbox"),
                           ({**good, "score": "0.9"}, K, "detections[0].score"),
                           ({**good, "obj_id": str(pred.objects[0])}, K, "detections[0].obj_id"),
                           (good, K.astype(str), "K")):
        with pytest.raises(CvamInputError, match=field.replace("[", r"\[").replace("]", r"\]")):
            pred.predict(rgb, [det], KK)
    from cvampose.bop.dataset import BopDataset
    from cvampose.bop.detections import read_detections

    ds, dets = BopDataset(tiny["ds"], split="test"), read_detections(tiny["det"])
    assert len(pred.predict_many(ds, dets, progress=False, score_min=np.float32(0.0))) > 0
    with pytest.raises(CvamInputError, match="score_min"):
        pred.predict_many(ds, dets, progress=False, score_min="0.5")
