"""BOP pose errors (VSD, MSSD, MSPD), the BOP19 protocol and `cvampose evaluate`, on a tiny generated dataset.

The dataset is built here: a box (no symmetry), a cylinder (continuous symmetry about z) and an
"eggbox" with a 180-degree symmetry about z; two test images rendered with the project's renderer.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from cvampose import cli
from cvampose.bop.records import Camera, GtPose, PoseEstimate, SceneCamera
from cvampose.bop.records import TestTarget as Target
from cvampose.eval import pose_error as pe
from cvampose.eval.matching import greedy_match, valid_gt_mask

W, H = 320, 240
K = np.array([[500.0, 0.0, 160.0], [0.0, 500.0, 120.0], [0.0, 0.0, 1.0]])
BOX, CYL, EGG = 1, 2, 3
CYL_RADIUS = 25.0


def rot(axis, angle):
    """Rotation about a unit axis (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    S = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * S + (1 - math.cos(angle)) * S @ S


R_VIEW = rot([1, 0.3, 0], 0.5) @ rot([0, 0, 1], 0.4)

# (obj_id, R, t) per image; image 1 holds two box instances, a cylinder cut by the right image border and
# an eggbox hidden behind the first box (visib_fract < 0.1: not a target).
SCENE = {
    0: [
        (BOX, R_VIEW, np.array([0.0, 0.0, 500.0])),
        (CYL, rot([1, 0, 0], 0.6), np.array([-90.0, 10.0, 550.0])),
        (EGG, rot([1, 0, 0], -0.5) @ rot([0, 0, 1], 0.3), np.array([90.0, -10.0, 520.0])),
    ],
    1: [
        (BOX, R_VIEW, np.array([-70.0, 0.0, 500.0])),
        (BOX, rot([0, 1, 0], 0.7), np.array([40.0, 30.0, 560.0])),
        (CYL, rot([1, 0, 0], 0.4), np.array([170.0, -40.0, 520.0])),
        (EGG, np.eye(3), np.array([-98.0, 0.0, 720.0])),
    ],
}


def _meshes():
    import trimesh

    box = trimesh.creation.box(extents=(60.0, 40.0, 30.0))
    cyl = trimesh.creation.cylinder(radius=CYL_RADIUS, height=60.0, sections=48)
    body = trimesh.creation.box(extents=(80.0, 40.0, 30.0))
    bump1 = trimesh.creation.box(extents=(12.0, 12.0, 12.0))
    bump1.apply_translation((28.0, 8.0, 21.0))
    bump2 = bump1.copy()
    bump2.apply_transform(np.diag([-1.0, -1.0, 1.0, 1.0]))  # 180 degrees about z
    egg = trimesh.util.concatenate([body, bump1, bump2])
    return {BOX: box, CYL: cyl, EGG: egg}


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    from cvampose.bop import files, images, layout
    from cvampose.bop.models import compute_object_info, save_model_ply
    from cvampose.bop.records import ObjectModel
    from cvampose.render.gt_info import gt_info_from_masks
    from cvampose.render.raycast import RenderModel, render

    root = tmp_path_factory.mktemp("bop")
    colors = {BOX: (200, 40, 40), CYL: (40, 200, 40), EGG: (40, 40, 200)}
    sym_disc = {EGG: [np.diag([-1.0, -1.0, 1.0, 1.0])]}
    sym_cont = {CYL: [(np.array([0.0, 0.0, 1.0]), np.zeros(3))]}
    infos, render_models = {}, {}
    for obj_id, mesh in _meshes().items():
        v = np.asarray(mesh.vertices, dtype=np.float64)
        model = ObjectModel(
            obj_id=obj_id, vertices=v, faces=np.asarray(mesh.faces, dtype=np.int64),
            vertex_colors=np.tile(np.array(colors[obj_id], dtype=np.uint8), (len(v), 1)),
        )
        for ev in (False, True):
            save_model_ply(layout.model_path(root, obj_id, eval=ev), model)
        infos[obj_id] = compute_object_info(model, sym_disc.get(obj_id, ()), sym_cont.get(obj_id, ()))
        render_models[obj_id] = RenderModel(model)
    for ev in (False, True):
        files.write_models_info(layout.models_info_path(root, eval=ev), infos)
    files.write_camera(layout.camera_path(root), Camera(K=K, width=W, height=H, depth_scale=0.1))

    scene_id = 2
    cams, gts, gt_infos, targets = {}, {}, {}, []
    for im_id, insts in SCENE.items():
        res = render([(render_models[o], R, t) for o, R, t in insts], K, W, H, full_masks=True)
        images.write_depth(layout.depth_path(root, "test", scene_id, im_id), res.depth, 0.1)
        images.write_rgb(layout.rgb_path(root, "test", scene_id, im_id), np.zeros((H, W, 3), np.uint8))
        cams[im_id] = SceneCamera(K=K, depth_scale=0.1)
        gts[im_id] = [GtPose(obj_id=o, R_m2c=R, t_m2c=t) for o, R, t in insts]
        gt_infos[im_id] = [gt_info_from_masks(res.full_masks[i], res.inst_ids == i) for i in range(len(insts))]
        counts: dict[int, int] = {}
        for (o, _, _), info in zip(insts, gt_infos[im_id]):
            if info.visib_fract >= 0.1:
                counts[o] = counts.get(o, 0) + 1
        targets += [Target(scene_id, im_id, o, n) for o, n in sorted(counts.items())]
    files.write_scene_camera(layout.scene_camera_path(root, "test", scene_id), cams)
    files.write_scene_gt(layout.scene_gt_path(root, "test", scene_id), gts)
    files.write_scene_gt_info(layout.scene_gt_info_path(root, "test", scene_id), gt_infos)
    files.write_test_targets(layout.test_targets_path(root), targets)
    return root


@pytest.fixture(scope="module")
def ds(dataset_root):
    from cvampose.bop.dataset import BopDataset

    return BopDataset(dataset_root, split="test")


def gt_estimates(ds, skip=()) -> list[PoseEstimate]:
    """One estimate per GT instance (also the non-target one), score 1, time per image."""
    out = []
    for scene_id, im_id in ds.images():
        for g, gt in enumerate(ds.annotations(scene_id, im_id).gts):
            if (im_id, g) in skip:
                continue
            out.append(PoseEstimate(scene_id, im_id, gt.obj_id, 1.0, gt.R_m2c, gt.t_m2c, time=0.5))
    return out


def obj_data(ds, obj_id):
    from cvampose.bop.symmetries import symmetry_transforms

    pts = ds.load_model(obj_id, eval=True).vertices
    R_s, t_s = symmetry_transforms(ds.models_info[obj_id])
    return pts, R_s, t_s, ds.models_info[obj_id].diameter


def evaluate(ds, ests, **kw):
    from cvampose.eval.bop19 import evaluate_bop19

    kw.setdefault("workers", 1)
    return evaluate_bop19(ds, ests, progress=False, **kw)


# ------------------------------------------------------------------------------------------------ errors


def test_fixture_has_the_intended_targets(ds):
    targets = ds.test_targets()
    assert {(t.im_id, t.obj_id): t.inst_count for t in targets} == {
        (0, BOX): 1, (0, CYL): 1, (0, EGG): 1, (1, BOX): 2, (1, CYL): 1,
    }
    info = ds.annotations(2, 1).gt_infos
    assert info[3].visib_fract < 0.1  # the hidden eggbox
    assert info[2].bbox_obj[0] + info[2].bbox_obj[2] >= W - 1  # the cylinder reaches the right image border


def test_errors_are_zero_for_gt_poses(ds):
    for obj_id, R, t in SCENE[0]:
        pts, R_s, t_s, _ = obj_data(ds, obj_id)
        assert pe.mssd(R, t, R, t, pts, R_s, t_s) == pytest.approx(0.0, abs=1e-9)
        assert pe.mspd(R, t, R, t, K, pts, R_s, t_s) == pytest.approx(0.0, abs=1e-9)


def test_translation_gives_mssd_d_and_mspd_f_d_over_z(ds):
    pts, R_s, t_s, _ = obj_data(ds, BOX)
    R, t = SCENE[0][0][1], SCENE[0][0][2]
    d = 7.0
    for direction in (np.array([1.0, 0, 0]), np.array([0, 0.6, 0.8])):
        assert pe.mssd(R, t + d * direction, R, t, pts, R_s, t_s) == pytest.approx(d, rel=1e-12)
    # a shift along x by d moves every projection by f_x d / Z: the max is at the nearest vertex
    z_min = (pts @ R.T + t)[:, 2].min()
    assert pe.mspd(R, t + [d, 0, 0], R, t, K, pts, R_s, t_s) == pytest.approx(K[0, 0] * d / z_min, rel=1e-12)
    flat = np.array([[-10.0, -5, 0], [10, 5, 0], [0, 8, 0]])  # all at depth Z = 400
    one = (np.eye(3)[None], np.zeros((1, 3)))
    assert pe.mspd(np.eye(3), [d, 0, 400], np.eye(3), [0, 0, 400], K, flat, *one) == pytest.approx(500 * d / 400)


def test_discrete_symmetry_turn_gives_zero_mssd(ds):
    pts, R_s, t_s, _ = obj_data(ds, EGG)
    assert len(R_s) == 2
    R, t = SCENE[0][2][1], SCENE[0][2][2]
    R_turned = R @ rot([0, 0, 1], math.pi)
    assert pe.mssd(R_turned, t, R, t, pts, R_s, t_s) == pytest.approx(0.0, abs=1e-9)
    assert pe.mspd(R_turned, t, R, t, K, pts, R_s, t_s) == pytest.approx(0.0, abs=1e-7)
    # the same turn without the symmetry is far off (the bumps and the long axis swap sides)
    no_sym = (np.eye(3)[None], np.zeros((1, 3)))
    assert pe.mssd(R_turned, t, R, t, pts, *no_sym) > 60.0


def test_continuous_symmetry_turn_within_discretisation_residual(ds):
    pts, R_s, t_s, _ = obj_data(ds, CYL)
    assert len(R_s) == 315
    R, t = SCENE[0][1][1], SCENE[0][1][2]
    bound = CYL_RADIUS * math.pi / 315
    for angle in (0.3, 1.0, 2.5, math.pi / 315):  # pi/315 = half a step: the worst case
        e = pe.mssd(R @ rot([0, 0, 1], angle), t, R, t, pts, R_s, t_s)
        assert e <= bound + 1e-9
    # about another axis, the symmetry does not help
    assert pe.mssd(R @ rot([1, 0, 0], 0.3), t, R, t, pts, R_s, t_s) > 5.0


def test_vectorised_mssd_equals_a_loop_over_symmetries(ds):
    pts, R_s, t_s, _ = obj_data(ds, CYL)
    rng = np.random.default_rng(0)
    R_e, t_e = rot(rng.normal(size=3), 0.4), np.array([5.0, -3.0, 530.0])
    R_g, t_g = SCENE[0][1][1], SCENE[0][1][2]
    pe_pts = pts @ R_e.T + t_e
    naive = min(np.linalg.norm(pe_pts - (pts @ (R_g @ Rs).T + (R_g @ ts + t_g)), axis=1).max() for Rs, ts in zip(R_s, t_s))
    assert pe.mssd(R_e, t_e, R_g, t_g, pts, R_s, t_s) == pytest.approx(naive, rel=1e-12)
    proj = lambda R, t: (lambda x: x[:, :2] / x[:, 2:])((pts @ R.T + t) @ K.T)
    naive_p = min(np.linalg.norm(proj(R_e, t_e) - proj(R_g @ Rs, R_g @ ts + t_g), axis=1).max() for Rs, ts in zip(R_s, t_s))
    assert pe.mspd(R_e, t_e, R_g, t_g, K, pts, R_s, t_s) == pytest.approx(naive_p, rel=1e-12)


def _render_model(ds, obj_id):
    from cvampose.render.raycast import RenderModel

    return RenderModel(ds.load_model(obj_id, eval=True))


def _depth(ds, im_id):
    from cvampose.bop.images import read_depth

    return read_depth(ds.depth_path(2, im_id), 0.1)


def test_vsd_zero_for_gt_and_one_when_moved_away(ds):
    depth = _depth(ds, 0)
    model = _render_model(ds, BOX)
    R, t = SCENE[0][0][1], SCENE[0][0][2]
    diameter = ds.models_info[BOX].diameter
    e = pe.vsd(R, t, R, t, depth, K, 15.0, pe.VSD_TAUS, diameter, model)
    assert e.shape == (10,) and np.all(e == 0.0)
    away = t * (1 + 0.6 * diameter / np.linalg.norm(t))  # along the viewing ray, > half the diameter
    assert pe.sphere_projections_overlap(diameter / 2, away, t)  # so the shortcut does not apply
    e = pe.vsd(R, away, R, t, depth, K, 15.0, pe.VSD_TAUS, diameter, model)
    assert np.all(e == 1.0)
    # a small shift gives an error that grows as tau shrinks
    e = pe.vsd(R, t + [4.0, 0, 0], R, t, depth, K, 15.0, pe.VSD_TAUS, diameter, model)
    assert 0 < e[-1] < 1 and np.all(np.diff(e) <= 0)


def test_vsd_by_hand_on_a_plane():
    """Two fronto-parallel squares 10 px apart in x, 20 mm apart in depth, nothing in the test depth."""
    d_gt = np.zeros((40, 60), np.float32)
    d_est = np.zeros_like(d_gt)
    d_gt[10:30, 10:30] = 500.0
    d_est[10:30, 20:40] = 520.0
    e = pe.vsd_from_depths(d_est, d_gt, np.zeros_like(d_gt), K, 15.0, [0.01, 0.5], diameter=100.0)
    # union 20 x 30 = 600 px, intersection 200 px whose distances differ by ~20 mm * ray factor (> 1, < 10)
    assert e[0] == pytest.approx(1.0)
    assert e[1] == pytest.approx(400 / 600)
    assert np.all(pe.vsd_from_depths(d_gt * 0, d_gt * 0, d_gt * 0, K, 15.0, [0.1], 100.0) == 1.0)


def test_object_partly_outside_the_image(ds):
    depth = _depth(ds, 1)
    obj_id, R, t = SCENE[1][2]
    model = _render_model(ds, obj_id)
    pts, R_s, t_s, diameter = obj_data(ds, obj_id)
    proj = (pts @ R.T + t) @ K.T
    assert (proj[:, 0] / proj[:, 2]).max() > W  # really cut by the border
    assert np.all(pe.vsd(R, t, R, t, depth, K, 15.0, pe.VSD_TAUS, diameter, model) == 0.0)
    z_min = (pts @ R.T + t)[:, 2].min()
    assert pe.mspd(R, t + [3.0, 0, 0], R, t, K, pts, R_s, t_s) == pytest.approx(500 * 3.0 / z_min, rel=1e-6)
    e = pe.vsd(R, t + [6.0, 0, 0], R, t, depth, K, 15.0, pe.VSD_TAUS, diameter, model)
    assert np.all((e >= 0) & (e <= 1)) and e[0] > 0


def test_shortcuts():
    assert not pe.sphere_projections_overlap(10.0, [0, 0, 500], [100, 0, 500])  # 0.2 apart vs 0.04
    assert pe.sphere_projections_overlap(10.0, [0, 0, 500], [15, 0, 500])
    assert not pe.sphere_projections_overlap(10.0, [0, 0, 0], [0, 0, 500])
    assert pe.spheres_overlap(50.0, [0, 0, 500], [0, 0, 549.9]) and not pe.spheres_overlap(50.0, [0, 0, 500], [0, 0, 550])


# ---------------------------------------------------------------------------------------------- matching


def test_greedy_matching_by_score_lowest_error_below_threshold():
    errors = np.array([[[0.2, 0.1], [0.05, 0.3]]])  # (T=1, E=2, G=2)
    # the higher-scored estimate 1 takes GT 0 (its lowest error); estimate 0 then gets GT 1
    assert greedy_match(errors, np.array([0.25]), np.array([0.1, 0.9]), np.array([True, True]))[0].tolist() == [1, 0]
    # estimate 0 first: it takes GT 1 (0.1 < 0.2); estimate 1 takes GT 0
    assert greedy_match(errors, np.array([0.25]), np.array([0.9, 0.1]), np.array([True, True]))[0].tolist() == [1, 0]
    # strict threshold, invalid GTs never matched
    assert greedy_match(errors, np.array([0.05]), np.array([0.1, 0.9]), np.array([True, True]))[0].tolist() == [-1, -1]
    assert greedy_match(errors, np.array([0.25]), np.array([0.1, 0.9]), np.array([False, True]))[0].tolist() == [-1, 0]
    # ties go to the lower GT index; NaN never matches
    tie = np.array([[[0.1, 0.1, np.nan]]])
    assert greedy_match(tie, np.array([1.0]), np.array([1.0]), np.ones(3, bool))[0].tolist() == [0, -1, -1]


def test_valid_gts_are_the_inst_count_most_visible():
    valid = valid_gt_mask([1, 1, 2, 1, 3], [0.5, 0.9, 0.3, 0.05, 0.8], {1: 2, 2: 1})
    assert valid.tolist() == [True, True, True, False, False]


# ------------------------------------------------------------------------------------------------- BOP19


def test_gt_derived_results_score_one(ds):
    res = evaluate(ds, gt_estimates(ds))
    assert res["AR"] == 1.0 and res["AR_VSD"] == 1.0 and res["AR_MSSD"] == 1.0 and res["AR_MSPD"] == 1.0
    assert res["n_targets"] == 6 and res["n_estimates"] == 6  # the hidden eggbox's estimate is not kept
    assert set(res["per_object"]) == {BOX, CYL, EGG}
    assert all(s["AR"] == 1.0 for s in res["per_object"].values())
    assert res["protocol"] == "bop" and len(res["targets"]) == 6
    rec = res["targets"][0]
    assert set(rec) >= {"scene_id", "im_id", "obj_id", "gt_idx", "visib_fract", "est_index", "vsd", "mssd", "mspd"}
    assert all(r["est_index"] is not None and r["mssd"] < 1e-9 and max(r["vsd"]) == 0.0 for r in res["targets"])


def test_no_estimates_give_zero(ds):
    res = evaluate(ds, [])
    assert res["AR"] == 0.0 and res["n_targets"] == 6 and res["n_estimates"] == 0
    assert all(r["est_index"] is None and r["mspd"] is None for r in res["targets"])


def test_two_estimates_for_one_target(ds):
    gts = ds.annotations(2, 0).gts
    good = PoseEstimate(2, 0, BOX, 0.5, gts[0].R_m2c, gts[0].t_m2c)
    bad = PoseEstimate(2, 0, BOX, 0.9, gts[0].R_m2c, gts[0].t_m2c + [100.0, 0, 0])
    # inst_count 1: only the better-scored estimate is kept, and it is wrong
    res = evaluate(ds, [good, bad])
    assert res["per_object"][BOX]["AR"] == 0.0 and res["n_estimates"] == 1
    # swap the scores: the right one is kept and matched
    res = evaluate(ds, [PoseEstimate(2, 0, BOX, 0.9, good.R_m2c, good.t_m2c), PoseEstimate(2, 0, BOX, 0.5, bad.R_m2c, bad.t_m2c)])
    assert res["per_object"][BOX]["AR"] == pytest.approx(1 / 3)  # 1 of the 3 box targets
    assert [r["est_index"] for r in res["targets"] if r["obj_id"] == BOX] == [0, None, None]
    # image 1 has two boxes (inst_count 2): two estimates at box A; the second must not take box B
    a = ds.annotations(2, 1).gts[0]
    ests = [PoseEstimate(2, 1, BOX, 0.9, a.R_m2c, a.t_m2c), PoseEstimate(2, 1, BOX, 0.8, a.R_m2c, a.t_m2c + [1.0, 0, 0])]
    res = evaluate(ds, ests)
    recs = {r["gt_idx"]: r for r in res["targets"] if r["im_id"] == 1 and r["obj_id"] == BOX}
    assert recs[0]["est_index"] == 0 and recs[1]["mssd"] > 50
    assert res["per_object"][BOX]["n_targets"] == 3
    assert res["per_object"][BOX]["AR_MSSD"] == pytest.approx(1 / 3)  # box A of image 1 only


def test_target_without_estimate_bop_vs_paper(ds):
    ests = gt_estimates(ds, skip={(0, 1)})  # no estimate at all for the cylinder of image 0
    bop = evaluate(ds, ests, protocol="bop")
    assert bop["AR"] == pytest.approx(5 / 6) and bop["per_object"][CYL]["AR"] == pytest.approx(0.5)
    # paper, no detection file: only targets with a row are kept (the cylinder of image 0 is dropped); the two
    # boxes of image 1 share that target's one estimate (the first row, box 0's GT): box recall 2/3
    paper = evaluate(ds, ests, protocol="paper")
    assert paper["protocol"] == "paper" and paper["n_targets"] == 5
    assert paper["AR"] == pytest.approx((2 / 3 + 1 + 1) / 3)
    assert not [r for r in paper["targets"] if r["obj_id"] == CYL and r["im_id"] == 0]


def test_paper_protocol_averages_per_object(ds):
    ests = gt_estimates(ds)
    # make the second box of image 1 the higher-scoring row: it is the target's estimate, the first box misses
    ests = [e if not (e.im_id == 1 and e.obj_id == BOX and e.t_m2c[0] > 0) else
            PoseEstimate(e.scene_id, e.im_id, e.obj_id, 2.0, e.R_m2c, e.t_m2c, e.time) for e in ests]
    assert evaluate(ds, ests, protocol="bop")["AR"] == 1.0
    paper = evaluate(ds, ests, protocol="paper")
    assert paper["AR"] == pytest.approx((2 / 3 + 1 + 1) / 3)
    box1 = sorted((r["gt_idx"], r["mssd"]) for r in paper["targets"] if r["im_id"] == 1 and r["obj_id"] == BOX)
    assert box1[0][1] > 50 and box1[1][1] == pytest.approx(0.0, abs=1e-9)


# ---------------------------------------------------------------------------------- the paper's protocol

def _paper_case(ds):
    """A hand-made case: detections (scores around 0.9, file order), rows (ties, duplicates, a miss)."""
    from cvampose.bop.records import Detection

    box = np.array([10.0, 10.0, 40.0, 40.0])
    det = lambda im, obj, score: Detection(2, im, obj, score, box, 0.01)  # noqa: E731
    detections = [det(0, BOX, 0.95), det(0, CYL, 0.9), det(0, CYL, 0.5),  # the cylinder: none > 0.9, dropped
                  det(0, EGG, 0.3), det(0, EGG, 0.99), det(1, BOX, 0.92), det(1, CYL, 0.97),  # (1, CYL): no row
                  det(1, EGG, 0.99)]  # not a target
    gt = {(im, g): (o, R, t) for im, insts in SCENE.items() for g, (o, R, t) in enumerate(insts)}
    row = lambda im, g, score, R=None, t=None: PoseEstimate(  # noqa: E731
        2, im, gt[(im, g)][0], score, gt[(im, g)][1] if R is None else R, gt[(im, g)][2] if t is None else t, 0.5)
    R0, t0 = gt[(0, 0)][1], gt[(0, 0)][2]
    shifted = t0 + [4.0, 0.0, 14.0]
    flip = np.diag([-1.0, -1.0, 1.0])  # the eggbox's symmetry: as good as its GT
    rows = [row(0, 0, 0.6, t=shifted), row(0, 0, 0.6, t=t0 + [0, 0, 200.0]), row(0, 0, 0.1),  # tie: earliest
            row(0, 1, 1.0), row(0, 2, 1.0, R=gt[(0, 2)][1] @ flip), row(1, 0, 1.0), row(1, 3, 1.0)]
    return detections, rows, (R0, shifted)


def test_paper_protocol_on_a_hand_made_case(ds):
    """Computed by hand from the three errors: VSD on the diagonal (tau_i, th_i), per-object mean."""
    detections, rows, (R0, shifted) = _paper_case(ds)
    th = np.asarray(pe.VSD_THRESHOLDS)
    D = ds.models_info[BOX].diameter
    pts, R_s, t_s, _ = obj_data(ds, BOX)
    model = _render_model(ds, BOX)
    # box, image 0: the shifted estimate (the earliest of the two 0.6 rows)
    v_a = pe.vsd(R0, shifted, R0, SCENE[0][0][2], _depth(ds, 0), K, 15.0, pe.VSD_TAUS, D, model)
    m_a = pe.mssd(R0, shifted, R0, SCENE[0][0][2], pts, R_s, t_s)
    p_a = pe.mspd(R0, shifted, R0, SCENE[0][0][2], K, pts, R_s, t_s)
    # box, image 1: one estimate (box 0's GT) for both GT boxes: box 0 exact, box 1 far off
    (_, R1, t1), (_, R2, t2) = SCENE[1][0], SCENE[1][1]
    v_c = pe.vsd(R1, t1, R2, t2, _depth(ds, 1), K, 15.0, pe.VSD_TAUS, D, model)
    m_c = pe.mssd(R1, t1, R2, t2, pts, R_s, t_s)
    p_c = pe.mspd(R1, t1, R2, t2, K, pts, R_s, t_s)
    diag = lambda v: np.mean(v < th)  # noqa: E731
    below = lambda e, ths: np.mean(e < np.asarray(ths))  # noqa: E731
    box_vsd = (diag(v_a) + 1.0 + diag(v_c)) / 3
    box_mssd = (below(m_a, np.asarray(pe.MSSD_THRESHOLDS) * D) + 1.0 + below(m_c, np.asarray(pe.MSSD_THRESHOLDS) * D)) / 3
    ths_px = np.asarray(pe.MSPD_THRESHOLDS) * W / 640
    box_mspd = (below(p_a, ths_px) + 1.0 + below(p_c, ths_px)) / 3
    # objects: box (3 samples), eggbox (1, exact), cylinder (image 1 only: a detection but no row, a miss)
    want = {"AR_VSD": (box_vsd + 1 + 0) / 3, "AR_MSSD": (box_mssd + 1 + 0) / 3, "AR_MSPD": (box_mspd + 1 + 0) / 3}
    res = evaluate(ds, rows, protocol="paper", detections=detections)
    for k, v in want.items():
        assert res[k] == pytest.approx(v, abs=1e-12), k
    assert res["AR"] == pytest.approx(sum(want.values()) / 3, abs=1e-12)
    assert res["n_targets"] == 5 and res["per_object"][CYL]["AR"] == 0.0
    assert diag(v_a) == 0.7 and np.mean(v_a[:, None] < th[None, :]) < 0.5  # the grid would give less
    assert 0 < m_a < 0.5 * D and m_c > 0.5 * D


def test_paper_protocol_rules_for_unmet_cases(ds):
    detections, rows, _ = _paper_case(ds)
    res = evaluate(ds, rows, protocol="paper", detections=detections)
    recs = {(r["im_id"], r["obj_id"], r["gt_idx"]): r for r in res["targets"]}
    assert set(recs) == {(0, BOX, 0), (0, EGG, 2), (1, BOX, 0), (1, BOX, 1), (1, CYL, 2)}
    assert recs[(0, BOX, 0)]["est_index"] == 0  # highest score, earliest on ties
    assert recs[(1, BOX, 0)]["est_index"] == recs[(1, BOX, 1)]["est_index"] == 5  # both boxes, one estimate
    assert recs[(1, CYL, 2)]["est_index"] is None  # kept, no row: a miss in the denominator
    # no object without a kept target is averaged in: drop every cylinder detection
    res = evaluate(ds, rows, protocol="paper", detections=[d for d in detections if d.obj_id != CYL])
    assert CYL not in res["per_object"] and res["AR"] > 0.5


def test_cli_paper_protocol_with_detections(ds, dataset_root, tmp_path, capsys):
    from cvampose.bop.detections import write_detections
    from cvampose.bop.results import write_results_csv

    detections, rows, _ = _paper_case(ds)
    det, csv, out = tmp_path / "det.json", tmp_path / "hand_synth-test.csv", tmp_path / "eval.json"
    write_detections(det, detections)
    write_results_csv(csv, rows)
    argv = ["evaluate", str(dataset_root), str(csv), "--quiet", "--protocol", "paper", "--detections", str(det),
            "--out", str(out), "--workers", "1"]
    assert cli.main(argv) == 0
    capsys.readouterr()
    data = json.loads(out.read_text())
    assert data["AR"] == pytest.approx(evaluate(ds, rows, protocol="paper", detections=detections)["AR"])
    det.write_text('[{"scene_id": 2, "image_id": 0, "category_id": 1, "score": "high", "bbox": [0, 0, 1, 1]}]')
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(det) in err[0] and "score" in err[0]


def test_recall_grows_with_the_threshold_for_a_small_shift(ds):
    ests = [PoseEstimate(e.scene_id, e.im_id, e.obj_id, e.score, e.R_m2c, e.t_m2c + [4.0, 0, 0], e.time) for e in gt_estimates(ds)]
    res = evaluate(ds, ests)
    mspd = res["recalls"]["mspd"]
    assert np.all(np.diff(mspd) >= 0) and 0 < res["AR_MSPD"] < 1
    # MSSD = 4 mm for every target: correct where 4 / diameter < threshold
    diam = [ds.models_info[r["obj_id"]].diameter for r in res["targets"]]
    expected = [np.mean([4.0 / d < th for d in diam]) for th in pe.MSSD_THRESHOLDS]
    assert res["recalls"]["mssd"] == pytest.approx(expected)
    assert all(r["mssd"] == pytest.approx(4.0) for r in res["targets"])


def test_parallel_workers_give_the_same_numbers(ds):
    ests = [PoseEstimate(e.scene_id, e.im_id, e.obj_id, e.score, e.R_m2c, e.t_m2c + [3.0, -2.0, 8.0], e.time) for e in gt_estimates(ds)]
    one, two = evaluate(ds, ests, workers=1), evaluate(ds, ests, workers=2)
    assert one["recalls"] == two["recalls"] and one["AR"] == two["AR"]


# ------------------------------------------------------------------------------------------------------- CLI


def _write_csv(path, ests):
    from cvampose.bop.results import write_results_csv

    write_results_csv(path, ests)
    return path


def test_cli_gt_results_score_one_and_write_json(ds, dataset_root, tmp_path, capsys):
    csv = _write_csv(tmp_path / "gt_synth-test.csv", gt_estimates(ds))
    out = tmp_path / "eval.json"
    assert cli.main(["evaluate", str(dataset_root), str(csv), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "mean" in text and "1.0000" in text
    data = json.loads(out.read_text())
    assert data["AR"] == 1.0 and data["protocol"] == "bop" and data["n_targets"] == 6
    assert set(data["per_object"]) == {"1", "2", "3"}
    assert set(data["per_object"]["1"]) >= {"AR", "AR_VSD", "AR_MSSD", "AR_MSPD"}


def test_cli_header_only_csv_scores_zero(dataset_root, tmp_path, capsys):
    csv = tmp_path / "empty_synth-test.csv"
    csv.write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    out = tmp_path / "eval.json"
    assert cli.main(["evaluate", str(dataset_root), str(csv), "--out", str(out), "--quiet", "--workers", "1"]) == 0
    data = json.loads(out.read_text())
    assert data["AR"] == 0.0 and data["n_estimates"] == 0 and data["n_targets"] == 6 and data["protocol"] == "bop"
    out.unlink()
    # the paper protocol keeps the targets with a row: none here, so there is nothing to score (issue 22)
    assert cli.main(["evaluate", str(dataset_root), str(csv), "--out", str(out), "--quiet", "--protocol", "paper"]) == 2
    assert "no target kept" in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize(
    "row, needle",
    [
        ("2,0,1,1.0,1 0 0 0 1 0 0 0,0 0 500,0.5", "line 3"),  # 8 numbers for R
        ("2,0,9,1.0,1 0 0 0 1 0 0 0 1,0 0 500,0.5", "line 3"),  # no object 9
        ("2,7,1,1.0,1 0 0 0 1 0 0 0 1,0 0 500,0.5", "line 3"),  # no image 7
    ],
)
def test_cli_bad_row_exits_2_naming_the_line(dataset_root, tmp_path, row, needle):
    csv = tmp_path / "bad_synth-test.csv"
    good = "2,0,1,1.0,1 0 0 0 1 0 0 0 1,0 0 500,0.5"
    csv.write_text(f"scene_id,im_id,obj_id,score,R,t,time\n{good}\n{row}\n")
    r = subprocess.run(
        [sys.executable, "-m", "cvampose", "evaluate", str(dataset_root), str(csv), "--quiet"],
        capture_output=True, text=True,
    )
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and str(csv) in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_oracle_ar_benchmark_attributes_a_wrong_rotation_to_the_rotation(ds, tmp_path, capsys):
    """benchmarks/oracle_ar.py: with exact translations and turned rotations, only the variants with the GT
    rotation reach the GT ceiling; a wrong distance alone is fixed by the z_gt variant."""
    import dataclasses

    from conftest import load_benchmark
    from cvampose.bop.results import write_results_csv

    oracle = load_benchmark("oracle_ar")
    turned = [dataclasses.replace(e, R_m2c=e.R_m2c @ rot([1, 0, 0], 1.2)) for e in gt_estimates(ds)]
    csv_path = tmp_path / "turned_tiny-test.csv"
    write_results_csv(csv_path, turned)
    assert oracle.main([str(ds.root), str(csv_path), "--out", str(tmp_path / "o")]) == 0
    v = json.loads(capsys.readouterr().out)["variants"]
    assert v["all_gt"]["AR"] == 1.0 and v["R_gt"]["AR"] == 1.0 and v["R_gt_z_gt"]["AR"] == 1.0
    assert v["estimate"]["AR"] < 0.7 and v["t_gt"]["AR"] == v["estimate"]["AR"]

    far = [dataclasses.replace(e, t_m2c=e.t_m2c * 1.3) for e in gt_estimates(ds)]  # 30 % too far, same ray
    write_results_csv(csv_path, far)
    assert oracle.main([str(ds.root), str(csv_path), "--out", str(tmp_path / "o2")]) == 0
    v = json.loads(capsys.readouterr().out)["variants"]
    assert v["z_gt"]["AR"] == 1.0 and v["R_gt"]["AR"] == v["estimate"]["AR"] < 0.7
