"""Rotation maths, the ELBO loss, the pose heads and the head coding."""

import json
import math

import numpy as np
import pytest
import torch

from cvampose.models.coding import HeadCoding
from cvampose.models.heads import HeadsConfig, PoseHeads
from cvampose.models.losses import elbo_loss
from cvampose.models.rotation import rot6d_to_rotmat, rotmat_to_rot6d


def _random_rotations(n, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    R = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1).view(n, 3, 3)
    return R.to(dtype)


# --- rotation --------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rot6d_round_trip_and_validity(dtype):
    R = _random_rotations(200, dtype)
    r6 = rotmat_to_rot6d(R)
    assert r6.shape == (200, 6) and r6.dtype == dtype
    assert torch.equal(r6[:, :3], R[:, :, 0]) and torch.equal(r6[:, 3:], R[:, :, 1])
    assert (rot6d_to_rotmat(r6) - R).abs().max() < 1e-6
    g = torch.Generator().manual_seed(1)
    Rr = rot6d_to_rotmat(torch.randn(5, 7, 6, generator=g).to(dtype))
    assert Rr.shape == (5, 7, 3, 3)
    eye = torch.eye(3, dtype=dtype).expand(5, 7, 3, 3)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert (Rr.transpose(-1, -2) @ Rr - eye).abs().max() < tol
    assert (torch.linalg.det(Rr) - 1).abs().max() < tol


def test_rot6d_on_each_device_and_dtype(device, dtype):
    """Gram-Schmidt keeps the device and dtype and gives rotations to the dtype's precision."""
    g = torch.Generator().manual_seed(3)
    r6 = torch.randn(64, 6, generator=g)
    R = rot6d_to_rotmat(r6.to(device, dtype))
    assert R.device.type == device.type and R.dtype == dtype and R.shape == (64, 3, 3)
    tol = 1e-5 if dtype == torch.float32 else 3e-2  # bfloat16 keeps 8 bits of mantissa
    R64 = R.double()
    assert (R64.transpose(-1, -2) @ R64 - torch.eye(3, dtype=torch.float64, device=device)).abs().max() < 2 * tol
    assert (R64.cpu() - rot6d_to_rotmat(r6.double())).abs().max() < 2 * tol
    assert (rotmat_to_rot6d(R) - torch.cat([R[..., 0], R[..., 1]], -1)).abs().max() == 0


def test_heads_on_each_device_and_dtype(device, dtype):
    torch.manual_seed(0)
    heads = PoseHeads(HeadsConfig(latent_dim=16, num_labels=3))
    mu, feat = torch.randn(5, 16), torch.randn(5, 4)
    y = torch.nn.functional.one_hot(torch.tensor([0, 1, 2, 1, 0]), 3).float()
    ref = heads.predict(mu, feat, y)
    heads = heads.to(device, dtype)
    out = heads.predict(mu.to(device, dtype), feat.to(device, dtype), y.to(device, dtype))
    tol = 1e-5 if dtype == torch.float32 else 5e-2
    for k in ref:
        assert out[k].dtype == dtype and out[k].device.type == device.type
        assert torch.allclose(out[k].float().cpu(), ref[k], atol=tol, rtol=tol), k


def test_rot6d_gram_schmidt_by_hand_and_numpy():
    # a1 along x (scaled), a2 with an x component to remove: result is the identity
    r6 = torch.tensor([[2.0, 0, 0, 5.0, 3.0, 0]])
    assert torch.allclose(rot6d_to_rotmat(r6)[0], torch.eye(3))
    R = _random_rotations(3, torch.float64).numpy()
    out = rot6d_to_rotmat(rotmat_to_rot6d(R))
    assert isinstance(out, np.ndarray) and np.abs(out - R).max() < 1e-12


def test_rot6d_gradient_finite():
    r6 = torch.randn(16, 6, dtype=torch.float64, requires_grad=True)
    R = rot6d_to_rotmat(r6)
    (R - _random_rotations(16, torch.float64)).abs().sum().backward()
    assert torch.isfinite(r6.grad).all() and r6.grad.abs().sum() > 0


