"""Faults and hostile files (issue 22), beside ``test_bad_input.py`` and on its tiny pipeline: a worker's
error never hangs a command, zero targets is never scored, a rerun of vis never mixes two runs, no library
warning on stderr, dataset names as typed, a full disk is one line, outputs never overwrite inputs, hostile
ONNX graphs are refused before inference, one writer per run folder and a rebuilt store is noticed.

Every probe: exit 2, one stderr line naming the file / flag / field, no traceback, no input file changed."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from conftest import within as conftest_within
from cvampose.cli import main
from cvampose.errors import CvamInputError
from test_bad_input import _build, copy, fails, predict_argv

GARBAGE_PLY = b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\nx y\n"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> dict[str, Path]:
    return _build(tmp_path_factory.mktemp("faults"))


def tree_hash(*roots: Path) -> dict[str, str]:
    """SHA-1 of every file under ``roots`` (lock files aside): "no input file changed" is this, unchanged."""
    out = {}
    for root in roots:
        paths = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        for p in paths:
            if p.name != ".lock":
                out[str(p)] = hashlib.sha1(p.read_bytes()).hexdigest()
    return out


def within(seconds: int):
    """Fail (TimeoutError) instead of hanging: a hung pool in this process is interrupted by SIGALRM."""
    return conftest_within(seconds, "a hang")


def cli_subprocess(argv: list, timeout: int = 120) -> subprocess.CompletedProcess:
    """``cvampose ARGV`` as its own process (the real console path, default workers), killed after ``timeout``."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "cvampose", *map(str, argv)], capture_output=True, text=True,
                          timeout=timeout, env=env)


def one_line(proc: subprocess.CompletedProcess, *names: str) -> str:
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and len(lines) == 1, proc.stderr
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


# --------------------------------------------------------------------------- class 1: worker errors never hang


def test_errors_cross_a_process_boundary_intact():
    from cvampose.data.crop import CropError
    from cvampose.demo.pipeline import StageFailed
    from cvampose.errors import TrainingDiverged

    for exc in (CvamInputError("a/b.json", "field", "problem"), CvamInputError(None, None, "only"),
                TrainingDiverged(3, "heads"), CropError("zero_size", "box of zero size"),
                StageFailed("predict", 2, "detail")):
        back = pickle.loads(pickle.dumps(exc))
        assert type(back) is type(exc) and str(back) == str(exc) and vars(back) == vars(exc)


def _raise_input_error(task):
    if task == 3:
        raise CvamInputError(f"file{task}.json", "field", "bad")
    return task * 2


class _Unpicklable(Exception):
    def __init__(self, a, b):
        super().__init__(f"{a} {b}")


def _raise_unpicklable(task):
    raise _Unpicklable(task, "x")


def _bad_init():
    raise CvamInputError("init.json", None, "broken in the initializer")


def test_worker_pool_stops_on_the_first_error():
    from cvampose.workers import WorkerPool, pool_map

    with within(60):
        assert pool_map(_raise_input_error, [1, 2], 2) == [2, 4]
        with pytest.raises(CvamInputError, match="file3.json: field: bad"):
            pool_map(_raise_input_error, range(10), 2)
        with pytest.raises(RuntimeError, match="_Unpicklable in a worker process: 1 x"):
            pool_map(_raise_unpicklable, [1, 2], 2)
        with pytest.raises(CvamInputError, match="init.json"):  # a raising initializer does not respawn forever
            pool_map(_raise_input_error, [1, 2], 2, initializer=_bad_init)
        # (a KeyboardInterrupt raised inside a worker is not probed here: workers ignore SIGINT, so it cannot
        # happen from Ctrl-C, and multiprocessing.Pool.terminate() after a worker died that way can block on
        # the queue lock the dead worker held)
        with WorkerPool(2) as pool:
            it = pool.imap(_raise_input_error, range(6))
            assert next(it) == 0
        assert pool._pool is None  # terminated and joined on leaving the block


def _edit_gt(ds: Path, fn) -> None:
    path = ds / "test" / "000002" / "scene_gt.json"
    gt = json.loads(path.read_text())
    fn(gt[next(iter(gt))][0])
    path.write_text(json.dumps(gt))


EVAL_PROBES = {
    "no GT": (lambda ds: (ds / "test" / "000002" / "scene_gt.json").unlink(), ["scene_gt.json", "not there"]),
    "no depth folder": (lambda ds: shutil.rmtree(ds / "test" / "000002" / "depth"), ["000000.png", "depth"]),
    "one depth PNG missing": (lambda ds: (ds / "test" / "000002" / "depth" / "000001.png").unlink(),
                              ["000001.png", "depth"]),
    "R of 8 numbers": (lambda ds: _edit_gt(ds, lambda g: g.update(cam_R_m2c=g["cam_R_m2c"][:8])),
                       ["scene_gt.json", "cam_R_m2c", "9 numbers"]),
    "garbage eval PLY": (lambda ds: (ds / "models_eval" / "obj_000005.ply").write_bytes(GARBAGE_PLY),
                         ["models_eval/obj_000005.ply"]),
}


