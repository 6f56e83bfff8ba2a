"""The Refiner on its own (cvampose.refine): images of procedural objects rendered at known poses on noisy
backgrounds, candidates near (or far from) the truth, and what verification and refinement make of them."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import within
from cvampose.bop.models import compute_object_info
from cvampose.bop.records import ObjectModel
from cvampose.bop.symmetries import symmetry_transforms
from cvampose.errors import CvamInputError
from cvampose.eval.pose_error import mssd
from cvampose.refine.config import RefineSettings
from cvampose.refine.refiner import ROTATION_DIMS, Candidate, Refiner, search_steps
from cvampose.refine.score import PoseScore
from cvampose.refine.search import ALL_DIMS, compass_search
from cvampose.refine.window import cut_window
from cvampose.render import RenderModel, Shading, mask_bbox, render

W, H = 320, 240
K = np.array([[500.0, 0.0, 160.0], [0.0, 500.0, 120.0], [0.0, 0.0, 1.0]])
SETTINGS = RefineSettings(refine=True)
APE, CAN, CAT, DRILL, EGGBOX, HOLEPUNCHER = 1, 5, 6, 8, 10, 12  # the procedural objects' ids (cvampose.synth)


@functools.lru_cache(maxsize=None)
def _procedural_objects() -> dict:
    from cvampose.synth.objects import procedural_objects

    return {p.model.obj_id: p for p in procedural_objects()}


def procedural(obj_id: int):
    """The procedural object (model and declared symmetries) of ``obj_id``."""
    return _procedural_objects()[obj_id]


@functools.lru_cache(maxsize=None)
def render_model(obj_id: int) -> RenderModel:
    return RenderModel(procedural(obj_id).model)


def rotvec(axis, degrees: float) -> np.ndarray:
    a = np.asarray(axis, float)
    return Rotation.from_rotvec(math.radians(degrees) * a / np.linalg.norm(a)).as_matrix()


def scene(model: RenderModel, R: np.ndarray, t: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(rgb (H, W, 3) uint8, box xywh): the model at (R, t) on smooth colour noise plus pixel noise (std 3), with
    a light off the optical axis; the box of its silhouette as the BOP toolkit draws it."""
    from cvampose.synth.backgrounds import value_noise

    rng = np.random.default_rng(seed)
    background = value_noise(rng, H, W)
    res = render([(model, R, t)], K, W, H, rgb=True, shading=Shading(light_dir=(0.2, -0.3, -1.0), ambient=0.35))
    mask = res.inst_ids >= 0
    img = np.where(mask[..., None], res.rgb, background).astype(np.float64) + rng.normal(0.0, 3.0, (H, W, 3))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), mask_bbox(mask)


def window_score(rgb, box, model, R, t, settings: RefineSettings = SETTINGS, fine: bool = True) -> float:
    """The score the Refiner gives a pose: in the refinement window (``fine``, refine_size px at supersample
    rays a side, moves on every move_stride-th hit) or in the verification window (verify_size px, one ray)."""
    s = settings
    size, supersample, stride = (s.refine_size, s.supersample, s.move_stride) if fine else (s.verify_size, 1, 1)
    window = cut_window(rgb, K, box, size, context=s.context, outlier=s.outlier)
    return PoseScore(window, model, R, t, supersample=supersample, sigma=s.sigma, outlier=s.outlier,
                     move_stride=stride).value


