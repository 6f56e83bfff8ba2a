"""LUT baseline: nearest code of the same object only, distance scaled by box and focal ratios."""

import json

import numpy as np
import pytest
import torch

from cvampose.baselines.lut import LutBaseline, lut_translation, nearest_same_object
from cvampose.errors import CvamInputError

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def test_nearest_never_picks_another_object():
    # code 0 (object 1) is identical to the query, but the query is object 5: the best object-5 code wins
    cb = torch.tensor([[1.0, 0, 0], [0.6, 0.8, 0], [0, 0, 1.0], [0.9, 0.1, 0]])
    cb_obj = torch.tensor([1, 5, 5, 1])
    q = torch.tensor([[1.0, 0, 0], [1.0, 0, 0], [0, 0, 3.0]])
    q_obj = torch.tensor([5, 1, 5])
    idx, sim = nearest_same_object(cb, cb_obj, q, q_obj)
    assert idx.tolist() == [1, 0, 2]
    assert sim[0].item() == pytest.approx(0.6)
    assert sim[2].item() == pytest.approx(1.0)  # cosine: scale-free


def test_nearest_chunks_agree_and_missing_object():
    g = torch.Generator().manual_seed(0)
    cb = torch.randn(300, 16, generator=g)
    cb_obj = torch.randint(0, 3, (300,), generator=g)
    q = torch.randn(50, 16, generator=g)
    q_obj = torch.randint(0, 4, (50,), generator=g)  # object 3 has no codes
    a, _ = nearest_same_object(cb, cb_obj, q, q_obj)
    b, _ = nearest_same_object(cb, cb_obj, q, q_obj, max_entries=7)
    assert torch.equal(a, b)
    assert (a[q_obj == 3] == -1).all()
    ok = q_obj != 3
    assert (cb_obj[a[ok]] == q_obj[ok]).all()
    # brute force
    cbn = torch.nn.functional.normalize(cb, dim=1)
    qn = torch.nn.functional.normalize(q, dim=1)
    for i in torch.nonzero(ok).flatten().tolist():
        s = qn[i] @ cbn.T
        s[cb_obj != q_obj[i]] = -2
        assert a[i].item() == int(s.argmax())


def test_translation_hand_checked():
    # train: t_z 1000 mm, box side 100 px, f 500; test: box side 50 px, f 1000 → t_z = 1000 * 2 * 2 = 4000
    t_train = np.array([[10.0, -20.0, 1000.0]])
    bb_train = np.array([[0, 0, 100, 80]])
    bb_test = np.array([[400, 100, 40, 50]])  # centre (420, 125)
    K_test = np.array([[1000.0, 0, 300], [0, 1000.0, 200], [0, 0, 1]])
    t = lut_translation(t_train, bb_train, K, bb_test, K_test)[0]
    assert t[2] == pytest.approx(4000.0)
    assert t[0] == pytest.approx((420 - 300) * 4000 / 1000)
    assert t[1] == pytest.approx((125 - 200) * 4000 / 1000)
    # the estimate projects to the box centre
    p = K_test @ t
    assert p[:2] / p[2] == pytest.approx([420, 125])


def test_estimate_pose_of_neighbour():
    R = np.stack([_rot_z(0.1), _rot_z(1.0), _rot_z(2.0)])
    lut = LutBaseline(
        codes=torch.tensor([[1.0, 0], [0, 1.0], [1.0, 0.05]]),
        obj_ids=np.array([1, 1, 2]),
        R=R,
        t=np.array([[0, 0, 500.0], [0, 0, 700.0], [0, 0, 900.0]]),
        bbox=np.array([[0, 0, 60, 60], [0, 0, 80, 40], [0, 0, 10, 10]], float),
        K=np.stack([K] * 3),
        allocentric=False,  # AAE's plain codebook rotation
    )
    Rs, ts, valid = lut.estimate(np.array([[0.1, 1.0], [1.0, 0.0], [1.0, 0.0]]), np.array([1, 2, 7]),
                                 np.array([[320 - 20, 240 - 10, 40, 20], [0, 0, 20, 20], [0, 0, 5, 5]], float), K)
    assert valid.tolist() == [True, True, False]
    assert np.allclose(Rs[0], R[1]) and np.allclose(Rs[1], R[2])
    assert ts[0] == pytest.approx([0, 0, 700 * 80 / 40])
    assert ts[1][2] == pytest.approx(900 * 10 / 20)
    assert np.isnan(ts[2]).all()


def test_allocentric_lut_carries_the_rotation_along_the_viewing_rays():
    from cvampose.models.view_ray import view_ray_rotation

    R = np.stack([_rot_z(0.3) @ _rot_x(0.4)])
    centred = np.array([[K[0, 2] - 30, K[1, 2] - 30, 60, 60]])  # the training crop looked along the axis
    lut = LutBaseline(codes=torch.tensor([[1.0, 0.0]]), obj_ids=np.array([1]), R=R,
                      t=np.array([[0, 0, 500.0]]), bbox=centred, K=K[None])
    off = np.array([[20.0, 30.0, 60, 60]])
    Rs, _, _ = lut.estimate(np.array([[1.0, 0.0], [1.0, 0.0]]), np.array([1, 1]), np.concatenate([off, centred]), K)
    assert np.allclose(Rs[0], view_ray_rotation(K, off)[0] @ R[0])  # turned with the ray
    assert np.allclose(Rs[1], R[0])  # same ray: the neighbour's rotation as it is
    assert not np.allclose(Rs[0], R[0], atol=0.05)


def test_from_run(tmp_path):
    from safetensors.torch import save_file

    store = tmp_path / "store" / "train"
    store.mkdir(parents=True)
    n = 5
    np.savez(store / "meta.npz", obj_id=np.array([1, 1, 5, 5, 5], np.int32),
             R=np.stack([_rot_z(i) for i in range(n)]), t=np.tile([0, 0, 800.0], (n, 1)) * np.arange(1, 6)[:, None],
             bbox=np.tile([0, 0, 50, 50], (n, 1)).astype(np.float32), K=np.stack([K] * n))
    run = tmp_path / "run"
    (run / "latents").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"store": str(tmp_path / "store"), "objects": [1, 5]}))
    # latents cover rows 4, 0, 2 of the store
    save_file({"mu": torch.eye(3), "logvar": torch.zeros(3, 3), "index": torch.tensor([4, 0, 2])},
              str(run / "latents" / "train.safetensors"))
    lut = LutBaseline.from_run(run)
    assert lut.obj_ids.tolist() == [5, 1, 5]
    Rs, ts, valid = lut.estimate(np.array([[0.0, 0, 1.0]]), np.array([5]), np.array([[0, 0, 50, 50.0]]), K)
    assert np.allclose(Rs[0], _rot_z(2)) and ts[0][2] == pytest.approx(2400.0)
    (run / "latents" / "train.safetensors").unlink()
    with pytest.raises(CvamInputError):
        LutBaseline.from_run(run)