@pytest.mark.parametrize("probe", list(EVAL_PROBES))
def test_evaluate_with_a_bad_file_gives_its_line_with_any_workers(tiny, tmp_path, capsys, probe):
    damage, names = EVAL_PROBES[probe]
    ds = copy(tiny, "ds", tmp_path)
    damage(ds)
    before = tree_hash(ds, tiny["csv"])
    for workers in (["--workers", "2"], ["--workers", "1"], []):
        with within(90):
            fails(capsys, ["evaluate", ds, tiny["csv"], "--quiet", "--out", tmp_path / "e.json", *workers], *names)
        assert not (tmp_path / "e.json").exists()
    assert tree_hash(ds, tiny["csv"]) == before


def test_preprocess_with_a_garbage_model_gives_its_line_with_any_workers(tiny, tmp_path, capsys):
    ds = copy(tiny, "ds", tmp_path)
    (ds / "models" / "obj_000005.ply").write_bytes(GARBAGE_PLY)
    before = tree_hash(ds)
    for workers in (["--workers", "2"], []):
        store = tmp_path / f"store{len(workers)}"
        with within(90):
            fails(capsys, ["preprocess", ds, "--split", "train_pbr", "--out", store, "--size", "16",
                           "--target-supersample", "1", "--quiet", *workers], "models/obj_000005.ply")
        assert not (store / "train" / "manifest.json").exists() and not (store / "val" / "manifest.json").exists()
    assert tree_hash(ds) == before


def test_the_console_command_never_hangs_on_a_worker_error(tiny, tmp_path):
    """The real console path (its own process, default workers) under a timeout: a hang fails the test."""
    ds = copy(tiny, "ds", tmp_path)
    (ds / "models_eval" / "obj_000005.ply").write_bytes(GARBAGE_PLY)
    one_line(cli_subprocess(["evaluate", ds, tiny["csv"], "--quiet"]), "obj_000005.ply")
    shutil.copy(tiny["ds"] / "models_eval" / "obj_000005.ply", ds / "models_eval" / "obj_000005.ply")
    (ds / "models" / "obj_000005.ply").write_bytes(GARBAGE_PLY)
    one_line(cli_subprocess(["preprocess", ds, "--split", "train_pbr", "--out", tmp_path / "s", "--size", "16",
                             "--target-supersample", "1", "--quiet", "--workers", "2"]), "obj_000005.ply")


# --------------------------------------------------------------------------- class 12: a score over nothing


def test_zero_targets_is_never_scored(tiny, tmp_path, capsys):
    ds, csv = tiny["ds"], tiny["csv"]
    header_only = tmp_path / "cvam_ds-test.csv"
    header_only.write_text(csv.read_text().splitlines()[0] + "\n")
    fails(capsys, ["evaluate", ds, header_only, "--protocol", "paper", "--quiet", "--out", tmp_path / "e.json"],
          "--protocol paper", "no target kept")
    dets = json.loads(tiny["det"].read_text())
    low = tmp_path / "low.json"
    low.write_text(json.dumps([dict(d, score=0.5) for d in dets]))
    fails(capsys, ["evaluate", ds, csv, "--protocol", "paper", "--detections", low, "--quiet"],
          "--protocol paper", "no target kept", "0.9")
    elsewhere = tmp_path / "elsewhere.json"
    elsewhere.write_text(json.dumps([dict(d, scene_id=7) for d in dets]))
    fails(capsys, ["evaluate", ds, csv, "--protocol", "paper", "--detections", elsewhere, "--quiet"], "no target kept")
    no_targets = tmp_path / "targets.json"
    no_targets.write_text("[]")
    for protocol in ("bop", "paper"):
        fails(capsys, ["evaluate", ds, csv, "--targets", no_targets, "--protocol", protocol, "--quiet"], "targets",
              "nothing to score")
    assert not (tmp_path / "e.json").exists()
    # the BOP protocol scores an empty CSV over the targets that exist: misses count, AR 0 is a real score
    assert main(["evaluate", str(ds), str(header_only), "--quiet", "--out", str(tmp_path / "e.json")]) == 0
    assert json.loads((tmp_path / "e.json").read_text())["n_targets"] > 0
    capsys.readouterr()


def test_predict_refuses_an_empty_detection_list_up_front(tiny, tmp_path, capsys):
    empty = tmp_path / "empty.json"
    empty.write_text("[]")
    out = tmp_path / "out"
    fails(capsys, predict_argv(tiny["run"], tiny["ds"], str(out) + "/", det=empty), "empty.json", "no detections")
    assert not out.exists()
    # as preprocess refuses the same file
    fails(capsys, ["preprocess", tiny["ds"], "--split", "test", "--detections", empty, "--out", tmp_path / "s",
                   "--size", "16", "--quiet"], "empty.json", "no detections")
    other = tmp_path / "other.json"
    other.write_text(json.dumps([dict(d, scene_id=9) for d in json.loads(tiny["det"].read_text())]))
    fails(capsys, predict_argv(tiny["run"], tiny["ds"], tmp_path / "x.csv", det=other), "other.json", "image")
    assert not (tmp_path / "x.csv").exists()


# --------------------------------------------------------------------------- class 13: vis reruns


def test_vis_rerun_lists_exactly_what_it_drew(tiny, tmp_path, capsys):
    out = tmp_path / "vis"
    out.mkdir()
    old = [f"vis_000002_{i:06d}.png" for i in range(60)]
    for name in old:
        (out / name).write_bytes(b"old png")
    (out / "index.html").write_text("".join(f"<img src='{n}'>" for n in old))
    (out / "notes.txt").write_text("mine")
    assert main(["vis", str(tiny["ds"]), str(tiny["csv"]), "--out", str(out), "--n", "1", "--quiet"]) == 0
    capsys.readouterr()
    pngs = sorted(p.name for p in out.glob("vis_*.png"))
    index = (out / "index.html").read_text()
    assert len(pngs) == 1 and index.count("<img") == 1 and pngs[0] in index
    assert (out / pngs[0]).read_bytes() != b"old png"
    assert (out / "notes.txt").read_text() == "mine"


