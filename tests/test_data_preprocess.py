"""`cvampose preprocess` on a tiny hand-built BOP dataset: counts, skips, split, misses, manifest last."""

import json
from pathlib import Path

import numpy as np
import pytest

from cvampose.bop import files, layout
from cvampose.bop.detections import write_detections
from cvampose.bop.images import write_rgb
from cvampose.bop.models import compute_object_info, save_model_ply
from cvampose.bop.records import Camera, Detection, GtInfo, GtPose, ObjectModel, SceneCamera
from cvampose.bop.records import TestTarget as Target
from cvampose.data.crop import crop_and_resize
from cvampose.data.preprocess import PreprocessConfig, box_iou, preprocess_gt, preprocess_test
from cvampose.data.store import CropStore, StoreWriter
from cvampose.errors import CvamInputError

W, H = 64, 48
K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
N_TRAIN_IMAGES = 10


def _box_model(obj_id, half):
    import trimesh

    m = trimesh.creation.box(extents=2 * np.asarray(half, float))
    colors = np.tile(np.array([[200, 60 + 40 * obj_id, 30]], np.uint8), (len(m.vertices), 1))
    return ObjectModel(obj_id, np.asarray(m.vertices, float), np.asarray(m.faces, np.int64), colors)


def _info(box, visib):
    return GtInfo(np.asarray(box, float), np.asarray(box, float), 100, 100, int(100 * visib), visib)


def _rot(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _image(seed):
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def make_dataset(root: Path) -> Path:
    """camera, 2 box models (ids 1, 2), train_pbr scene 0 (10 images), test scene 2 (3 images) + targets."""
    files.write_camera(layout.camera_path(root), Camera(K, W, H, 1.0))
    infos = {}
    for obj_id, half in ((1, (20, 10, 5)), (2, (8, 8, 16))):
        model = _box_model(obj_id, half)
        for ev in (False, True):
            save_model_ply(layout.model_path(root, obj_id, ev), model)
        infos[obj_id] = compute_object_info(model)
    files.write_models_info(layout.models_info_path(root), infos)
    files.write_models_info(layout.models_info_path(root, eval=True), infos)
    t = np.array([0.0, 0.0, 400.0])
    for split, scene, n in (("train_pbr", 0, N_TRAIN_IMAGES), ("test", 2, 3)):
        cams, gts, gtis = {}, {}, {}
        for im in range(n):
            cams[im] = SceneCamera(K, 1.0)
            entries = [
                (1, (4 + im, 5, 20, 12), 0.8),  # fine
                (2, (30, 10, 10, 16), 0.5),  # fine
                (2, (30, 30, 10, 10), 0.05),  # below visib_min
                (9, (5, 5, 10, 10), 0.9),  # not in models_info
                (1, (10, 10, 0, 8), 0.5),  # zero width
                (1, (70, 10, 8, 8), 0.5),  # outside the 64 px image
            ]
            gts[im] = [GtPose(o, _rot(0.3 * im + o), t + [im, -o, 0]) for o, _, _ in entries]
            gtis[im] = [_info(b, v) for _, b, v in entries]
            write_rgb(layout.rgb_path(root, split, scene, im, ".png"), _image(100 * scene + im))
        files.write_scene_camera(layout.scene_camera_path(root, split, scene), cams)
        files.write_scene_gt(layout.scene_gt_path(root, split, scene), gts)
        files.write_scene_gt_info(layout.scene_gt_info_path(root, split, scene), gtis)
    files.write_test_targets(layout.test_targets_path(root), [
        Target(2, 0, 1, 1), Target(2, 0, 2, 1), Target(2, 1, 1, 1), Target(2, 2, 2, 2),
        Target(2, 2, 1, 1),
    ])
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("bop"))


def pad16(**kw) -> PreprocessConfig:
    """16 px crops padded (the defaults are the published clip + cubic, which these checks do not test)."""
    return PreprocessConfig(**{"size": 16, "border": "pad", "interpolation": "auto", **kw})


CFG = pad16()


