"""The rotation heads that pick a pose (grid classification, K hypotheses) and the val score of the BOP kind."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from cvampose.eval import pose_error as pe
from cvampose.eval.val_score import ObjectGeometry, mssd_mspd, pose_ar
from cvampose.models.heads import HeadsConfig, PoseHeads
from cvampose.models.rotation import rot6d_to_rotmat, rotation_angle_deg
from cvampose.models.rotation_grid import (
    cell_angles,
    grid_neighbours,
    quaternion_to_rotmat,
    refine_argmax,
    rotmat_to_quaternion,
    soft_labels,
    super_fibonacci_quaternions,
    top_modes,
)
from cvampose.train.heads import rotation_loss_fn

pytestmark = pytest.mark.usefixtures("one_thread")  # conftest.py


def test_grid_is_near_uniform_and_covers_so3():
    q = super_fibonacci_quaternions(4096)
    assert q.shape == (4096, 4)
    assert torch.allclose(q.norm(dim=1), torch.ones(4096, dtype=q.dtype))
    # every random rotation has a cell within the covering radius (~ a few times the 11 deg spacing)
    R = torch.as_tensor(Rotation.random(2000, random_state=0).as_matrix())
    theta = cell_angles(q, R, torch.zeros(2000, dtype=torch.long), [torch.eye(3)[None].double()])
    nearest = torch.rad2deg(theta.min(dim=1).values)
    assert float(nearest.max()) < 16.0
    assert 4.0 < float(nearest.mean()) < 9.0
    # balanced: each cell is the nearest of about the same share of random rotations (no hole, no cluster)
    owners = torch.bincount(theta.argmin(dim=1), minlength=4096)
    assert int(owners.max()) <= 4


def test_quaternion_round_trip_and_matches_scipy():
    R = Rotation.random(500, random_state=1).as_matrix()
    q = rotmat_to_quaternion(torch.as_tensor(R))
    assert torch.allclose(quaternion_to_rotmat(q), torch.as_tensor(R), atol=1e-12)
    ref = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]  # scipy: x, y, z, w
    ref = np.where(ref[:, :1] < 0, -ref, ref)
    assert np.allclose(q.numpy(), ref, atol=1e-12)


def test_soft_labels_peak_at_every_symmetric_equivalent():
    q = super_fibonacci_quaternions(4096)
    flip = torch.as_tensor(Rotation.from_euler("z", 180, degrees=True).as_matrix())
    syms = [torch.eye(3, dtype=torch.float64)[None], torch.stack((torch.eye(3, dtype=torch.float64), flip))]
    R_gt = torch.as_tensor(Rotation.random(1, random_state=2).as_matrix())
    p_plain = soft_labels(q, R_gt, torch.tensor([0]), syms, math.radians(10))
    p_sym = soft_labels(q, R_gt, torch.tensor([1]), syms, math.radians(10))
    near_gt = cell_angles(q, R_gt, torch.tensor([0]), syms)[0] < math.radians(30)
    near_flip = cell_angles(q, R_gt @ flip, torch.tensor([0]), syms)[0] < math.radians(30)
    assert float(p_plain[0, near_gt].sum()) > 0.95 and float(p_plain[0, near_flip].sum()) < 1e-6
    assert 0.4 < float(p_sym[0, near_gt].sum()) < 0.6 and 0.4 < float(p_sym[0, near_flip].sum()) < 0.6


def test_refined_argmax_lands_between_cells_and_top_modes_find_two_peaks():
    q = super_fibonacci_quaternions(4096)
    nb = grid_neighbours(q, 12)
    R_a = torch.as_tensor(Rotation.random(1, random_state=3).as_matrix())
    R_b = R_a @ torch.as_tensor(Rotation.from_euler("x", 120, degrees=True).as_matrix())
    # logits of a sharp distribution centred on R_a (off-grid): the refined rotation is closer than the cell
    theta = cell_angles(q, R_a, torch.tensor([0]), [torch.eye(3, dtype=torch.float64)[None]])
    logits = (-0.5 * (theta / math.radians(6)) ** 2).float()
    R_cell = quaternion_to_rotmat(q[logits.argmax(dim=1)])
    R_ref = quaternion_to_rotmat(refine_argmax(logits, q.float(), nb).double())
    assert float(rotation_angle_deg(R_ref, R_a)) < float(rotation_angle_deg(R_cell, R_a)) + 0.5
    assert float(rotation_angle_deg(R_ref, R_a)) < 4.0
    # two peaks, 60/40: the two first modes are the two, each a real rotation near its peak with about its
    # mass, in the order of their peak cells' probabilities (which the grid's offsets decide, not the masses)
    theta_b = cell_angles(q, R_b, torch.tensor([0]), [torch.eye(3, dtype=torch.float64)[None]])
    p = 0.6 * torch.softmax(logits, 1) + 0.4 * torch.softmax((-0.5 * (theta_b / math.radians(6)) ** 2).float(), 1)
    modes, mass = top_modes(p.log(), q.float(), nb, k=3, radius_rad=math.radians(28))
    R_modes = quaternion_to_rotmat(modes[0].double())
    a_first = float(rotation_angle_deg(R_modes[0], R_a[0])) < 5.0
    R_first, R_second = (R_a, R_b) if a_first else (R_b, R_a)
    assert float(rotation_angle_deg(R_modes[0], R_first[0])) < 5.0
    assert float(rotation_angle_deg(R_modes[1], R_second[0])) < 5.0
    m_a, m_b = (mass[0, 0], mass[0, 1]) if a_first else (mass[0, 1], mass[0, 0])
    assert abs(float(m_a) - 0.6) < 0.05 and abs(float(m_b) - 0.4) < 0.05 and float(mass[0, 2]) < 0.05
    assert torch.equal(modes[:, 0], refine_argmax(p.log(), q.float(), nb))  # the first mode: the head's rotation


@pytest.mark.parametrize("kind", ["regress", "grid", "hypotheses"])
def test_every_head_kind_gives_rotations_and_one_ranking_of_hypotheses(kind):
    """Issue 29, classes 1 and 2: K hypotheses are the first K of one ranking (K = 3 is a prefix of K = the
    head's maximum), the first is the head's own rotation to the bit, every one is distinct, and no head gives
    more than it has (regress 1, hypotheses its K, grid its guaranteed modes)."""
    torch.manual_seed(0)
    heads = PoseHeads(HeadsConfig(latent_dim=8, num_labels=2, rotation_head=kind, rotation_cells=512,
                                  rotation_hypotheses=4, rotation_hidden=(16,), translation_hidden=(8,)))
    mu, y = torch.randn(5, 8), torch.nn.functional.one_hot(torch.tensor([0, 1, 0, 1, 1]), 2).float()
    out = heads.predict(mu, torch.randn(5, 4), y)
    R = rot6d_to_rotmat(out["r6"].double())
    assert R.shape == (5, 3, 3) and torch.allclose(torch.linalg.det(R), torch.ones(5, dtype=R.dtype), atol=1e-5)
    top = heads.rotation.max_hypotheses
    assert top == {"regress": 1, "hypotheses": 4, "grid": 13}[kind]  # 512 cells: 13 modes in every row
    raw = heads.rotation(mu, y).detach()
    R_all, p_all = heads.rotation.hypotheses(raw, top)
    assert R_all.shape == (5, top, 3, 3) and p_all.shape == (5, top)
    assert torch.equal(R_all[:, 0], R)  # the first hypothesis is the pose
    assert bool((p_all > 0).all()) and bool((p_all.sum(1) <= 1 + 1e-5).all())
    if top > 1:  # distinct rotations: no copy of another at probability 0
        gaps = rotation_angle_deg(R_all[:, :, None], R_all[:, None])
        assert float((gaps + 1e3 * torch.eye(top)).amin()) > 1.0
    for k in range(1, top + 1):  # any K is a prefix of the ranking
        R_k, p_k = heads.rotation.hypotheses(raw, k)
        assert torch.equal(R_k, R_all[:, :k]) and torch.equal(p_k, p_all[:, :k])
    if kind == "hypotheses":  # by confidence
        assert bool((p_all[:, :-1] >= p_all[:, 1:]).all())
    with pytest.raises(ValueError, match=f"1 to {top}"):
        heads.rotation.hypotheses(raw, top + 1)


def test_grid_modes_come_by_peak_probability_each_with_its_mass():
    """Issue 29, class 1: a broad peak of more mass below a sharp one comes second, with its mass; the greedy
    order does not depend on K, and every row of any logits has guaranteed_modes distinct modes."""
    from cvampose.models.rotation_grid import guaranteed_modes

    q = super_fibonacci_quaternions(1024)
    nb = grid_neighbours(q, 12)
    R_a = torch.as_tensor(Rotation.random(1, random_state=3).as_matrix())
    R_b = R_a @ torch.as_tensor(Rotation.from_euler("y", 120, degrees=True).as_matrix())
    eye = [torch.eye(3, dtype=torch.float64)[None]]
    sharp = torch.softmax(-0.5 * (cell_angles(q, R_a, torch.tensor([0]), eye) / math.radians(4)) ** 2, 1)
    broad = torch.softmax(-0.5 * (cell_angles(q, R_b, torch.tensor([0]), eye) / math.radians(25)) ** 2, 1)
    p = (0.3 * sharp + 0.7 * broad).float()
    modes, mass = top_modes(p.log(), q.float(), nb, k=2, radius_rad=math.radians(60))
    R_modes = quaternion_to_rotmat(modes[0].double())
    assert float(rotation_angle_deg(R_modes[0], R_a[0])) < 8.0 and float(mass[0, 0]) < float(mass[0, 1])
    n_modes = guaranteed_modes(q.float(), math.radians(60))
    logits = torch.randn(64, 1024) * 20  # sharp, random: the pool must not run dry (no probability underflow)
    modes, mass = top_modes(logits, q.float(), nb, k=n_modes, radius_rad=math.radians(60))
    assert bool((mass > 0).all())
    small, small_mass = top_modes(logits, q.float(), nb, k=3, radius_rad=math.radians(60))
    assert torch.equal(small, modes[:, :3]) and torch.equal(small_mass, mass[:, :3])


@pytest.mark.parametrize("kind", ["grid", "hypotheses"])
def test_picking_heads_learn_every_look_alike_of_an_ambiguity(kind):
    """Codes that cannot tell three rotations apart (86..158 deg from each other): the head's choice is one
    of the three, and its three hypotheses are the three, each about a third likely."""
    torch.manual_seed(0)
    n = 384
    R0 = torch.as_tensor(Rotation.random(4, random_state=5).as_matrix()).float()
    turns = torch.as_tensor(Rotation.random(3, random_state=0).as_matrix()).float()
    which = torch.arange(n) % 4
    pick = (torch.arange(n) // 4) % 3  # each code: a third of its crops at each rotation
    batch = {"mu": torch.nn.functional.one_hot(which, 4).float(), "y": torch.ones(n, 1), "R": R0[which] @ turns[pick]}
    heads = PoseHeads(HeadsConfig(latent_dim=4, num_labels=1, rotation_head=kind, rotation_cells=1024,
                                  rotation_hypotheses=3, rotation_hidden=(64,), translation_hidden=(4,)))
    loss_fn = rotation_loss_fn(heads.rotation, [torch.eye(3)[None]], False, 8.0)
    opt = torch.optim.Adam(heads.rotation.parameters(), lr=1e-2)
    for _ in range(300):
        opt.zero_grad()
        loss_fn(heads.rotation, batch)["loss"].backward()
        opt.step()
    with torch.no_grad():
        raw = heads.rotation(batch["mu"][:4], batch["y"][:4])
        R = rot6d_to_rotmat(heads.rotation.r6(raw))
        R_k, prob = heads.rotation.hypotheses(raw, 3)
    look_alikes = R0[:, None] @ turns[None]  # (4 codes, 3, 3, 3)
    to_each = rotation_angle_deg(R[:, None], look_alikes)  # (4, 3)
    assert float(to_each.amin(dim=1).max()) < 8.0
    hyp_to_each = rotation_angle_deg(R_k[:, :, None].float(), look_alikes[:, None])  # (4, K, 3)
    assert float(hyp_to_each.amin(dim=1).max()) < 8.0  # every look-alike is one of the hypotheses
    assert float((prob - 1 / 3).abs().max()) < 0.12


def _geometry(rng, symmetric: bool) -> ObjectGeometry:
    pts = rng.uniform(-40, 40, (300, 3)) * np.array([1.0, 0.7, 0.5])
    R_s = [np.eye(3)] + ([Rotation.from_euler("z", 180, degrees=True).as_matrix()] if symmetric else [])
    diameter = float(np.linalg.norm(pts[:, None] - pts[None], axis=-1).max())
    return ObjectGeometry(torch.as_tensor(pts), torch.as_tensor(np.stack(R_s)), torch.zeros(len(R_s), 3), diameter)


def test_val_score_errors_match_the_reference_mssd_mspd():
    rng = np.random.default_rng(0)
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
    for symmetric in (False, True):
        g = _geometry(rng, symmetric)
        n = 20
        R_g = Rotation.random(n, random_state=7).as_matrix()
        R_e = R_g @ Rotation.from_rotvec(rng.normal(0, 0.2, (n, 3))).as_matrix()
        t_g = np.stack([rng.uniform(-80, 80, n), rng.uniform(-80, 80, n), rng.uniform(600, 1200, n)], 1)
        t_e = t_g + rng.normal(0, 15, (n, 3))
        Ks = np.tile(K, (n, 1, 1))
        d_mssd, d_mspd = mssd_mspd(R_e, t_e, R_g, t_g, Ks, g)
        for i in range(n):
            ref_s = pe.mssd(R_e[i], t_e[i], R_g[i], t_g[i], g.pts.numpy(), g.R_syms.numpy(), g.t_syms.numpy())
            ref_p = pe.mspd(R_e[i], t_e[i], R_g[i], t_g[i], K, g.pts.numpy(), g.R_syms.numpy(), g.t_syms.numpy())
            assert d_mssd[i] == pytest.approx(ref_s, rel=1e-5)  # float32
            assert d_mspd[i] == pytest.approx(ref_p, rel=1e-5)


def test_val_score_pruned_search_over_many_symmetries_is_exact():
    """A continuous symmetry discretised in 90 steps: the bounds prune most symmetries, the errors stay the
    reference's (a pruned symmetry that held the minimum would give a larger error here)."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-40, 40, (700, 3)) * np.array([1.0, 1.0, 1.8])
    R_s = Rotation.from_euler("z", np.arange(90)[:, None] * 4.0, degrees=True).as_matrix()
    diameter = float(np.linalg.norm(pts[:, None] - pts[None], axis=-1).max())
    g = ObjectGeometry(torch.as_tensor(pts), torch.as_tensor(R_s), torch.zeros(len(R_s), 3), diameter)
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
    n = 24
    R_g = Rotation.random(n, random_state=11).as_matrix()
    R_e = R_g @ Rotation.from_rotvec(rng.normal(0, 0.8, (n, 3))).as_matrix()
    t_g = np.stack([rng.uniform(-80, 80, n), rng.uniform(-80, 80, n), rng.uniform(600, 1200, n)], 1)
    t_e = t_g + rng.normal(0, 20, (n, 3))
    d_mssd, d_mspd = mssd_mspd(R_e, t_e, R_g, t_g, np.tile(K, (n, 1, 1)), g)
    for i in range(n):
        ref_s = pe.mssd(R_e[i], t_e[i], R_g[i], t_g[i], pts, R_s, np.zeros((len(R_s), 3)))
        ref_p = pe.mspd(R_e[i], t_e[i], R_g[i], t_g[i], K, pts, R_s, np.zeros((len(R_s), 3)))
        assert d_mssd[i] == pytest.approx(ref_s, rel=1e-5)
        assert d_mspd[i] == pytest.approx(ref_p, rel=1e-5)


def test_val_score_is_one_at_the_gt_zero_far_off_and_symmetry_aware():
    rng = np.random.default_rng(1)
    g = _geometry(rng, symmetric=True)
    K = np.tile(np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]), (4, 1, 1))
    R = Rotation.random(4, random_state=8).as_matrix()
    t = np.tile([0.0, 0.0, 800.0], (4, 1))
    obj = np.ones(4, np.int64)
    assert pose_ar(R, t, R, t, K, obj, {1: g}, 640)["AR_MSSD"] == 1.0
    flipped = R @ Rotation.from_euler("z", 180, degrees=True).as_matrix()
    score = pose_ar(flipped, t, R, t, K, obj, {1: g}, 640)
    assert score["AR_MSSD"] == pytest.approx(1.0) and score["AR_MSPD"] == pytest.approx(1.0)
    far = t + np.array([0, 0, 2 * g.diameter])  # MSSD infinite (the BOP script's shortcut)
    assert pose_ar(R, far, R, t, K, obj, {1: g}, 640)["AR_MSSD"] == 0.0
    nan = np.full_like(R, np.nan)  # a miss counts as wrong
    assert pose_ar(nan, t, R, t, K, obj, {1: g}, 640)["AR_MSPD"] == 0.0