# --------------------------------------------------------------------------- class 14: no library warnings


def test_figures_without_data_warn_nothing(tmp_path, caplog):
    from cvampose.eval.plots import library_warnings_as_notes, plot_centre_error_boxes, plot_mspd_recall_boxes

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plot_mspd_recall_boxes({"cvam": {}, "lut": {}}, tmp_path / "a.png")
        plot_centre_error_boxes({}, tmp_path / "b.png")
    with library_warnings_as_notes("figure x"):
        warnings.warn("a library's\nmulti-line warning", UserWarning)
    assert [r.getMessage() for r in caplog.records] == ["figure x: a library's"]


def test_report_on_a_split_without_gt_prints_no_library_warning(tiny, tmp_path, capsys):
    ds, run = copy(tiny, "ds", tmp_path), copy(tiny, "run", tmp_path)
    for name in ("scene_gt.json", "scene_gt_info.json"):
        (ds / "test" / "000002" / name).unlink()
    rc = main(["report", str(run), str(ds), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 0 and "Warning" not in err and "Traceback" not in err and ".py:" not in err, err


# --------------------------------------------------------------------------- class 11: dataset names


def test_a_symlinked_dataset_is_the_name_typed(tiny, tmp_path):
    from cvampose.bop.conventions import name_from_root
    from cvampose.bop.dataset import BopDataset

    base = copy(tiny, "ds", tmp_path)
    base = base.rename(tmp_path / "lmo_base")
    (tmp_path / "lmo").symlink_to(base, target_is_directory=True)
    assert name_from_root(tmp_path / "lmo") == "lmo" and name_from_root(str(tmp_path / "lmo") + "/") == "lmo"
    assert BopDataset(tmp_path / "lmo").name == "lmo"
    cwd = os.getcwd()
    try:
        os.chdir(tmp_path / "lmo")
        assert name_from_root("../lmo") == "lmo"
    finally:
        os.chdir(cwd)


def test_a_name_the_results_file_cannot_carry_is_refused_up_front(tiny, tmp_path, capsys):
    ds = copy(tiny, "ds", tmp_path).rename(tmp_path / "my-data")
    out = tmp_path / "res"
    fails(capsys, predict_argv(tiny["run"], ds, str(out) + "/"), "my-data", "--dataset-name")
    assert not out.exists()
    csv = tmp_path / "cvam_my-data-test.csv"  # as an older version wrote it
    shutil.copy(tiny["csv"], csv)
    fails(capsys, ["evaluate", ds, csv, "--quiet"], "cvam_my-data-test.csv", "my-data", "--dataset-name")
    assert main([str(a) for a in predict_argv(tiny["run"], ds, str(out) + "/") + ["--dataset-name", "mydata"]]) == 0
    assert (out / "cvam_mydata-test.csv").is_file()
    assert main(["evaluate", str(ds), str(out / "cvam_mydata-test.csv"), "--quiet"]) == 0
    capsys.readouterr()


# --------------------------------------------------------------------------- class 9: a full disk


def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _no_tmp_left(folder: Path) -> None:
    assert not [p for p in folder.rglob(".*tmp*")], list(folder.rglob(".*tmp*"))


def test_atomic_writes_on_a_full_disk(tmp_path, monkeypatch):
    from cvampose import fileio
    from cvampose.run.checkpoint import save_tensors

    target = tmp_path / "out" / "a.json"
    real_open = open

    def full_open(path, mode="r", *args, **kwargs):
        f = real_open(path, mode, *args, **kwargs)
        if "w" in mode:
            f.write = _enospc
        return f

    monkeypatch.setattr(fileio, "open", full_open, raising=False)
    for write in (lambda: fileio.write_json(target, {"a": 1}), lambda: fileio.write_text(target, "x"),
                  lambda: fileio.write_bytes(target, b"x")):
        with pytest.raises(CvamInputError, match="a.json: cannot write it: no space left"):
            write()
    monkeypatch.undo()
    monkeypatch.setattr(fileio.os, "replace", _enospc)
    with pytest.raises(CvamInputError, match="a.json: cannot write it: no space left"):
        fileio.write_json(target, {"a": 1})
    monkeypatch.undo()
    import torch
    from safetensors import SafetensorError

    def full_save(*args, **kwargs):
        raise SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")

    monkeypatch.setattr("cvampose.run.checkpoint.save_file", full_save)
    with pytest.raises(CvamInputError, match="m.safetensors: cannot write it: no space left"):
        save_tensors(tmp_path / "out" / "m.safetensors", {"w": torch.zeros(2)})
    assert not [p for p in (tmp_path / "out").iterdir() if p.is_file()]
    _no_tmp_left(tmp_path)


def test_commands_on_a_full_disk_say_which_file(tiny, tmp_path, capsys, monkeypatch):
    run = copy(tiny, "run", tmp_path)
    heads = run / "heads" / "model.safetensors"
    before = heads.read_bytes()

    def full_save(*args, **kwargs):
        from safetensors import SafetensorError

        raise SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")

    monkeypatch.setattr("cvampose.run.checkpoint.save_file", full_save)
    fails(capsys, ["train", "heads", run, "--epochs", "1", "--threads", "1", "--quiet"], "model.safetensors",
          "no space left")
    assert heads.read_bytes() == before  # the earlier heads are still the ones there
    monkeypatch.undo()
    monkeypatch.setattr(os, "posix_fallocate", _enospc)
    store = tmp_path / "store"
    fails(capsys, ["preprocess", tiny["ds"], "--split", "test", "--detections", tiny["det"], "--out", store,
                   "--size", "16", "--workers", "1", "--quiet"], "inputs.npy", "no space left")
    assert not (store / "test" / "manifest.json").exists()
    monkeypatch.undo()
    from cvampose import fileio

    monkeypatch.setattr(fileio.os, "replace", _enospc)
    fails(capsys, ["evaluate", tiny["ds"], tiny["csv"], "--workers", "1", "--quiet", "--out", tmp_path / "e.json"],
          "e.json", "no space left")
    assert not (tmp_path / "e.json").exists()
    _no_tmp_left(tmp_path)


# --------------------------------------------------------------------------- class 2: outputs never overwrite inputs


def test_no_output_overwrites_an_input(tiny, tmp_path, capsys):
    ds, run, csv, det = tiny["ds"], tiny["run"], tiny["csv"], tiny["det"]
    before = tree_hash(ds, run / "config.json", run / "cvae", run / "heads", run / "latents", csv, tiny["store"])
    for out in (ds / "models" / "models_info.onnx", ds / "test_targets_bop19.onnx", ds / "test" / "g.onnx",
                run / "heads" / "g.onnx", run / "config.onnx", tiny["store"] / "train" / "g.onnx"):
        fails(capsys, ["export", run, "--out", out], "--out", str(out.name))
    foreign = tmp_path / "models_info.onnx"  # a .json there that is not an export description
    foreign.with_suffix(".json").write_text('{"1": {"diameter": 10}}')
    fails(capsys, ["export", run, "--out", foreign], "--out", "models_info.json")
    for out in (det, run / "config.json", run / "heads" / "model.safetensors", ds / "camera.json"):
        fails(capsys, predict_argv(run, ds, out), "--out")
    targets = ds / "test_targets_bop19.json"
    shutil.copy(targets, tmp_path / "targets.json")
    for extra in (["--out", csv], ["--out", tmp_path / "targets.json", "--targets", tmp_path / "targets.json"],
                  ["--eval-dir", ds / "eval"], ["--eval-dir", ds]):
        fails(capsys, ["evaluate", ds, csv, "--quiet", *extra], "input")
    for out in (ds, ds / "vis", ds / "test"):
        fails(capsys, ["vis", ds, csv, "--out", out, "--quiet"], "--out", "input")
    assert tree_hash(ds, run / "config.json", run / "cvae", run / "heads", run / "latents", csv,
                     tiny["store"]) == before
    assert not list(tmp_path.glob("*.onnx")) and not (ds / "vis").exists() and not (ds / "eval").exists()


# --------------------------------------------------------------------------- class 3: hostile ONNX graphs


@pytest.fixture(scope="module")
def exported(tiny, tmp_path_factory):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    out = tmp_path_factory.mktemp("onnx") / "model.onnx"
    assert main(["export", str(tiny["run"]), "--out", str(out)]) == 0
    return out


def _onnx_argv(tiny, onnx, out):
    return predict_argv(tiny["run"], tiny["ds"], out) + ["--backend", "onnx", "--onnx", onnx]


def test_hostile_onnx_graphs_are_refused_before_inference(tiny, exported, tmp_path, capsys):
    data = exported.read_bytes()
    desc = exported.with_suffix(".json").read_bytes()
    out = tmp_path / "x.csv"
    cases = {"truncated": data[: len(data) // 2], "random": np.random.default_rng(0).bytes(4096),
             "older": data[:-1] + bytes([data[-1] ^ 1])}
    for name, graph in cases.items():
        bad = tmp_path / f"{name}.onnx"
        bad.write_bytes(graph)
        bad.with_suffix(".json").write_bytes(desc)  # under this run's description
        fails(capsys, _onnx_argv(tiny, bad, out), f"{name}.onnx", "export it again")
        assert not out.exists()
    other_size = tmp_path / "size.onnx"
    other_size.write_bytes(data)
    meta = json.loads(desc)
    other_size.with_suffix(".json").write_text(json.dumps(dict(meta, input_size=meta["input_size"] * 2)))
    fails(capsys, _onnx_argv(tiny, other_size, out), "size.json", "input_size")
    other_objects = tmp_path / "objects.onnx"
    other_objects.write_bytes(data)
    other_objects.with_suffix(".json").write_text(json.dumps(dict(meta, objects=[1, 5])))
    fails(capsys, _onnx_argv(tiny, other_objects, out), "objects.json", "objects")
    assert not out.exists()


def test_the_runs_own_damaged_export_is_made_again(tiny, tmp_path):
    pytest.importorskip("onnxruntime")
    from cvampose.inference.export import OnnxPoseSession, ensure_export

    run = copy(tiny, "run", tmp_path)
    graph = ensure_export(run)
    good = graph.read_bytes()
    graph.write_bytes(good[:1000])  # truncated under its own, still current description
    assert ensure_export(run) == graph and graph.read_bytes() == good  # exported again (deterministic)
    OnnxPoseSession(graph)


def test_a_graph_of_another_signature_is_refused(tiny, exported, tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    from cvampose.inference.export import OnnxPoseSession

    meta = json.loads(exported.with_suffix(".json").read_text())
    s = meta["input_size"]
    x = helper.make_tensor_value_info("crops", TensorProto.FLOAT, ["batch", 3, s + 1, s + 1])
    y = helper.make_tensor_value_info("rot6d", TensorProto.FLOAT, ["batch", 3, s + 1, s + 1])
    graph = helper.make_graph([helper.make_node("Identity", ["crops"], ["rot6d"])], "g", [x], [y])
    path = tmp_path / "sig.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    meta["onnx_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    path.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(CvamInputError, match="sig.onnx: inputs"):
        OnnxPoseSession(path)


# --------------------------------------------------------------------------- class 6: one writer per run


def test_one_writer_per_run_folder(tiny, tmp_path, capsys):
    from cvampose.data.store import store_lock
    from cvampose.fileio import folder_lock, run_lock

    run = copy(tiny, "run", tmp_path)
    before = tree_hash(run)
    with run_lock(run, "train cvae"):
        fails(capsys, ["train", "heads", run, "--epochs", "1", "--threads", "1", "--quiet"], str(run), "another")
        fails(capsys, ["train", "cvae", tiny["store"], "--out", run, "--preset", "smoke", "--epochs", "1",
                       "--quiet"], str(run), "another")
    assert tree_hash(run) == before
    store = copy(tiny, "store", tmp_path)
    with folder_lock(store, "busy", shared=True):  # what a training holds on its store
        fails(capsys, ["preprocess", tiny["ds"], "--split", "test", "--detections", tiny["det"], "--out", store,
                       "--size", "16", "--workers", "1", "--quiet", "--overwrite"], "a training is reading it")
    with store_lock(store):
        fails(capsys, ["train", "cvae", store, "--out", tmp_path / "r2", "--preset", "smoke", "--quiet"],
              "preprocess", "rewriting")
    assert not (tmp_path / "r2").exists()  # a refused training leaves no folder behind


def test_a_store_rebuilt_since_training_is_named(tiny, tmp_path, capsys):
    run, store = copy(tiny, "run", tmp_path), copy(tiny, "store", tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    assert set(cfg["store_manifests"]) >= {"train", "val"}
    cfg["store"] = str(store)
    (run / "config.json").write_text(json.dumps(cfg))
    manifest = store / "train" / "manifest.json"
    m = json.loads(manifest.read_text())
    manifest.write_text(json.dumps(dict(m, created="2000-01-01T00:00:00+00:00")))  # as a rebuild with other crops
    fails(capsys, ["train", "heads", run, "--heads", "h2", "--epochs", "1", "--threads", "1", "--quiet"],
          "train/manifest.json", "rebuilt")
    fails(capsys, predict_argv(run, tiny["ds"], tmp_path / "x.csv", method="lut"), "train/manifest.json", "rebuilt")
    assert not (run / "h2" / "model.safetensors").exists() and not (tmp_path / "x.csv").exists()


# --------------------------------------------------------------------------- the sweep, extended
# The mutation sweep of test_bad_input.py, over the new classes: GT files read by evaluate's worker pool
# (--workers 2, under a timeout: a hang fails), and the ONNX description and graph bytes read by predict
# --backend onnx. Each mutation: exit 2, one line naming the file, nothing written.


@pytest.mark.slow
def test_sweep_of_worker_and_onnx_mutations(tiny, exported, tmp_path, capsys):
    from test_bad_input import _json_mutations

    rng = np.random.default_rng(22)
    ds = copy(tiny, "ds", tmp_path)
    out = tmp_path / "sweep.json"
    cases = []
    for name in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json"):
        path = ds / "test" / "000002" / name
        for what, data in _json_mutations(path, rng, 5):
            cases.append((path, what, data, ["evaluate", ds, tiny["csv"], "--workers", "2", "--quiet", "--out", out],
                          name, out))
    onnx = tmp_path / "m.onnx"
    shutil.copy(exported, onnx)
    shutil.copy(exported.with_suffix(".json"), onnx.with_suffix(".json"))
    csv = tmp_path / "x.csv"
    argv = _onnx_argv(tiny, onnx, csv)
    used = ("objects", "input_size", "onnx_sha256", "format", "sources")
    for what, data in _json_mutations(onnx.with_suffix(".json"), rng, 12, keep=lambda p: p[0] in used):
        cases.append((onnx.with_suffix(".json"), what, data, argv, "m.json", csv))
    graph = onnx.read_bytes()
    for cut in (0, 16, int(rng.integers(17, len(graph) - 1))):
        cases.append((onnx, f"graph cut at {cut}", graph[:cut], argv, "m.onnx", csv))
    for path, what, data, command, name, output in cases:
        original = path.read_bytes()
        path.write_bytes(data)
        try:
            with within(60):
                fails(capsys, command, name)
        except AssertionError as exc:
            raise AssertionError(f"mutation {what}: {exc}") from None
        finally:
            path.write_bytes(original)
        assert not output.exists(), what
    assert len(cases) >= 30


def _run_script(tmp_path, name: str, text: str, timeout: int = 120) -> subprocess.CompletedProcess:
    """Run ``text`` as the script ``tmp_path/name`` in a fresh interpreter; its exit code, stdout and stderr."""
    script = tmp_path / name
    script.write_text(text)
    return subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=timeout)


def test_an_interrupt_inside_a_constructor_still_prints_one_line(tmp_path):
    """Class 5: Ctrl-C that lands while an object is half built (a DataLoader iterator starting its workers)
    leaves an object whose ``__del__`` fails when freed; the command still prints its one line, exit 130."""
    proc = _run_script(tmp_path, "interrupted.py", (
        "import argparse, sys\n"
        "import cvampose.cli as cli\n"
        "class HalfBuilt:\n"
        "    def __init__(self):\n"
        "        raise KeyboardInterrupt\n"
        "    def __del__(self):\n"
        "        self.never_set\n"
        "def run(args):\n"
        "    HalfBuilt()\n"
        "parser = argparse.ArgumentParser()\n"
        "parser.set_defaults(func=run, command='train')\n"
        "cli._shared_parser = lambda: parser\n"
        "sys.exit(cli.main([]))\n"), timeout=60)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.splitlines() == ["cvampose train: interrupted"], proc.stderr


def test_a_client_vanishing_mid_request_leaves_the_forkserver_quiet(tmp_path):
    """Class 5: Ctrl-C that lands while a DataLoader asks the forkserver for a worker closes the connection
    before its file descriptors are sent; Python's forkserver then dies with an EOFError traceback on the
    command's stderr, unless it was started by :func:`cvampose.workers.worker_context`. The request is made by
    hand here (the address is the stdlib's private attribute) so the case is deterministic."""
    proc = _run_script(tmp_path, "vanish.py", (
        "import os, socket, sys, time\n"
        "import torch  # noqa: F401 - a process with torch loaded is the one that uses the forkserver\n"
        "from multiprocessing import forkserver\n"
        "from cvampose.workers import start_method, worker_context\n"
        "def main():\n"
        "    assert start_method() == 'forkserver'\n"
        "    worker = worker_context().Process(target=time.sleep, args=(0,))\n"
        "    worker.start(); worker.join()\n"
        "    server = forkserver._forkserver\n"
        "    with socket.socket(socket.AF_UNIX) as client:\n"
        "        client.connect(server._forkserver_address)\n"
        "    _, status = os.waitpid(server._forkserver_pid, 0)\n"
        "    print(os.waitstatus_to_exitcode(status))\n"
        "if __name__ == '__main__':  # the worker imports this script as its main module\n"
        "    main()\n"))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["1"], proc.stdout  # the server did die of the vanished client ...
    assert proc.stderr == "", proc.stderr  # ... and said nothing


def test_a_forkserver_worker_ignores_interrupts_from_its_first_instruction(tmp_path):
    """Class 5: a worker started by :func:`cvampose.workers.worker_context` ignores SIGINT before any code of
    ours runs in it (a parent that answers Ctrl-C, as from a terminal, would otherwise hand it on to the worker
    until its ``worker_init_fn``), and the parent still answers it."""
    proc = _run_script(tmp_path, "first.py", (
        "import signal, time\n"
        "import torch  # noqa: F401\n"
        "from cvampose.workers import worker_context\n"
        "def report(queue):\n"
        "    queue.put(signal.getsignal(signal.SIGINT) is signal.SIG_IGN)\n"
        "def main():\n"
        "    context = worker_context()\n"
        "    queue = context.SimpleQueue()\n"
        "    worker = context.Process(target=report, args=(queue,))\n"
        "    worker.start(); worker.join()\n"
        "    print(queue.get(), signal.getsignal(signal.SIGINT) is signal.default_int_handler)\n"
        "if __name__ == '__main__':\n"
        "    main()\n"))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["True", "True"], proc.stdout


def test_an_interrupt_stops_training_with_loader_workers_even_when_started_ignoring_it(tiny, tmp_path):
    """Classes 5 and 10: Ctrl-C (SIGINT to the process group) during `train cvae --loader-workers 2`, the
    command started as a shell without job control starts `cmd &` (SIGINT ignored): exit 130, one line, no
    traceback from a worker, no process of the group left, nothing that looks finished, and --resume goes on."""
    run = tmp_path / "run"
    argv = [sys.executable, "-m", "cvampose", "train", "cvae", str(tiny["store"]), "--out", str(run), "--preset",
            "smoke", "--epochs", "100000", "--patience", "100000", "--early-stop", "100000", "--loader-workers", "2",
            "--threads", "1", "--quiet"]
    err_file = tmp_path / "stderr.txt"
    with open(err_file, "w") as err_out:  # a file, not a pipe: nothing blocks on a full pipe meanwhile
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err_out, start_new_session=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
        try:
            with within(240):
                while not (run / "cvae" / "state.safetensors").exists() and proc.poll() is None:
                    time.sleep(0.05)
                assert proc.poll() is None, err_file.read_text()
                os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: every process of the group gets it
                proc.wait()
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
    err = err_file.read_text()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert proc.returncode == 130, err
    assert lines == ["cvampose train: interrupted"], err
    with pytest.raises(ProcessLookupError):  # the loader workers went with it
        for _ in range(100):
            os.killpg(proc.pid, 0)
            time.sleep(0.05)
    assert not (run / "cvae" / "summary.json").exists() and not (run / "latents").exists()  # not finished
    resumed = subprocess.run([*argv[:argv.index("--epochs") + 1], "2", "--loader-workers", "2", "--threads", "1",
                              "--quiet", "--resume"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert (run / "cvae" / "summary.json").exists() and (run / "latents" / "train.safetensors").exists()


def test_loader_workers_train_the_same_network_as_the_main_process(tiny, tmp_path):
    """`train cvae --loader-workers 2` (workers started by forkserver, the store sent by its path) gives the
    CVAE that the batches cut in the main process give, to the bit."""
    import safetensors.numpy

    models = []
    for workers in ("0", "2"):
        run = tmp_path / f"run{workers}"
        assert main(["train", "cvae", str(tiny["store"]), "--out", str(run), "--preset", "smoke", "--epochs", "2",
                     "--loader-workers", workers, "--threads", "1", "--quiet"]) == 0
        models.append(safetensors.numpy.load_file(str(run / "cvae" / "model.safetensors")))
    assert models[0].keys() == models[1].keys()
    for key in models[0]:
        assert np.array_equal(models[0][key], models[1][key]), key


# ---------------------------------------------------------------- issue 29, class 6: Ctrl-C always means stop

CVAMPOSE = Path(sys.executable).with_name("cvampose")  # the console script, as a user types the command
_BACKGROUND = 'trap "" INT; "$@" >/dev/null 2>"$ERR" & echo $!; wait $!; echo "rc=$?"'  # `cmd &` of a script


def _sigint_ignored(pid: int) -> bool:
    """Whether the process ignores SIGINT (/proc/PID/status SigIgn, bit 2 - 1)."""
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("SigIgn:"):
                return bool(int(line.split()[1], 16) & 2)
    return False


def interrupted_at(argv: list, offset: float, background: bool, tmp_path: Path, cwd: Path | None = None) -> tuple:
    """Ctrl-C (SIGINT to the process group) ``offset`` seconds into `cvampose ARGV`: started in the foreground
    (SIGINT as a terminal leaves it), or as a background job of a shell script (SIGINT ignored at start; the
    offset counts from when the command has taken its handler, before which the kernel discards the signal).
    Returns (exit code, stderr, whether a process of the group outlived it)."""
    cmd = [str(CVAMPOSE) if CVAMPOSE.is_file() else sys.executable, *([] if CVAMPOSE.is_file() else ["-m", "cvampose"]),
           *map(str, argv)]
    err = tmp_path / f"stderr-{time.monotonic_ns()}.txt"
    env = dict(os.environ, OMP_NUM_THREADS="1", ERR=str(err))
    with open(err, "w") as err_out:
        if background:
            proc = subprocess.Popen(["sh", "-c", _BACKGROUND, "sh", *cmd], stdout=subprocess.PIPE, text=True,
                                    env=env, cwd=cwd, start_new_session=True)
            pid = int(proc.stdout.readline())
            start = time.monotonic()
            while _sigint_ignored(pid) and time.monotonic() - start < 60:  # until the command's guard is in
                time.sleep(0.005)
        else:  # the start-up of Python itself (~40 ms, before cvampose's first line) is no moment of ours
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err_out, env=env, cwd=cwd,
                                    start_new_session=True)
            offset = max(offset, 0.3)
        time.sleep(offset)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: every process of the group gets it
        try:
            out, _ = proc.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            raise AssertionError(f"{argv} did not stop within 90 s of Ctrl-C at {offset} s") from None
    rc = int(out.strip().rsplit("rc=", 1)[1]) if background else proc.returncode
    left = True
    for _ in range(100):
        try:
            os.killpg(proc.pid, 0)
            time.sleep(0.05)
        except ProcessLookupError:
            left = False
            break
    return rc, err.read_text(), left


def check_interrupted(argv: list, offset: float, background: bool, tmp_path: Path, done: Path,
                      cwd: Path | None = None) -> int:
    """Ctrl-C into `cvampose ARGV` at ``offset``: exit 130 with one line saying so, the last (progress bars
    and stage lines before it), no traceback, no process left; or, for a command that had finished, exit 0
    with ``done`` (what a finished command writes) there."""
    rc, err, left = interrupted_at(argv, offset, background, tmp_path, cwd)
    where = f"{argv[:2]} at {offset} s ({'background' if background else 'foreground'}): rc {rc}\n{err[-2000:]}"
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()]
    assert not left and "Traceback" not in err and "Exception ignored" not in err, where
    assert not any(": error:" in ln for ln in lines), where
    if rc == 0:
        assert done.exists(), where
        return rc
    assert rc == 130 and [ln for ln in lines if "interrupted" in ln] == [lines[-1]], where
    assert lines[-1] in ("cvampose: interrupted", f"cvampose {argv[0]}: interrupted"), where
    return rc


def check_all_interrupted(probes: list, tmp_path: Path) -> list[int]:
    """:func:`check_interrupted` of every ``(argv, offset, background, done)``, two at a time (each mostly
    waits for its offset), in order; their exit codes."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as pool:
        futures = [pool.submit(check_interrupted, argv, offset, background, tmp_path, done)
                   for argv, offset, background, done in probes]
        return [f.result() for f in futures]


@pytest.mark.slow
def test_ctrl_c_stops_preprocess_and_training_at_any_moment(tiny, tmp_path):
    """Class 6: SIGINT at many offsets into `preprocess --workers 1` (whose trimesh import used to swallow it:
    exit 0) and `train cvae --loader-workers 2` (loader workers starting and stopping at every epoch; a
    forkserver worker used to print a FileNotFoundError), started in the foreground and as a script's
    background job: always exit 130 and one line."""
    probes = []
    for i, offset in enumerate((0.0, 0.3, 0.6, 0.9)):
        store = tmp_path / f"store{i}"
        probes.append((["preprocess", tiny["ds"], "--split", "train_pbr", "--out", store, "--size", "16",
                        "--target-supersample", "1", "--workers", "1", "--quiet"], offset, i % 2 == 0,
                       store / "val" / "manifest.json"))
    for i, offset in enumerate((0.0, 1.0, 1.8, 2.4)):
        run = tmp_path / f"run{i}"
        probes.append((["train", "cvae", tiny["store"], "--out", run, "--preset", "smoke", "--epochs", "100000",
                        "--patience", "100000", "--early-stop", "100000", "--loader-workers", "2", "--threads", "1",
                        "--quiet"], offset, i % 2 == 1, run / "cvae" / "summary.json"))
    codes = check_all_interrupted(probes, tmp_path)
    assert codes[4:] == [130] * 4 and codes[:4].count(130) >= 3  # a preprocess that finished first: exit 0


@pytest.mark.slow
def test_ctrl_c_stops_the_demo_in_any_stage_and_in_its_calibration(quick_demo, tmp_path):
    """Class 6: SIGINT into `cvampose demo` at its start, in its synth stage, in its calibration and, on a
    folder that resumes at the CVAE, in the training stages: exit 130 and the demo's one line (a stage's
    interrupt is the demo's: it was "stage 'synth' failed (exit 130)", exit 2), in the foreground and in
    the background."""
    probes = []
    for i, offset in enumerate((0.0, 0.8, 2.5)):
        out = tmp_path / f"fresh{i}"
        probes.append((["demo", "--out", out, "--quick"], offset, i % 2 == 1, out / "summary.json"))
    for i, offset in enumerate((0.5, 2.5)):  # no --size: it measures the machine first
        out = tmp_path / f"calibrate{i}"
        probes.append((["demo", "--out", out], offset, i % 2 == 0, out / "summary.json"))
    demo, _ = quick_demo
    state = json.loads((demo / "stages.json").read_text())
    kept = {k: v for k, v in state["stages"].items() if k in ("synth", "preprocess-train", "preprocess-test")}
    for i, offset in enumerate((1.0, 2.5)):  # a folder whose stages resume at the CVAE's training
        out = tmp_path / f"resume{i}"
        shutil.copytree(demo, out, ignore=shutil.ignore_patterns("cvae", "latents", "heads", "results", "eval",
                                                                 "report", "summary.json", "ablations"))
        (out / "stages.json").write_text(json.dumps({"stages": kept}).replace(str(demo), str(out)))
        probes.append((["demo", "--out", out, "--quick"], offset, i % 2 == 0, out / "summary.json"))
    assert check_all_interrupted(probes, tmp_path) == [130] * len(probes)


_COMMAND_SCRIPT = (  # a command of the real cli.main whose body is the test's
    "import argparse, importlib.machinery, os, signal, sys, time, types\n"
    "import cvampose.cli as cli\n"
    "parser = argparse.ArgumentParser()\n"
    "parser.set_defaults(func=lambda args: body(), command='preprocess')\n"
    "cli._shared_parser = lambda: parser\n"
    "def busy(seconds):\n"
    "    end = time.monotonic() + seconds\n"
    "    while time.monotonic() < end:\n"
    "        sum(range(1000))\n"
    "{body}\n"
    "start = time.monotonic()\n"
    "rc = cli.main([])\n"
    "print(rc, round(time.monotonic() - start, 1))\n")


def test_a_swallowed_interrupt_is_sent_again_until_the_command_answers(tmp_path):
    """Class 6: a library that swallows the KeyboardInterrupt (trimesh's `except BaseException` around its
    optional imports) no longer lets the command run on: the interrupt comes again, exit 130 within a moment."""
    proc = _run_script(tmp_path, "swallowed.py", _COMMAND_SCRIPT.format(body=(
        "def body():\n"
        "    try:\n"
        "        os.kill(os.getpid(), signal.SIGINT)\n"
        "        time.sleep(5)\n"
        "    except BaseException:  # swallowed\n"
        "        pass\n"
        "    busy(5)\n"
        "    print('ran on', file=sys.stderr)\n")), timeout=60)
    rc, seconds = proc.stdout.split()
    assert rc == "130" and float(seconds) < 2.0, proc.stdout
    assert proc.stderr.splitlines() == ["cvampose preprocess: interrupted"], proc.stderr


def test_an_interrupt_waits_while_torch_imports(tmp_path):
    """Class 6: a KeyboardInterrupt raised in Python code that C++ called (torch's import registers its
    operators so) ends the process with std::terminate, exit 134; while a torch module initialises, the
    interrupt waits, and comes once it is done."""
    proc = _run_script(tmp_path, "held.py", _COMMAND_SCRIPT.format(body=(
        "def body():\n"
        "    spec = importlib.machinery.ModuleSpec('torch._fake', None)\n"
        "    spec._initializing = True  # what importlib sets while a module's code runs\n"
        "    sys.modules['torch._fake'] = types.ModuleType('torch._fake')\n"
        "    sys.modules['torch._fake'].__spec__ = spec\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "    busy(0.6)\n"
        "    print('held', file=sys.stderr)\n"
        "    spec._initializing = False\n"
        "    busy(5)\n")), timeout=60)
    rc, seconds = proc.stdout.split()
    assert rc == "130" and float(seconds) < 2.5, proc.stdout
    assert proc.stderr.splitlines() == ["held", "cvampose preprocess: interrupted"], proc.stderr