def test_train_val_counts_skips_and_crops(dataset, tmp_path):
    mans = preprocess_gt(dataset, "train_pbr", tmp_path / "store", config=CFG, workers=1, progress=False)
    tr, va = CropStore(tmp_path / "store/train"), CropStore(tmp_path / "store/val")
    assert tr.objects == va.objects == [1, 2]
    # 10 images x 2 usable instances; stratified 90/10 per object
    assert len(tr) + len(va) == 20 and len(va) == 2
    assert mans["val"]["per_object"] == {"1": 1, "2": 1} and mans["train"]["per_object"] == {"1": 9, "2": 9}
    sk = mans["train"]["skipped"]
    assert sk == {"below_visib_min": 10, "unknown_object": 10, "zero_size": 10, "outside_image": 10}
    m = mans["train"]
    assert m["size"] == 16 and m["border"] == "pad" and m["count"] == 18
    assert m["source"]["split"] == "train_pbr" and m["tool_version"].startswith("cvampose") and m["created"]
    # every stored crop is the crop of its image at its box; labels follow the sorted object order
    for store in (tr, va):
        for i in range(len(store)):
            im = int(store.meta["im_id"][i])
            np.testing.assert_array_equal(store.inputs[i], crop_and_resize(_image(im), store.meta["bbox"][i], 16))
            assert store.meta["label"][i] == store.meta["obj_id"][i] - 1
            assert store.meta["gt_idx"][i] == (0 if store.meta["obj_id"][i] == 1 else 1)
        # clean targets: rendered, non-black, black corners (tight square of a box seen at an angle)
        assert store.targets.max() > 0 and (store.targets.reshape(len(store), -1).max(1) > 0).all()
    # pose and centre columns: projection of t with K
    i = 0
    np.testing.assert_allclose(tr.meta["centre"][i], (K @ tr.meta["t"][i])[:2] / tr.meta["t"][i][2])
    assert tr.meta["image_wh"][i].tolist() == [W, H] and tr.meta["det_idx"][i] == -1


def test_split_is_stratified_seeded_and_disjoint(dataset, tmp_path):
    cfg = pad16(val_fraction=0.3, clean_targets=False)
    a = preprocess_gt(dataset, "train_pbr", tmp_path / "a", config=cfg, workers=1, progress=False)
    assert a["val"]["per_object"] == {"1": 3, "2": 3} and a["train"]["per_object"] == {"1": 7, "2": 7}
    preprocess_gt(dataset, "train_pbr", tmp_path / "b", config=cfg, workers=2, progress=False)
    key = lambda s: set(zip(s.meta["im_id"].tolist(), s.meta["gt_idx"].tolist()))  # noqa: E731
    ta, va = CropStore(tmp_path / "a/train"), CropStore(tmp_path / "a/val")
    tb, vb = CropStore(tmp_path / "b/train"), CropStore(tmp_path / "b/val")
    assert key(va) == key(vb) and key(ta) == key(tb)  # same seed -> same split, workers do not matter
    np.testing.assert_array_equal(ta.inputs, tb.inputs)
    assert not key(ta) & key(va)
    assert ta.targets is None  # clean_targets=False


def test_limit_per_object_and_objects_flag(dataset, tmp_path):
    cfg = pad16(limit_per_object=4, clean_targets=False)
    m = preprocess_gt(dataset, "train_pbr", tmp_path / "s", objects=[2], config=cfg, workers=1, progress=False)
    assert m["train"]["objects"] == [2]
    assert m["train"]["per_object"] == {"2": 3} and m["val"]["per_object"] == {"2": 1}
    with pytest.raises(CvamInputError, match="unknown obj ids"):
        preprocess_gt(dataset, "train_pbr", tmp_path / "x", objects=[2, 7], config=cfg, progress=False)


def test_rerun_skips_finished_and_restarts_partial(dataset, tmp_path):
    cfg = pad16(clean_targets=False)
    out = tmp_path / "s"
    m1 = preprocess_gt(dataset, "train_pbr", out, config=cfg, workers=1, progress=False)
    mtime = (out / "train/manifest.json").stat().st_mtime_ns
    m2 = preprocess_gt(dataset, "train_pbr", out, config=cfg, workers=1, progress=False)
    assert m2["train"]["created"] == m1["train"]["created"]
    assert (out / "train/manifest.json").stat().st_mtime_ns == mtime
    # a killed run: val rewritten halfway (no manifest) -> the next run redoes both splits cleanly
    StoreWriter(out / "val", 5, 16, with_targets=False)
    with pytest.raises(CvamInputError, match="incomplete"):
        CropStore(out / "val")
    m3 = preprocess_gt(dataset, "train_pbr", out, config=cfg, workers=1, progress=False)
    assert m3["val"]["count"] == 2 and len(CropStore(out / "val")) == 2
    assert not list((out / "val").glob(".*"))  # no partial files left


def _write_dets(path, dets):
    write_detections(path, [Detection(s, i, o, sc, np.asarray(b, float)) for s, i, o, sc, b in dets])
    return path