# --- loss ------------------------------------------------------------------------------------------
def test_elbo_hand_checked_and_bootstrap_picks_largest_pixels():
    target = torch.zeros(2, 3, 2, 2)
    recon = torch.zeros(2, 3, 2, 2)
    # image 0: per-pixel channel-summed errors 0.01+0.04 (px 0), 0.25 (px 1), 0.09 (px 3), px 2 = 0
    recon[0, 0, 0, 0], recon[0, 1, 0, 0] = 0.1, 0.2
    recon[0, 2, 0, 1] = 0.5
    recon[0, 0, 1, 1] = 0.3
    # image 1: one pixel with error 1 in every channel
    recon[1, :, 1, 0] = 1.0
    mu = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    logvar = torch.tensor([[0.0, math.log(2.0)], [0.0, 0.0]])
    kl0 = -0.5 * ((1 + 0 - 1 - 1) + (1 + math.log(2) - 0 - 2))
    kl1 = -0.5 * ((1 + 0 - 0 - 1) + (1 + 0 - 4 - 1))
    plain = elbo_loss(recon, target, mu, logvar, alpha=0.1, bootstrap=None)
    rec0, rec1 = 0.05 + 0.25 + 0.09, 3.0
    assert plain["recon"].item() == pytest.approx((rec0 + rec1) / 2, rel=1e-6)
    assert plain["kl"].item() == pytest.approx((kl0 + kl1) / 2, rel=1e-6)
    assert plain["loss"].item() == pytest.approx((rec0 + rec1) / 2 + 0.1 * (kl0 + kl1) / 2, rel=1e-6)
    # bootstrap 0.25 of 4 pixels → the single largest pixel: 0.25 and 3.0
    boot = elbo_loss(recon, target, mu, logvar, alpha=0.1, bootstrap=0.25)
    assert boot["recon"].item() == pytest.approx((0.25 + 3.0) / 2, rel=1e-6)
    # bootstrap 0.3 → ceil(1.2) = 2 pixels: 0.25 + 0.09 (not 0.05: channels are summed per pixel)
    boot2 = elbo_loss(recon, target, mu, logvar, alpha=0.0, bootstrap=0.3)
    assert boot2["recon"].item() == pytest.approx((0.34 + 3.0) / 2, rel=1e-6)
    assert boot2["loss"].item() == pytest.approx(boot2["recon"].item())


def test_elbo_bf16_inputs_give_float32():
    r = torch.rand(2, 3, 4, 4).bfloat16()
    out = elbo_loss(r, torch.rand(2, 3, 4, 4), torch.zeros(2, 3).bfloat16(), torch.zeros(2, 3).bfloat16())
    assert out["loss"].dtype == torch.float32 and out["kl"].item() == 0.0


# --- heads -----------------------------------------------------------------------------------------
def test_heads_shapes_and_label_dependence():
    torch.manual_seed(0)
    cfg = HeadsConfig(latent_dim=16, num_labels=3)
    heads = PoseHeads(cfg)
    mu, feat = torch.randn(5, 16), torch.randn(5, 4)
    ya = torch.nn.functional.one_hot(torch.zeros(5, dtype=torch.long), 3).float()
    yb = torch.nn.functional.one_hot(torch.full((5,), 2), 3).float()
    out = heads.predict(mu, feat, ya)
    assert out["r6"].shape == (5, 6) and out["centre"].shape == (5, 2) and out["dist"].shape == (5, 1)
    assert torch.equal(out["dist"], heads.distance(mu, feat[:, 2:], ya))
    outb = heads.predict(mu, feat, yb)
    for k in out:
        assert not torch.allclose(out[k], outb[k]), k
    # every layer sees the conditioning: first layer input = 16 + L (+ features), the others width + cond
    assert [lin.in_features for lin in heads.rotation.layers] == [19, 131, 67, 35]
    assert heads.rotation.out.in_features == 19
    assert [lin.in_features for lin in heads.centre.layers] == [23, 135, 71, 39, 23, 15]
    assert heads.distance.out.in_features == 4 + 2 + 3
    # the output depends on the bbox features too
    assert not torch.allclose(heads.centre(mu, feat, ya), heads.centre(mu, feat + 1, ya))


def test_heads_without_labels_ignore_y():
    torch.manual_seed(0)
    heads = PoseHeads(HeadsConfig(latent_dim=8, num_labels=4, use_labels=False))
    mu, feat = torch.randn(3, 8), torch.randn(3, 4)
    ya, yb = torch.eye(4)[[0, 1, 2]], torch.eye(4)[[3, 3, 3]]
    a, b = heads.predict(mu, feat, ya), heads.predict(mu, feat, yb)
    for k in a:
        assert torch.equal(a[k], b[k])
    assert heads.rotation.layers[0].in_features == 8
    labelled = PoseHeads(HeadsConfig(latent_dim=8, num_labels=4))
    n = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert n(labelled) > n(heads)
    json.dumps(heads.config.to_dict())
    assert PoseHeads(heads.config.to_dict()).config == heads.config


# --- coding ----------------------------------------------------------------------------------------
def _scene(n=50, seed=0):
    rng = np.random.default_rng(seed)
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
    Ks = np.repeat(K[None], n, 0)
    Ks[:, 0, 0] += rng.uniform(-50, 50, n)
    t = np.stack([rng.uniform(-200, 200, n), rng.uniform(-150, 150, n), rng.uniform(500, 1500, n)], 1)
    c = np.stack([Ks[:, 0, 0] * t[:, 0] / t[:, 2] + Ks[:, 0, 2], Ks[:, 1, 1] * t[:, 1] / t[:, 2] + Ks[:, 1, 2]], 1)
    wh = rng.uniform(30, 150, (n, 2))
    bbox = np.concatenate([c - wh / 2 + rng.normal(0, 5, (n, 2)), wh], 1)
    return bbox, Ks, c, t