@pytest.mark.parametrize("kind", ["regress", "grid", "hypotheses"])
def test_predictor_gives_ranked_hypotheses_beside_the_one_pose(kind, tmp_path):
    from cvampose.errors import CvamInputError
    from cvampose.inference.hypotheses import hypotheses_path, read_hypotheses, write_hypotheses
    from cvampose.inference.predict import Predictor
    from cvampose.models.coding import HeadCoding
    from cvampose.models.cvae import build_cvae

    torch.manual_seed(0)
    heads = PoseHeads(HeadsConfig(latent_dim=8, num_labels=2, rotation_head=kind, rotation_cells=512,
                                  rotation_hypotheses=4, rotation_hidden=(16,), translation_hidden=(8,)))
    coding = HeadCoding(mode="paper", rotation="allocentric")
    pred = Predictor(build_cvae("smoke", 2), heads, coding, [1, 5], crop_size=16, border="pad", device="cpu")
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    rgb = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    dets = [{"obj_id": 5, "bbox": [10, 20, 30, 40], "score": 0.7}, {"obj_id": 1, "bbox": [90, 20, 20, 20], "score": 0.9}]
    plain = pred.predict(rgb, dets, K)
    k = min(3, pred.max_hypotheses())
    out = pred.predict(rgb, dets, K, hypotheses=np.int64(k))  # numpy integers are integers (class 10)
    most = pred.predict(rgb, dets, K, hypotheses=pred.max_hypotheses())
    for one, many, every in zip(plain, out, most):
        assert np.array_equal(one["R"], many["R"]) and np.array_equal(one["t"], many["t"])  # the pose is unchanged
        hyps = many["hypotheses"]
        probs = [h["probability"] for h in hyps]
        assert len(hyps) == k and sum(probs) <= 1 + 1e-6 and all(0 < p <= 1 for p in probs)
        if kind == "hypotheses":
            assert probs == sorted(probs, reverse=True)
        for h in hyps:
            assert np.allclose(h["R"].T @ h["R"], np.eye(3), atol=1e-6) and np.array_equal(h["t"], many["t"])
        assert np.array_equal(hyps[0]["R"], many["R"])  # the first hypothesis is the pose, for every head
        for a, b in zip(hyps, every["hypotheses"]):  # K is a prefix of the largest K
            assert np.array_equal(a["R"], b["R"]) and a["probability"] == b["probability"]
    for bad in (-1, pred.max_hypotheses() + 1, "3", 3.0, True):
        with pytest.raises(CvamInputError, match="hypotheses"):
            pred.predict(rgb, dets, K, hypotheses=bad)

    from cvampose.bop.records import PoseEstimate
    from cvampose.fileio import read_json

    est = [PoseEstimate(scene_id=2, im_id=3, obj_id=o["obj_id"], score=o["score"], R_m2c=o["R"], t_m2c=o["t"],
                        time=0.1) for o in out]
    path = hypotheses_path(tmp_path / "cvam_synlmo-test.csv")
    assert path.name == "cvam_synlmo-test_hypotheses.json"
    write_hypotheses(path, est, [o["hypotheses"] for o in out])
    saved = read_json(path)["estimates"]
    assert [r["obj_id"] for r in saved] == [5, 1] and len(saved[0]["hypotheses"]) == k
    assert np.allclose(np.reshape(saved[1]["hypotheses"][k - 1]["R"], (3, 3)), out[1]["hypotheses"][k - 1]["R"])
    back = read_hypotheses(path, est)
    assert np.array_equal(back[(2, 3, 1, 0.9)][k - 1]["R"], out[1]["hypotheses"][k - 1]["R"])