def test_test_split_detections_misses_and_skips(dataset, tmp_path, caplog):
    dets = _write_dets(tmp_path / "dets.json", [
        (2, 0, 1, 0.9, (4, 5, 20, 12)),  # target (2,0,1): best, overlaps GT 0
        (2, 0, 1, 0.5, (40, 30, 8, 8)),  # beyond inst_count 1
        (2, 0, 2, 0.8, (30, 10, 0, 16)),  # zero width -> target (2,0,2) is a miss
        (2, 1, 1, 0.05, (5, 5, 20, 12)),  # below score_min -> (2,1,1) a miss
        (2, 2, 2, 0.7, (60, 40, 10, 10)),  # crosses the border, overlaps no GT of obj 2
        (2, 2, 2, 0.6, (100, 10, 10, 10)),  # outside the image
        (2, 2, 9, 0.9, (5, 5, 10, 10)),  # unknown object
        (5, 0, 1, 0.9, (5, 5, 10, 10)),  # image of another scene
    ])
    m = preprocess_test(dataset, "test", dets, tmp_path / "store", config=pad16(score_min=0.1),
                        workers=1, progress=False)
    # a library user gets the warning through logging (the CLI shows it on stderr)
    assert any(r.levelname == "WARNING" and "not in test" in r.getMessage() for r in caplog.records)
    st = CropStore(tmp_path / "store/test")
    assert st.targets is None and m["count"] == 2 == len(st)
    assert m["misses"] == 3 and m["targets"] == 5 and m["target_instances"] == 6
    assert m["skipped"] == {"beyond_inst_count": 1, "zero_size": 1, "below_score_min": 1, "outside_image": 1,
                            "unknown_object": 1, "image_not_in_split": 1}
    misses = json.loads((tmp_path / "store/test/misses.json").read_text())
    assert {(d["scene_id"], d["im_id"], d["obj_id"]) for d in misses} == {(2, 0, 2), (2, 1, 1), (2, 2, 1)}
    # row 0: the 0.9 detection of (2,0,1), matched to GT 0 with its pose; row 1: no GT overlap -> NaN
    assert st.meta["det_idx"].tolist() == [0, 4] and st.meta["score"][0] == pytest.approx(0.9)
    assert st.meta["gt_idx"].tolist() == [0, -1]
    np.testing.assert_allclose(st.meta["R"][0], _rot(1.0))
    assert np.isnan(st.meta["R"][1]).all() and np.isnan(st.meta["visib_fract"][1])
    np.testing.assert_array_equal(st.inputs[1], crop_and_resize(_image(202), [60, 40, 10, 10], 16))
    assert st.inputs[1][:, 10:].max() == 0  # columns 64.. of the square (from out x 6.4 on) are zeros


def test_detections_of_another_dataset_are_refused(dataset, tmp_path):
    dets = _write_dets(tmp_path / "other.json", [(48, 0, 1, 0.9, (4, 5, 20, 12)), (48, 1, 2, 0.9, (4, 5, 20, 12))])
    with pytest.raises(CvamInputError, match="other.json.*another dataset"):
        preprocess_test(dataset, "test", dets, tmp_path / "store", config=CFG, workers=1, progress=False)
    assert not (tmp_path / "store/test/manifest.json").exists()


def test_box_iou():
    assert box_iou([0, 0, 10, 10], [0, 0, 10, 10]) == 1.0
    assert box_iou([0, 0, 10, 10], [5, 0, 10, 10]) == pytest.approx(50 / 150)
    assert box_iou([0, 0, 10, 10], [10, 0, 10, 10]) == 0.0


def test_cli(dataset, tmp_path):
    from cvampose.cli import main

    rc = main(["preprocess", str(dataset), "--out", str(tmp_path / "s"), "--size", "16", "--quiet",
               "--workers", "1", "--no-clean-targets"])
    assert rc == 0 and CropStore(tmp_path / "s/train").manifest["size"] == 16
    assert main(["preprocess", str(dataset), "--out", str(tmp_path / "s"), "--objects", "1,x"]) == 2
    assert main(["preprocess", str(tmp_path / "nope"), "--out", str(tmp_path / "s")]) == 2


@pytest.mark.parametrize("view", ["published", "allocentric", "camera", "crop"])
def test_target_view_renders_the_configured_clean_target(dataset, tmp_path, view):
    from cvampose.bop.dataset import BopDataset
    from cvampose.models.view_ray import to_allocentric
    from cvampose.render import RenderModel
    from cvampose.render.object_view import render_crop_view, render_object_view

    cfg = pad16(target_view=view)
    mans = preprocess_gt(dataset, "train_pbr", tmp_path / "store", config=cfg, workers=1, progress=False)
    assert mans["train"]["target_view"] == view
    st = CropStore(tmp_path / "store/train")
    ds = BopDataset(dataset, split="train_pbr")
    for i in (0, 5, 11):
        m, R, t, Ki, bb = (RenderModel(ds.load_model(int(st.meta["obj_id"][i]))), st.meta["R"][i].astype(np.float64),
                           st.meta["t"][i].astype(np.float64), st.meta["K"][i].astype(np.float64), st.meta["bbox"][i])
        if view == "crop":
            expect = render_crop_view(m, R, t, Ki, bb, 16)
        elif view == "published":
            expect = render_object_view(m, R, 16, t_m2c=t, interpolation="cubic")
        else:
            R_view = to_allocentric(R[None], Ki, np.asarray(bb, np.float64)[None])[0] if view == "allocentric" else R
            expect = render_object_view(m, R_view, 16)
        np.testing.assert_array_equal(st.targets[i], expect)
    with pytest.raises(CvamInputError, match="target-view"):
        pad16(target_view="side").validate()