@pytest.mark.parametrize("mode", ["normalized", "paper"])
@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_coding_round_trip(mode, backend):
    bbox, K, c, t = _scene()
    coding = HeadCoding(mode=mode).fit(bbox, K, c, t)
    assert coding.is_fitted
    coding = HeadCoding.from_dict(json.loads(json.dumps(coding.to_dict())))
    if backend == "torch":
        bbox, K, c, t = (torch.from_numpy(a) for a in (bbox, K, c, t))
    ct, dt = coding.encode_targets(bbox, K, c, t)
    assert ct.shape == (50, 2) and dt.shape == (50, 1)
    # standardised on the data it was fitted on
    assert np.allclose(np.asarray(ct).mean(0), 0, atol=1e-9) and np.allclose(np.asarray(ct).std(0), 1)
    c2, t2 = coding.decode_outputs(bbox, K, ct, dt)
    assert type(c2) is type(bbox)
    assert np.abs(np.asarray(c2) - np.asarray(c)).max() < 1e-6
    assert np.abs(np.asarray(t2) - np.asarray(t)).max() < 1e-6
    cf, df = coding.encode_inputs(bbox, K)
    assert cf.shape == (50, 4) and np.array_equal(np.asarray(df), np.asarray(cf)[:, 2:])


def test_coding_hand_values():
    K = np.array([[500.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    bbox = np.array([[300.0, 200.0, 40.0, 80.0]])  # centre (320, 240), s = 80
    c, t = np.array([[330.0, 250.0]]), np.array([[20.0, 25.0, 900.0]])
    norm = HeadCoding()  # not fitted: identity standardisation
    f, d = norm.encode_inputs(bbox, K)
    assert np.allclose(f, [[0.0, 0.0, 40 / 500, 80 / 400]]) and np.allclose(d, [[40 / 500, 80 / 400]])
    ct, dt = norm.encode_targets(bbox, K, c, t)
    assert np.allclose(ct, [[10 / 80, 10 / 80]]) and np.allclose(dt, [[900 * 80 / 450]])
    paper = HeadCoding(mode="paper")
    f, d = paper.encode_inputs(bbox, K)
    assert np.allclose(f, bbox) and np.allclose(d, [[40, 80]])
    ct, dt = paper.encode_targets(bbox, K, c, t)
    assert np.allclose(ct, c) and np.allclose(dt, [[900]])
    # T_x = (c_x − c_x⁰) T_z / f_x
    _, t2 = paper.decode_outputs(bbox, K, np.array([[370.0, 240.0]]), np.array([[1000.0]]))
    assert np.allclose(t2, [[100.0, 0.0, 1000.0]])


def test_normalized_features_are_camera_independent():
    bbox, K, c, t = _scene(20)
    coding = HeadCoding().fit(bbox, K, c, t)
    # the same physical box seen by a camera with twice the resolution and a shifted principal point
    a, shift = 2.0, np.array([17.0, -9.0])
    K2 = K.copy()
    K2[:, :2, :] *= a
    K2[:, :2, 2] += shift
    bbox2 = bbox.copy()
    bbox2[:, :2] = bbox[:, :2] * a + shift
    bbox2[:, 2:] *= a
    c2 = c * a + shift
    f1, d1 = coding.encode_inputs(bbox, K)
    f2, d2 = coding.encode_inputs(bbox2, K2)
    assert np.abs(f1 - f2).max() < 1e-9 and np.abs(d1 - d2).max() < 1e-9
    t1 = coding.encode_targets(bbox, K, c, t)
    t2 = coding.encode_targets(bbox2, K2, c2, t)
    assert all(np.abs(u - v).max() < 1e-9 for u, v in zip(t1, t2))
    # paper mode is not: raw pixels change
    p = HeadCoding(mode="paper")
    assert np.abs(p.encode_inputs(bbox, K)[0] - p.encode_inputs(bbox2, K2)[0]).max() > 1


def test_coding_rejects_bad_input():
    with pytest.raises(ValueError, match="mode"):
        HeadCoding(mode="pixels")
    with pytest.raises(ValueError, match="bbox_xywh"):
        HeadCoding().encode_inputs(np.zeros((3, 3)), np.eye(3))
    with pytest.raises(ValueError, match="feat_std"):
        HeadCoding(feat_mean=[0] * 4, feat_std=[1, 1, 0, 1])
