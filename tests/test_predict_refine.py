"""The refinement through the Predictor (cvampose.inference.predict, .refining, .candidates): a real tiny run
(synth, store, a one-epoch smoke CVAE, small heads) whose poses are refined against the test images with the
dataset's own models."""

from __future__ import annotations

import dataclasses
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from cvampose.errors import CvamInputError
from cvampose.refine.config import RefineSettings

pytestmark = pytest.mark.usefixtures("one_thread")  # conftest.py

# few candidates and renders: the refinement of one image's 8 detections takes about half a second
SMALL = RefineSettings(refine=True, candidate_modes=3, candidate_neighbours=3, max_renders=40)
REFINE_KEYS = {"score", "source", "verified_score", "skipped", "renders", "seconds"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> dict:
    """A tiny pipeline (a few seconds): synth (2 training images, 2 test images of 8 objects), a 16 px store, a
    one-epoch smoke CVAE and one-epoch heads with a 512-cell rotation grid."""
    from cvampose.bop.dataset import BopDataset
    from cvampose.bop.detections import read_detections
    from cvampose.cli import main

    root = tmp_path_factory.mktemp("predict_refine")
    ds, store, run = root / "ds", root / "store", root / "run"
    steps = [
        ["synth", ds, "--preset", "tiny", "--train-images", "2", "--test-images", "2", "--workers", "1", "--quiet"],
        ["preprocess", ds, "--split", "train_pbr", "--out", store, "--size", "16", "--target-supersample", "1",
         "--workers", "1", "--quiet"],
        ["train", "cvae", store, "--out", run, "--preset", "smoke", "--epochs", "1", "--threads", "1", "--quiet"],
        ["train", "heads", run, "--epochs", "1", "--translation-epochs", "1", "--min-steps", "0", "--threads", "1",
         "--rotation-cells", "512", "--rotation-hidden", "16", "--translation-hidden", "8",
         "--rotation-decoder", "head", "--quiet"],
    ]
    for argv in steps:
        assert main([str(a) for a in argv]) == 0, argv
    dataset = BopDataset(ds, "test")
    dets = read_detections(ds / "detections" / "synth-detector_test.json")
    images = dataset.images()
    assert len(images) == 2  # two refinement jobs: workers=2 gives each worker one
    key = images[0]
    from cvampose.bop.images import read_rgb

    return {"root": root, "ds": ds, "run": run, "dataset": dataset, "dets": dets, "key": key,
            "rgb": read_rgb(dataset.rgb_path(*key)), "K": dataset.annotations(*key).camera.K,
            "image_dets": [{"obj_id": d.obj_id, "bbox": d.bbox_xywh, "score": d.score} for d in dets
                           if (d.scene_id, d.im_id) == key],
            "cache": {}}


def predictor(tiny, method: str = "cvam", settings: RefineSettings | None = SMALL, **kw):
    from cvampose.inference.predict import Predictor

    return Predictor.from_run(tiny["run"], device="cpu", method=method, refine=settings, **kw)


def many(tiny, method: str = "cvam", **kw) -> list:
    """predict_many of the test split with the SMALL settings (cached per method and arguments where no list
    is passed to receive the unrefined estimates)."""
    key = (method, tuple(sorted(kw.items())))
    if "unrefined_out" in kw:
        return predictor(tiny, method).predict_many(tiny["dataset"], tiny["dets"], progress=False, **kw)
    if key not in tiny["cache"]:
        tiny["cache"][key] = predictor(tiny, method).predict_many(tiny["dataset"], tiny["dets"], progress=False, **kw)
    return tiny["cache"][key]


def same_estimates(a: list, b: list) -> bool:
    """The same rows with bit-identical R and t."""
    return len(a) == len(b) and all(
        (x.scene_id, x.im_id, x.obj_id, x.score) == (y.scene_id, y.im_id, y.obj_id, y.score)
        and np.array_equal(x.R_m2c, y.R_m2c) and np.array_equal(x.t_m2c, y.t_m2c) for x, y in zip(a, b))


def is_pose(R, t) -> bool:
    R, t = np.asarray(R), np.asarray(t)
    return (R.shape == (3, 3) and t.shape == (3,) and bool(np.isfinite(R).all() and np.isfinite(t).all())
            and np.allclose(R @ R.T, np.eye(3), atol=1e-6) and abs(np.linalg.det(R) - 1.0) < 1e-6)


@pytest.mark.parametrize("method", ["cvam", "lut"])
def test_unrefined_out_is_exactly_the_unrefined_prediction(tiny, method):
    """predict_many(refine=True, unrefined_out=lst): lst is predict_many(refine=False), bit for bit, in the
    same order; the refined estimates are the same rows with other (valid) poses, at least one moved."""
    plain = many(tiny, method, refine=False)
    unrefined: list = []
    refined = many(tiny, method, refine=True, unrefined_out=unrefined)
    assert len(plain) == 16
    assert same_estimates(unrefined, plain)
    assert [(e.scene_id, e.im_id, e.obj_id, e.score) for e in refined] == \
        [(e.scene_id, e.im_id, e.obj_id, e.score) for e in plain]
    assert all(is_pose(e.R_m2c, e.t_m2c) for e in refined)
    assert any(not np.array_equal(a.t_m2c, b.t_m2c) or not np.array_equal(a.R_m2c, b.R_m2c)
               for a, b in zip(refined, plain))
    assert all(a.time >= 0 for a in refined)
    tiny["cache"][(method, (("refine", True),))] = refined
    also: list = []  # without refinement the list receives the estimates themselves
    assert same_estimates(many(tiny, method, refine=False, unrefined_out=also), plain) and same_estimates(also, plain)


def test_two_workers_refine_as_one_does(tiny):
    one = many(tiny, "cvam", refine=True)
    two = many(tiny, "cvam", refine=True, workers=2)
    assert same_estimates(two, one)


def test_predict_refines_one_image_and_keeps_the_unrefined_pose(tiny):
    """Predictor.predict(rgb, dets, K, refine=True): each pose has ``unrefined`` (the plain prediction's R and t
    exactly) and ``refine`` (what was done); the candidates do not leak out; the poses are the ones
    predict_many refines for that image (the same refiner on the same image)."""
    p = predictor(tiny)
    plain = p.predict(tiny["rgb"], tiny["image_dets"], tiny["K"], refine=False)
    poses = p.predict(tiny["rgb"], tiny["image_dets"], tiny["K"], refine=True)
    assert len(poses) == len(plain) == 8
    for q, r in zip(plain, poses):
        assert "refine" not in q and "unrefined" not in q and "candidates" not in q
        assert "candidates" not in r and r["obj_id"] == q["obj_id"] and np.array_equal(r["bbox"], q["bbox"])
        assert np.array_equal(r["unrefined"]["R"], q["R"]) and np.array_equal(r["unrefined"]["t"], q["t"])
        assert set(r["refine"]) == REFINE_KEYS and r["refine"]["source"] in ("head", "mode", "lut")
        assert is_pose(r["R"], r["t"]) and r["R"].dtype == np.float64
        if r["refine"]["skipped"] == "":
            assert np.isfinite(r["refine"]["score"]) and r["refine"]["renders"] > 0
    assert any(r["refine"]["skipped"] == "" for r in poses)
    by_obj = {e.obj_id: e for e in many(tiny, "cvam", refine=True) if (e.scene_id, e.im_id) == tiny["key"]}
    assert len(by_obj) == len(poses)
    for r in poses:
        assert np.array_equal(r["R"], by_obj[r["obj_id"]].R_m2c) and np.array_equal(r["t"], by_obj[r["obj_id"]].t_m2c)


def test_the_lut_method_refines_from_its_neighbours(tiny):
    p = predictor(tiny, "lut")
    poses = p.predict(tiny["rgb"], tiny["image_dets"], tiny["K"], refine=True)
    assert len(poses) == 8
    assert {r["refine"]["source"] for r in poses} == {"lut"}  # its only candidates
    assert all(is_pose(r["R"], r["t"]) for r in poses)


def test_refine_true_without_models_is_refused(tiny, tmp_path, caplog):
    p = predictor(tiny)
    p.attach_models({})
    with pytest.raises(CvamInputError) as caught:
        p.predict(tiny["rgb"], tiny["image_dets"], tiny["K"], refine=True)
    assert caught.value.field == "refine" and "models" in caught.value.problem
    with caplog.at_level(logging.WARNING):  # the settings say refine, no model is known: a note, no refinement
        poses = p.predict(tiny["rgb"], tiny["image_dets"], tiny["K"])
    assert all("refine" not in r for r in poses)
    assert any("no object models" in rec.getMessage() for rec in caplog.records)
    p.attach_models(tiny["ds"] / "models")  # a models folder gives every object its mesh again
    assert sorted(p.refinement.model_paths) == sorted(p.objects)
    # predict_many refines with the dataset's own models: a copy of the dataset without models/ has none
    bare = tmp_path / "bare"
    shutil.copytree(tiny["ds"], bare, ignore=shutil.ignore_patterns("models", "train_pbr"))
    from cvampose.bop.dataset import BopDataset

    dataset = BopDataset(bare, "test")
    with pytest.raises(CvamInputError) as caught:
        predictor(tiny).predict_many(dataset, tiny["dets"], progress=False, refine=True)
    assert caught.value.field == "refine" and str(bare / "models") in caught.value.problem
    assert same_estimates(predictor(tiny).predict_many(dataset, tiny["dets"], progress=False),
                          many(tiny, "cvam", refine=False))


def test_refine_with_the_onnx_backend_is_refused(tiny):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    p = predictor(tiny, backend="onnx")
    with pytest.raises(CvamInputError, match="torch backend") as caught:
        p.predict(tiny["rgb"], tiny["image_dets"], tiny["K"], refine=True)
    assert caught.value.field == "refine"
    with pytest.raises(CvamInputError, match="torch backend"):
        p.predict_many(tiny["dataset"], tiny["dets"], progress=False, refine=True)
    poses = p.predict(tiny["rgb"], tiny["image_dets"], tiny["K"])  # the settings' refine: not on this backend
    assert len(poses) == 8 and all("refine" not in r for r in poses)


def test_the_default_follows_the_settings(tiny):
    """refine=None is the settings' ``refine``: off gives the plain poses, on the refined ones (bit for bit);
    from_run without settings takes the run's recipe's (cpu: on)."""
    from cvampose.recipes import load_recipe

    off = predictor(tiny, settings=dataclasses.replace(SMALL, refine=False))
    on = predictor(tiny, settings=SMALL)
    args = (tiny["rgb"], tiny["image_dets"], tiny["K"])
    plain = on.predict(*args, refine=False)
    for a, b in zip(off.predict(*args), plain):
        assert "refine" not in a and np.array_equal(a["R"], b["R"]) and np.array_equal(a["t"], b["t"])
    for a, b in zip(on.predict(*args), on.predict(*args, refine=True)):
        assert "refine" in a and np.array_equal(a["R"], b["R"]) and np.array_equal(a["t"], b["t"])
    assert same_estimates(off.predict_many(tiny["dataset"], tiny["dets"], progress=False),
                          many(tiny, "cvam", refine=False))
    assert same_estimates(on.predict_many(tiny["dataset"], tiny["dets"], progress=False),
                          many(tiny, "cvam", refine=True))
    recipe = predictor(tiny, settings=None)
    assert recipe.refinement.settings == load_recipe("cpu").resolved("refine")
    assert recipe.refinement.settings.refine is True
    assert sorted(recipe.refinement.model_paths) == sorted(recipe.objects)  # the training dataset's models/
    assert all(Path(p).parent == tiny["ds"] / "models" for p in recipe.refinement.model_paths.values())


@pytest.mark.parametrize("bad", ["yes", 1, 0.0])
def test_refine_must_be_a_bool_or_none(tiny, bad):
    with pytest.raises(CvamInputError) as caught:
        predictor(tiny).predict(tiny["rgb"], tiny["image_dets"], tiny["K"], refine=bad)
    assert caught.value.field == "refine"


def test_predict_cli_refines_as_the_recipe_says(tiny, tmp_path, capsys):
    """``cvampose predict`` takes the run's recipe (cpu: refined) unless told; ``--recipe paper`` (the published
    method, no refinement) and ``--no-refine`` write the same CSV, the heads' poses, bit for bit; a refined CSV
    differs from it; ``--print-config`` shows the resolved refine section."""
    from cvampose.bop.results import read_results_csv
    from cvampose.cli import main

    det = tiny["ds"] / "detections" / "synth-detector_test.json"
    base = ["predict", str(tiny["run"]), str(tiny["ds"]), "--detections", str(det), "--quiet", "--threads", "1",
            "--candidate-modes", "2", "--candidate-neighbours", "2", "--max-renders", "20", "--workers", "1"]
    assert main(base + ["--out", str(tmp_path / "cpu.csv")]) == 0
    assert ", refined," in capsys.readouterr().out
    assert main(base + ["--out", str(tmp_path / "paper.csv"), "--recipe", "paper"]) == 0
    assert "not refined" in capsys.readouterr().out
    assert main(base + ["--out", str(tmp_path / "plain.csv"), "--no-refine"]) == 0
    refined, paper, plain = (read_results_csv(tmp_path / f"{n}.csv") for n in ("cpu", "paper", "plain"))
    assert same_estimates(paper, plain)
    assert same_estimates(plain, many(tiny, "cvam", refine=False))
    assert not same_estimates(refined, plain)
    assert main(base + ["--out", str(tmp_path / "x.csv"), "--print-config"]) == 0
    printed = capsys.readouterr().out
    assert "refine: true" in printed and "candidate_modes: 2" in printed and not (tmp_path / "x.csv").exists()
    assert main(base + ["--out", str(tmp_path / "x.csv"), "--outlier", "1.5"]) == 2
    assert "--outlier" in capsys.readouterr().err


def test_the_demo_compares_unrefined_poses_only_where_its_recipe_refines():
    from cvampose.demo.demo import DemoSettings, demo_methods

    assert demo_methods(DemoSettings()) == ("cvam", "lut", "cvam-unrefined", "lut-unrefined")  # cpu refines
    assert demo_methods(DemoSettings(recipe="paper")) == ("cvam", "lut")  # the published method: no refinement