def test_context_training_crops_cut_back_to_the_plain_crops(dataset, tmp_path):
    """--context 1.5: train crops are stored as 1.5x squares (24 px for 16), val stays plain; the loader's
    un-jittered window of each train crop is the plain crop of its box, and crop targets follow the input."""
    import dataclasses

    from cvampose.data.crop import context_box
    from cvampose.data.loader import CropDataset

    cfg = dataclasses.replace(CFG, context=1.5, target_view="crop")
    mans = preprocess_gt(dataset, "train_pbr", tmp_path / "store", config=cfg, workers=1, progress=False)
    tr, va = CropStore(tmp_path / "store/train"), CropStore(tmp_path / "store/val")
    assert mans["train"]["context"] == 1.5 and mans["val"]["context"] == 1.0
    assert tr.inputs.shape[1:] == (24, 24, 3) and tr.targets.shape[1:] == (24, 24, 3) and tr.size == 16
    assert va.inputs.shape[1:] == (16, 16, 3)
    ds = CropDataset(tr)
    batch = ds[list(range(len(tr)))]
    assert batch["image"].shape[1:] == (3, 16, 16) and batch["target"].shape[1:] == (3, 16, 16)
    for i in range(len(tr)):
        im = int(tr.meta["im_id"][i])
        np.testing.assert_array_equal(tr.inputs[i], crop_and_resize(_image(im), context_box(tr.meta["bbox"][i], 1.5), 24))
        plain = crop_and_resize(_image(im), tr.meta["bbox"][i], 16).astype(np.float32)
        # bilinear resampling of a 24 px context at the 16 px window: close to the direct (bicubic) crop
        assert np.abs(batch["image"][i].permute(1, 2, 0).numpy() * 255 - plain).mean() < 25


def test_crop_targets_with_clipped_crops_are_refused(dataset, tmp_path, capsys):
    from cvampose.cli import main

    with pytest.raises(CvamInputError, match="--border clip would misalign"):
        pad16(border="clip", target_view="crop").validate()
    pad16(border="clip", target_view="crop", clean_targets=False).validate()  # no targets: nothing to misalign
    assert main(["preprocess", str(dataset), "--out", str(tmp_path / "s"), "--size", "16", "--quiet",
                 "--border", "clip", "--target-view", "crop"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--target-view" in err and not (tmp_path / "s" / "train").exists()


def test_report_renders_test_targets_as_the_run_trained(dataset, tmp_path):
    """A test crop cut at a training crop's box gets, in the report, exactly that training crop's clean
    target for every --target-view (for `crop` the camera-frame centred view would not line up)."""
    from cvampose.bop.dataset import BopDataset
    from cvampose.eval.report import _target_view, render_store_targets
    from cvampose.eval.vis import ObjectCache

    objects = ObjectCache(BopDataset(dataset, split="test"))
    for view in ("published", "crop", "allocentric", "camera"):
        store = tmp_path / view
        cfg = pad16(target_view=view, val_fraction=0.0)
        preprocess_gt(dataset, "test", store, config=cfg, workers=1, progress=False)
        tr = CropStore(store / "train")
        rows = [i for i in range(len(tr)) if tr.meta["obj_id"][i] == 1][:3]
        dets = _write_dets(tmp_path / f"{view}.json", [
            (2, int(tr.meta["im_id"][i]), 1, 0.9, tuple(float(v) for v in tr.meta["bbox"][i])) for i in rows])
        preprocess_test(dataset, "test", dets, store, config=pad16(), workers=1, progress=False)
        te = CropStore(store / "test")
        assert _target_view(store)[0] == view and len(te) == len(rows)
        got = render_store_targets(te, np.arange(len(te)), objects, view, 16)
        order = [rows[[int(tr.meta["im_id"][i]) for i in rows].index(int(im))] for im in te.meta["im_id"]]
        np.testing.assert_array_equal(got, np.asarray(tr.targets[order]))
        if view == "crop":
            camera = render_store_targets(te, np.arange(len(te)), objects, "camera", 16)
            assert np.abs(camera.astype(int) - got).mean() > 5