def test_sparse_soft_labels_give_the_dense_cross_entropy():
    from cvampose.models.rotation_grid import soft_label_cross_entropy, sparse_soft_labels

    q = super_fibonacci_quaternions(2048)
    R = torch.as_tensor(Rotation.random(6, random_state=4).as_matrix())
    flip = torch.as_tensor(Rotation.from_euler("z", 180, degrees=True).as_matrix())
    syms = [torch.eye(3, dtype=torch.float64)[None], torch.stack((torch.eye(3, dtype=torch.float64), flip))]
    label = torch.tensor([0, 1, 0, 1, 1, 0])
    logits = torch.randn(6, 2048, dtype=torch.float64)
    dense = -(soft_labels(q, R, label, syms, math.radians(10)) * torch.log_softmax(logits, 1)).sum(1)
    cells, p = sparse_soft_labels(q, R, label, syms, math.radians(10), k=256)
    assert torch.allclose(soft_label_cross_entropy(logits, cells, p), dense, rtol=1e-3)


def test_predict_writes_hypotheses_beside_the_csv_and_vis_draws_them(quick_demo, tmp_path, capsys):
    from cvampose import cli
    from cvampose.bop.results import read_results_csv
    from cvampose.fileio import read_json

    demo, _ = quick_demo
    data, run = demo / "synlmo", demo / "run"
    dets = data / "detections" / "synth-detector_test.json"
    csv = tmp_path / "cvam_synlmo-test.csv"
    assert cli.main(["predict", str(run), str(data), "--detections", str(dets), "--out", str(csv),
                     "--hypotheses", "3", "--quiet"]) == 0
    rows = read_results_csv(csv)
    saved = read_json(tmp_path / "cvam_synlmo-test_hypotheses.json")["estimates"]
    assert len(saved) == len(rows) > 0
    assert all(len(r["hypotheses"]) == 3 for r in saved)
    assert [(r["scene_id"], r["im_id"], r["obj_id"]) for r in saved] == [(e.scene_id, e.im_id, e.obj_id) for e in rows]
    capsys.readouterr()
    assert cli.main(["vis", str(data), str(csv), "--out", str(tmp_path / "vis"), "--n", "1", "--quiet",
                     "--hypotheses", str(tmp_path / "cvam_synlmo-test_hypotheses.json")]) == 0
    assert " p " in (tmp_path / "vis" / "index.html").read_text()
    assert cli.main(["predict", str(run), str(data), "--detections", str(dets), "--out", str(tmp_path / "l.csv"),
                     "--method", "lut", "--hypotheses", "2", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "hypotheses" in err[0]


def test_train_heads_scores_both_rotation_decoders_on_val_and_predict_uses_the_chosen_one(quick_demo, tmp_path, capsys):
    """The quick demo's grid heads (recipe decoder auto) record the val score of the head's own rotation and of
    the re-ranked LUT candidates and keep the higher; heads trained with --rotation-decoder rerank predict the
    re-ranked rotations (the same as cvampose.inference.rerank on the same codes), which the ONNX backend refuses."""
    from cvampose import cli
    from cvampose.bop.results import read_results_csv
    from cvampose.fileio import read_json
    from cvampose.inference.predict import Predictor
    from cvampose.inference.rerank import rerank_rotations

    demo, _ = quick_demo
    data, run = demo / "synlmo", demo / "run"
    score = read_json(run / "heads" / "config.json")["val_score"]
    decoders = score["decoders"]
    best = max(("head", "rerank"), key=lambda d: (decoders[d]["AR_MSSD_MSPD"], d == "head"))
    assert score["rotation_decoder"] == read_json(run / "heads" / "config.json")["rotation_decoder"] == best
    assert score["cvam"] == decoders[best]
    report = (run / "report" / "report.md").read_text()
    assert f"rotation decoder: `{best}`" in report and "| CVAM-Pose, rotation decoder `rerank` |" in report

    name = f"h_rerank_{tmp_path.name}"[:40]  # the shared run gains a heads folder of this test's own
    assert cli.main(["train", "heads", str(run), "--recipe", "quick", "--heads", name, "--epochs", "5",
                     "--rotation-decoder", "rerank", "--quiet"]) == 0
    assert read_json(run / name / "config.json")["rotation_decoder"] == "rerank"
    pred = Predictor.from_run(run, device="cpu", heads=name)
    assert pred.rerank_lut is not None
    rng = np.random.default_rng(0)
    mu = torch.as_tensor(rng.normal(size=(6, pred.heads.config.latent_dim)), dtype=torch.float32)
    labels = np.arange(6) % len(pred.objects)
    obj = np.asarray(pred.objects)[labels]
    boxes = np.concatenate([rng.uniform(100, 400, (6, 2)), np.full((6, 2), 80.0)], 1)
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
    with torch.inference_mode():  # as predict() runs it
        R, _ = pred._poses_from_codes(mu, labels, obj, boxes, K, (640, 480))
        logits = pred.heads.rotation(mu, pred._labels_onehot(labels))
    assert np.allclose(R, rerank_rotations(logits, pred.heads.rotation.grid_quats, pred.rerank_lut, pred.coding, mu,
                                           obj, boxes, K))
    dets = data / "detections" / "synth-detector_test.json"
    csv = tmp_path / "r.csv"
    assert cli.main(["predict", str(run), str(data), "--detections", str(dets), "--out", str(csv), "--heads", name,
                     "--quiet"]) == 0
    assert len(read_results_csv(csv)) > 0
    capsys.readouterr()
    assert cli.main(["predict", str(run), str(data), "--detections", str(dets), "--out", str(tmp_path / "h.csv"),
                     "--heads", name, "--hypotheses", "2", "--quiet", "--no-refine"]) == 0  # the note: why the first differs
    notes = [ln for ln in capsys.readouterr().err.splitlines() if "note:" in ln]
    assert len(notes) == 1 and "re-ranked pose" in notes[0] and "first hypothesis" in notes[0], notes
    assert cli.main(["predict", str(run), str(data), "--detections", str(dets), "--out", str(tmp_path / "o.csv"),
                     "--heads", name, "--backend", "onnx", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rotation_decoder" in err[0] and "torch backend" in err[0], err
    assert not (tmp_path / "o.csv").exists()
    pytest.importorskip("onnx")
    assert cli.main(["export", str(run), "--out", str(tmp_path / "r.onnx"), "--heads", name]) == 0
    notes = capsys.readouterr().err.strip().splitlines()
    assert len(notes) == 1 and "note:" in notes[0] and "rotation_decoder: rerank" in notes[0], notes