def rotation_error(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Degrees between two rotations."""
    return math.degrees(math.acos(float(np.clip((np.trace(Ra.T @ Rb) - 1.0) / 2.0, -1.0, 1.0))))


def reprojection_error(model: RenderModel, R_e, t_e, R_g, t_g) -> float:
    """Mean distance (px) between the model's vertices projected at the estimate and at the truth."""
    def project(R, t):
        p = model.vertices @ np.asarray(R).T + np.asarray(t)
        q = p @ K.T
        return q[:, :2] / q[:, 2:]

    return float(np.linalg.norm(project(R_e, t_e) - project(R_g, t_g), axis=1).mean())


def truth(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A random rotation and a translation that keeps the object well inside the image."""
    rng = np.random.default_rng(100 + seed)
    R = Rotation.random(random_state=seed).as_matrix()
    return R, np.array([rng.uniform(-25, 25), rng.uniform(-15, 15), rng.uniform(550, 750)])


def perturbed(R, t, seed: int, degrees: float = 6.0, mm: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) turned by ``degrees`` about a random axis and moved by ``mm`` in a random direction."""
    rng = np.random.default_rng(200 + seed)
    d = rng.normal(size=3)
    return rotvec(rng.normal(size=3), degrees) @ R, t + mm * d / np.linalg.norm(d)


def is_pose(R, t) -> bool:
    R, t = np.asarray(R), np.asarray(t)
    return (R.shape == (3, 3) and t.shape == (3,) and bool(np.isfinite(R).all() and np.isfinite(t).all())
            and np.allclose(R @ R.T, np.eye(3), atol=1e-6) and abs(np.linalg.det(R) - 1.0) < 1e-6)


CASES = [(APE, 0), (CAT, 1), (DRILL, 2), (EGGBOX, 3), (HOLEPUNCHER, 4), (APE, 5)]


@functools.lru_cache(maxsize=None)
def refined_case(obj_id: int, seed: int):
    """(rgb, box, truth (R, t), start (R, t), RefineResult) of one case of CASES, refined from one candidate."""
    model = render_model(obj_id)
    R, t = truth(seed)
    rgb, box = scene(model, R, t, seed)
    R0, t0 = perturbed(R, t, seed)
    out = Refiner({obj_id: model}, SETTINGS).refine(rgb, K, box, obj_id, [Candidate(R0, t0, "head")])
    return rgb, box, (R, t), (R0, t0), out


# ------------------------------------------------------------------------------------------ never worse


@pytest.mark.parametrize("obj_id,seed", CASES)
def test_the_refined_pose_never_scores_below_its_start_in_either_window(obj_id, seed):
    """The score the Refiner optimises, recomputed here with the same window and PoseScore: the verified pose
    scores at least the candidate in the verification window, the refined one at least the candidate in the
    refinement window, and the result's scores are those of the poses it returns."""
    model = render_model(obj_id)
    rgb, box, _, (R0, t0), out = refined_case(obj_id, seed)
    assert out.skipped == "" and out.source == "head"
    assert is_pose(out.R, out.t) and is_pose(out.verified_R, out.verified_t)
    start_verify = window_score(rgb, box, model, R0, t0, fine=False)
    start_fine = window_score(rgb, box, model, R0, t0, fine=True)
    assert out.verified_score >= start_verify
    assert out.score >= start_fine
    assert out.score == pytest.approx(window_score(rgb, box, model, out.R, out.t, fine=True), rel=1e-6)
    assert out.verified_score == pytest.approx(
        window_score(rgb, box, model, out.verified_R, out.verified_t, fine=False), rel=1e-6)
    assert out.renders >= 2 and out.seconds > 0  # the candidate and at least one search render
    # verify_only stops at the verified pose: the same one, scored in the verification window
    only = Refiner({obj_id: model}, SETTINGS).refine(rgb, K, box, obj_id, [Candidate(R0, t0, "head")],
                                                      verify_only=True)
    assert np.array_equal(only.R, out.verified_R) and np.array_equal(only.t, out.verified_t)
    assert only.score == only.verified_score == out.verified_score


def test_refinement_from_a_few_degrees_and_millimetres_reduces_the_pose_error():
    """Over the cases (6 degrees and 6 mm off the truth), refinement brings the rotation and the image
    position closer to the truth: the median rotation error halves, the median reprojection error falls by
    40 %, five cases of six improve in both, and none flips (a local search can settle in a nearby optimum:
    the ape of case 0 ends 20 degrees off, its depth 27 mm out, at a score below the truth's)."""
    rot_before, rot_after, px_before, px_after = [], [], [], []
    for obj_id, seed in CASES:
        model = render_model(obj_id)
        _, _, (R, t), (R0, t0), out = refined_case(obj_id, seed)
        rot_before.append(rotation_error(R0, R))
        rot_after.append(rotation_error(out.R, R))
        px_before.append(reprojection_error(model, R0, t0, R, t))
        px_after.append(reprojection_error(model, out.R, out.t, R, t))
    report = (rot_before, rot_after, px_before, px_after)
    assert np.median(rot_after) < 0.5 * np.median(rot_before), report
    assert np.median(px_after) < 0.6 * np.median(px_before), report
    better = [ra < rb and pa < pb for rb, ra, pb, pa in zip(*report)]
    assert sum(better) >= 5, report
    assert max(rot_after) < 25.0, report


def test_a_depth_off_by_six_percent_is_corrected():
    """The true rotation, the translation scaled by 0.94 or 1.06 along its viewing ray (the same image position,
    a box 6 % too large or small): ten cases of twelve end nearer the true depth (all do here), the median
    within a third."""
    before, after = [], []
    for obj_id, seed in CASES:
        model = render_model(obj_id)
        R, t = truth(seed)
        rgb, box = scene(model, R, t, seed)
        refiner = Refiner({obj_id: model}, SETTINGS)
        for factor in (0.94, 1.06):
            out = refiner.refine(rgb, K, box, obj_id, [Candidate(R, t * factor, "head")])
            before.append(abs(t[2] * factor - t[2]))
            after.append(abs(out.t[2] - t[2]))
    assert sum(a < b for a, b in zip(after, before)) >= 10, (before, after)
    assert np.median(after) < np.median(before) / 3, (before, after)


def test_verification_picks_the_true_pose_among_bad_candidates():
    """The truth (source ``mode``, third) among candidates turned 35 to 180 degrees away: verification keeps the
    true rotation (alignment moves only the translation) and reports the candidate it came from."""
    obj_id = APE
    model = render_model(obj_id)
    R, t = truth(7)
    rgb, box = scene(model, R, t, 7)
    bad = [Candidate(rotvec(axis, deg) @ R, t, "lut")
           for axis, deg in (((1, 0, 0), 90), ((0, 1, 0), 180), ((0, 0, 1), 35), ((1, 1, 0), 60), ((0, 1, 1), 120))]
    cands = bad[:2] + [Candidate(R, t, "mode")] + bad[2:]
    refiner = Refiner({obj_id: model}, SETTINGS)
    out = refiner.refine(rgb, K, box, obj_id, cands, verify_only=True)
    assert out.source == "mode"
    assert rotation_error(out.verified_R, R) < 1e-6
    assert np.linalg.norm(out.verified_t - t) < 10.0
    assert out.verified_score >= max(window_score(rgb, box, model, c.R, c.t, fine=False) for c in cands)
    assert out.renders >= len(cands)  # every candidate rendered once
    full = refiner.refine(rgb, K, box, obj_id, cands)  # and the refinement stays at the truth
    assert full.source == "mode" and rotation_error(full.R, R) < 3.0
    assert reprojection_error(model, full.R, full.t, R, t) < 1.5


# ------------------------------------------------------------------------------------------ symmetries


@pytest.mark.parametrize("obj_id", [EGGBOX, CAN])
def test_a_symmetric_object_is_refined_up_to_its_symmetry(obj_id):
    """The eggbox (declared: a 180 degree turn about z) and the can (continuous about z, here a turn by 75
    degrees: ten of its 48 segments, so the mesh maps onto itself) rendered at P. Refined from the symmetric
    twin P o S (turned 5 degrees, moved 6 mm) the pose is right by the symmetry-aware MSSD, though far from P
    itself: the search does not pull towards P, it ends as well (score) as the same start on P's side."""
    po = procedural(obj_id)
    model = render_model(obj_id)
    info = compute_object_info(po.model, po.symmetries_discrete, po.symmetries_continuous)
    R_syms, t_syms = symmetry_transforms(info, max_sym_disc_step=0.05)
    if obj_id == EGGBOX:
        assert len(R_syms) == 2
        S = R_syms[1]
        assert np.allclose(S, np.diag([-1.0, -1.0, 1.0])) and np.allclose(t_syms[1], 0)
    else:
        assert po.symmetries_continuous and np.allclose(po.symmetries_continuous[0][0], [0, 0, 1])
        S = rotvec((0, 0, 1), 75.0)
    R = Rotation.from_euler("xyz", [110, 20, 30], degrees=True).as_matrix()
    t = np.array([10.0, -8.0, 650.0])
    rgb, box = scene(model, R, t, seed=11)
    dR = rotvec((0.3, -0.5, 0.8), 5.0)
    dt = np.array([4.0, -3.0, 3.0])
    # the image cannot tell P from its twin
    assert window_score(rgb, box, model, R @ S, t) == pytest.approx(window_score(rgb, box, model, R, t), rel=0.01)
    refiner = Refiner({obj_id: model}, SETTINGS)
    twin = refiner.refine(rgb, K, box, obj_id, [Candidate(dR @ R @ S, t + dt, "head")])
    plain = refiner.refine(rgb, K, box, obj_id, [Candidate(dR @ R, t + dt, "head")])
    verts = po.model.vertices
    err_twin = mssd(twin.R, twin.t, R, t, verts, R_syms, t_syms)
    err_start = mssd(dR @ R @ S, t + dt, R, t, verts, R_syms, t_syms)
    assert err_twin < 0.12 * info.diameter, (err_start, err_twin)
    assert mssd(twin.R, twin.t, R, t, verts, np.eye(3)[None], np.zeros((1, 3))) > 0.25 * info.diameter
    assert twin.score == pytest.approx(plain.score, rel=0.02)
    assert err_twin == pytest.approx(mssd(plain.R, plain.t, R, t, verts, R_syms, t_syms), abs=0.03 * info.diameter)


# ------------------------------------------------------------------------------------------ edge cases


def _box_mesh_without_colours(obj_id: int = 3) -> ObjectModel:
    import trimesh

    mesh = trimesh.creation.box(extents=(80.0, 60.0, 40.0))
    return ObjectModel(obj_id=obj_id, vertices=np.asarray(mesh.vertices, float),
                       faces=np.asarray(mesh.faces, np.int64))


def test_a_model_without_vertex_colours_is_refined_in_its_default_grey():
    """A trimesh box with no colours: RenderModel paints it the default grey (170), the image shows it so,
    and the refinement gives a pose that scores no lower than its start and lies closer to the truth."""
    om = _box_mesh_without_colours()
    assert om.vertex_colors is None
    model = RenderModel(om)
    assert np.all(model.vertex_colors == 170.0)
    R = Rotation.from_euler("xyz", [25, -35, 15], degrees=True).as_matrix()
    t = np.array([5.0, 0.0, 600.0])
    rgb, box = scene(model, R, t, seed=3)
    R0, t0 = rotvec((0, 0, 1), 6.0) @ R, t + np.array([5.0, -3.0, 0.0])
    out = Refiner({3: model}, SETTINGS).refine(rgb, K, box, 3, [Candidate(R0, t0, "head")])
    assert out.skipped == "" and is_pose(out.R, out.t)
    assert out.score >= window_score(rgb, box, model, R0, t0)
    assert reprojection_error(model, out.R, out.t, R, t) < reprojection_error(model, R0, t0, R, t)


def _edge_detection(kind: str):
    """(rgb, box, candidates, expected skip reason or None) of one edge case, the ape unless said."""
    model = render_model(APE)
    R = Rotation.from_euler("xyz", [20, -30, 40], degrees=True).as_matrix()
    t = np.array([0.0, 0.0, 600.0])
    if kind in ("corner, box clipped to the image", "corner, box leaving the image"):
        t = np.array([-160.0 * 600 / 500, -120.0 * 600 / 500, 600.0])  # centred on the image's corner
        rgb, box = scene(model, R, t)
        if kind == "corner, box leaving the image":
            box = np.array([-45.0, -50.0, 90.0, 100.0])
        return rgb, box, [Candidate(R, t, "head")], None
    if kind.startswith("closer than the image"):
        tz = {"closer than the image": 80.0, "closer than the image, through the camera plane": 20.0}[kind]
        t = np.array([0.0, 0.0, tz])  # 100 mm of ape 80 mm away: it covers the whole image
        rgb, box = scene(model, R, t)
        assert np.array_equal(box, [0, 0, W - 1, H - 1])
        return rgb, box, [Candidate(R, t, "head"), Candidate(R, t * 1.5, "lut")], None
    rgb, box = scene(model, R, t)
    if kind == "box entirely outside the image":
        return rgb, np.array([1000.0, 1000.0, 60.0, 60.0]), [Candidate(R, t, "head")], "outside the image"
    if kind == "box larger than the image around it":
        return rgb, np.array([-300.0, -300.0, 1000.0, 1000.0]), [Candidate(R, t, "head")], "outside the image"
    if kind == "box of width 0":
        return rgb, np.array([box[0], box[1], 0.0, box[3]]), [Candidate(R, t, "head")], None
    if kind == "candidates behind the camera":
        return rgb, box, [Candidate(R, -t, "head"), Candidate(R, t * [1, 1, -2], "mode")], "no candidate"
    if kind == "object without a model":
        return rgb, box, [Candidate(R, t, "head")], "no model of object 7"
    raise AssertionError(kind)


EDGE_CASES = ["corner, box clipped to the image", "corner, box leaving the image", "closer than the image",
              "closer than the image, through the camera plane", "box entirely outside the image",
              "box larger than the image around it", "box of width 0", "candidates behind the camera",
              "object without a model"]


@pytest.mark.parametrize("kind", EDGE_CASES)
def test_an_edge_case_gives_a_pose_or_a_skip_with_its_reason(kind):
    """Never an exception: a pose (finite, a rotation) that scores at least the best candidate where the
    detection could be scored, else the first candidate unchanged with ``skipped`` saying why."""
    rgb, box, cands, skip = _edge_detection(kind)
    obj_id = 7 if kind == "object without a model" else APE
    with within(20):
        out = Refiner({APE: render_model(APE)}, SETTINGS).refine(rgb, K, box, obj_id, cands)
    assert is_pose(out.R, out.t)
    if skip is None:
        assert out.skipped == "" and math.isfinite(out.score) and math.isfinite(out.verified_score)
        model = render_model(APE)
        assert out.verified_score >= max(window_score(rgb, box, model, c.R, c.t, fine=False) for c in cands)
    else:
        assert skip in out.skipped
        assert out.R is cands[0].R and out.t is cands[0].t and out.source == cands[0].source
        assert math.isnan(out.score) and math.isnan(out.verified_score)


def test_no_candidates_is_a_value_error():
    with pytest.raises(ValueError, match="no candidate"):
        Refiner({APE: render_model(APE)}).refine(np.zeros((H, W, 3), np.uint8), K, [10, 10, 50, 50], APE, [])


@pytest.mark.parametrize("box", [[100.0, 80.0, 0.0, 0.0], [np.nan, 80.0, 40.0, 40.0], [100.0, 80.0, np.inf, 40.0]])
def test_an_empty_or_non_finite_box_is_skipped(box):
    model = render_model(APE)
    R = Rotation.from_euler("xyz", [20, -30, 40], degrees=True).as_matrix()
    t = np.array([0.0, 0.0, 600.0])
    rgb, _ = scene(model, R, t)
    out = Refiner({APE: model}, SETTINGS).refine(rgb, K, np.array(box), APE, [Candidate(R, t, "head")])
    assert out.skipped and out.R is R


def test_a_candidate_at_depth_zero_gives_a_pose():
    model = render_model(APE)
    R = Rotation.from_euler("xyz", [20, -30, 40], degrees=True).as_matrix()
    t = np.array([0.0, 0.0, 0.0])
    rgb, box = scene(model, R, t)
    out = Refiner({APE: model}, SETTINGS).refine(rgb, K, box, APE, [Candidate(R, t, "head")])
    assert is_pose(out.R, out.t)


# ------------------------------------------------------------------------------------------ settings


@pytest.mark.parametrize("change,flag", [
    (dict(verify_size=4), "--verify-size"),
    (dict(refine_size=257), "--refine-size"),
    (dict(outlier=1.5), "--outlier"),
    (dict(sigma=0.0), "--sigma"),
    (dict(supersample=0), "--supersample"),
    (dict(context=1.0), "--context"),
    (dict(candidate_modes=148), "--candidate-modes"),
    (dict(max_renders=0), "--max-renders"),
    (dict(min_scale=0.6, coarse_scale=0.5), "--min-scale"),
])
def test_settings_out_of_range_are_refused_naming_the_flag(change, flag):
    with pytest.raises(CvamInputError) as caught:
        RefineSettings(**change).validate()
    assert caught.value.field == flag and flag in str(caught.value)


def test_the_defaults_and_edges_of_the_ranges_are_accepted():
    RefineSettings().validate()
    RefineSettings(verify_size=8, refine_size=256, outlier=0.9, min_scale=0.5, coarse_scale=0.5).validate()
    assert RefineSettings().refine is False  # the published method has no refinement
    s = RefineSettings(refine=True, sigma=20.0)
    assert s.resolved() == s and s.resolved() is not s


@pytest.mark.filterwarnings("ignore:invalid value encountered in log:RuntimeWarning")
def test_a_refiner_refuses_settings_out_of_range():
    model = render_model(APE)
    R = Rotation.from_euler("xyz", [20, -30, 40], degrees=True).as_matrix()
    t = np.array([0.0, 0.0, 600.0])
    rgb, box = scene(model, R, t)
    with pytest.raises(CvamInputError, match="--outlier"):
        Refiner({APE: model}, RefineSettings(outlier=1.5)).refine(rgb, K, box, APE, [Candidate(R, t, "head")])


def test_a_budget_of_one_render_still_gives_a_valid_pose_no_worse_than_its_start():
    obj_id, seed = CASES[0]
    model = render_model(obj_id)
    rgb, box, _, (R0, t0), full = refined_case(obj_id, seed)
    s = dataclasses.replace(SETTINGS, max_renders=1)
    out = Refiner({obj_id: model}, s).refine(rgb, K, box, obj_id, [Candidate(R0, t0, "head")])
    assert out.skipped == "" and is_pose(out.R, out.t)
    assert out.score >= window_score(rgb, box, model, R0, t0, s)
    assert out.renders < full.renders


def test_a_search_stops_within_one_round_of_its_render_budget():
    """``max_renders`` is checked before each round: a search renders at most one round past it (each
    rendered dimension twice, the combined move and the chosen one), and a larger budget renders more."""
    obj_id, seed = CASES[0]
    model = render_model(obj_id)
    rgb, box, _, (R0, t0), _ = refined_case(obj_id, seed)
    s = SETTINGS
    window = cut_window(rgb, K, box, s.verify_size, context=s.context, outlier=s.outlier)

    def render_at(R, t):
        return PoseScore(window, model, R, t, supersample=1, sigma=s.sigma, outlier=s.outlier)

    steps = search_steps(s.verify_size, s.context, s.translation_step, s.rotation_step)
    start = render_at(R0, t0)
    one_round = 2 * len(ROTATION_DIMS) + 2
    used = []
    for budget in (1, 4, 200):
        r = compass_search(start, render_at, window.K, steps, ALL_DIMS, 1e-3, budget, rendered_dims=ROTATION_DIMS)
        assert r.renders <= budget + one_round - 1, (budget, r.renders)
        assert r.score.value >= start.value and is_pose(r.R, r.t)
        used.append(r.renders)
    assert used[0] <= used[1] < used[2]
