"""cvampose.inference.val_refine: the val rows' unrefined, verified and refined poses, scored as the heads' val
score, on a generated dataset with a run of random weights (benchmarks/refine.py's ``tiny_inputs``) whose
codebook is the val split itself, so the LUT's pose of every val crop is that crop's GT pose."""

import shutil

import numpy as np
import pytest
import torch

from conftest import load_benchmark
from cvampose.errors import CvamInputError
from cvampose.eval.val_score import load_geometry, pose_ar
from cvampose.inference.predict import Predictor
from cvampose.inference.val_refine import refinement_val_scores, val_rows
from cvampose.refine.config import RefineSettings
from cvampose.run.checkpoint import load_tensors, save_tensors
from cvampose.run.folder import Run

pytestmark = pytest.mark.usefixtures("one_thread")

SMALL = RefineSettings(refine=True, candidate_modes=2, candidate_neighbours=3, verify_size=16, verify_align=1,
                       refine_size=16, supersample=1, max_renders=12)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(run, dataset, val meta): the store's train split is a copy of its val split and both splits' latents
    are one distinct random code per store row (a random CVAE's codes are near twins), so the LUT's nearest
    code of a val crop is its own; ``RUN/latents/val`` lists them in reversed store order, so a code paired
    with the wrong store row gets another crop's GT."""
    run, dataset = load_benchmark("refine").tiny_inputs(tmp_path_factory.mktemp("val_refine"), train_images=4)
    folder = Run.open(run)
    store = folder.store_root()
    shutil.rmtree(store / "train")
    shutil.copytree(store / "val", store / "train")
    tensors, metadata = load_tensors(folder.latents_path("val"))
    n = len(tensors["index"])
    codes = torch.randn(n, tensors["mu"].shape[1], generator=torch.Generator().manual_seed(0))
    train = {"mu": codes, "logvar": torch.zeros_like(codes), "index": torch.arange(n)}
    save_tensors(folder.latents_path("train"), train, {**metadata, "split": "train"})
    save_tensors(folder.latents_path("val"), {k: v.flip(0) for k, v in train.items()}, metadata)
    return run, dataset, np.load(store / "val" / "meta.npz")


def _own_poses(run, method, store_rows):
    """The Predictor's poses of the codes of these store rows, looked up by the latents' index."""
    lat = Run.open(run).load_latents("val")
    where = {int(r): i for i, r in enumerate(lat["index"].tolist())}
    meta = np.load(Run.open(run).store_root() / "val" / "meta.npz")
    pred = Predictor.from_run(run, device="cpu", method=method, refine=SMALL)
    mu = lat["mu"][[where[int(r)] for r in store_rows]].float()
    labels = np.array([pred.label_of[int(o)] for o in meta["obj_id"][store_rows]])
    with torch.inference_mode():
        return pred._poses_from_codes(mu, labels, meta["obj_id"][store_rows].astype(np.int64),
                                      meta["bbox"][store_rows].astype(float), meta["K"][store_rows], (640, 480))


def _scores(pose, rows, meta, dataset):
    geometry, width = load_geometry(dataset, sorted(set(meta["obj_id"][rows].tolist())))
    s = pose_ar(pose[0], pose[1], meta["R"][rows], meta["t"][rows], meta["K"][rows], meta["obj_id"][rows], geometry,
                width)
    return {"AR_MSSD": s["AR_MSSD"], "AR_MSPD": s["AR_MSPD"], "AR": s["AR_MSSD_MSPD"]}


def test_unrefined_is_the_predictors_own_pose_of_each_rows_code(tiny):
    run, dataset, meta = tiny
    poses = {}
    res = refinement_val_scores(run, dataset, "lut", SMALL, rows=10_000, poses_out=poses)
    rows = poses["store_rows"]
    assert res["rows"] == len(rows) == len(meta["obj_id"]) > 8  # capped at the split's rows
    R, t = poses["unrefined"]
    # each code's nearest training code is its own crop: the GT rotation and distance (the LUT puts the
    # projected centre at the box centre, so T_x, T_y differ)
    assert np.allclose(R, meta["R"][rows], atol=1e-6) and np.allclose(t[:, 2], meta["t"][rows, 2], rtol=1e-5)
    own = _own_poses(run, "lut", rows)
    assert np.allclose(R, own[0]) and np.allclose(t, own[1])
    assert res["unrefined"] == _scores(own, rows, meta, dataset) and res["unrefined"]["AR_MSSD"] > 0.5
    for name in ("verified", "refined"):
        assert res[name] == _scores(poses[name], rows, meta, dataset)

    res = refinement_val_scores(run, dataset, "cvam", SMALL, rows=6, seed=3, poses_out=poses)
    rows = poses["store_rows"]
    own = _own_poses(run, "cvam", rows)
    assert np.allclose(poses["unrefined"][0], own[0]) and np.allclose(poses["unrefined"][1], own[1])
    assert res["unrefined"] == _scores(own, rows, meta, dataset)
    for name in ("unrefined", "verified", "refined"):
        assert all(0.0 <= v <= 1.0 for v in res[name].values())
        assert res[name]["AR"] == pytest.approx((res[name]["AR_MSSD"] + res[name]["AR_MSPD"]) / 2)
    # the heads' pose, 2 modes and 3 neighbours (fewer where the codebook has fewer codes of the object)
    per_object = {o: int((meta["obj_id"] == o).sum()) for o in meta["obj_id"][rows].tolist()}
    assert res["candidates_per_detection"] == pytest.approx(np.mean([3 + min(3, per_object[o])
                                                                     for o in meta["obj_id"][rows].tolist()]))
    renders = res["renders_per_detection"]
    assert renders["refine"] > renders["verify"] >= res["candidates_per_detection"]
    assert res["seconds_per_detection"]["refine"] > 0 and sum(res["sources"].values()) == 6


def test_the_seed_fixes_the_rows_and_the_result(tiny):
    run, dataset, meta = tiny
    a, b, c = val_rows(run, 5, seed=1), val_rows(run, 5, seed=1), val_rows(run, 5, seed=2)
    assert np.array_equal(a["store_rows"], b["store_rows"]) and not np.array_equal(a["store_rows"], c["store_rows"])
    assert list(a["store_rows"]) == sorted(a["store_rows"]) and len(set(a["store_rows"].tolist())) == 5
    assert np.array_equal(a["obj_id"], meta["obj_id"][a["store_rows"]])
    first, again = (refinement_val_scores(run, dataset, "lut", SMALL, rows=3, seed=1) for _ in range(2))
    for res in (first, again):
        res.pop("seconds_per_detection")
    assert first == again
    with pytest.raises(CvamInputError):
        val_rows(run, 0)


def test_worker_processes_give_the_same_poses(tiny):
    run, dataset, _ = tiny
    one, two = {}, {}
    a = refinement_val_scores(run, dataset, "lut", SMALL, rows=4, seed=5, poses_out=one)
    b = refinement_val_scores(run, dataset, "lut", SMALL, rows=4, seed=5, workers=2, poses_out=two)
    for name in ("unrefined", "verified", "refined"):
        assert np.array_equal(one[name][0], two[name][0]) and np.array_equal(one[name][1], two[name][1])
        assert a[name] == b[name]
