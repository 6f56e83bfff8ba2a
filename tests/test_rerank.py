"""The rotation decoder `rerank` (cvampose.inference.rerank): the LUT's nearest training poses re-ranked by the grid head."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from cvampose.baselines.lut import LutBaseline, top_same_object
from cvampose.inference.rerank import rerank_rotations
from cvampose.models.coding import HeadCoding
from cvampose.models.rotation_grid import rotmat_to_quaternion, super_fibonacci_quaternions
from cvampose.models.view_ray import to_allocentric, to_camera

K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1.0]])
QUATS = super_fibonacci_quaternions(512)


def _codebook(n: int = 40, seed: int = 0) -> LutBaseline:
    """Random codes of objects 1 and 2 with random poses, boxes all over the image."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(50, 500, (n, 2))
    return LutBaseline(codes=torch.as_tensor(rng.normal(size=(n, 8)), dtype=torch.float32),
                       obj_ids=np.where(np.arange(n) < n // 2, 1, 2), R=Rotation.random(n, random_state=seed).as_matrix(),
                       t=np.tile([0.0, 0.0, 600.0], (n, 1)), bbox=np.concatenate([xy, np.full((n, 2), 60.0)], 1),
                       K=np.tile(K, (n, 1, 1)))


def _cell_of(R_frame: np.ndarray) -> torch.Tensor:
    q = rotmat_to_quaternion(torch.as_tensor(R_frame, dtype=torch.float32))
    return (q @ QUATS.float().T).abs().argmax(dim=1)


def test_top_same_object_is_sorted_by_similarity_and_padded_where_an_object_has_fewer():
    lut = _codebook()
    queries = torch.as_tensor(np.random.default_rng(1).normal(size=(5, 8)), dtype=torch.float32)
    obj = torch.tensor([1, 2, 1, 2, 9])
    idx, sim = top_same_object(lut.codes, torch.as_tensor(lut.obj_ids), queries, obj, 25)
    cos = torch.nn.functional.normalize(queries, dim=1) @ torch.nn.functional.normalize(lut.codes, dim=1).T
    for r in range(4):
        same = np.nonzero(lut.obj_ids == int(obj[r]))[0]
        want = same[np.argsort(-cos[r, same].numpy(), kind="stable")]
        assert idx[r, :20].tolist() == want.tolist()  # every code of that object, most similar first
        assert idx[r, 20:].tolist() == [-1] * 5 and torch.isinf(sim[r, 20:]).all()  # 20 codes, 25 asked
        assert torch.allclose(sim[r, :20], cos[r, torch.as_tensor(want)])
    assert idx[4].tolist() == [-1] * 25  # no code of object 9


@pytest.mark.parametrize("frame", ["allocentric", "camera"])
def test_one_candidate_is_the_lut_rotation(frame):
    """k = 1: whatever the grid says, the rotation is the LUT's (the nearest code's pose, carried along the
    viewing rays in the allocentric frame; AAE's plain codebook rotation in the camera frame)."""
    lut = _codebook()
    lut.allocentric = frame == "allocentric"
    rng = np.random.default_rng(2)
    mu = torch.as_tensor(rng.normal(size=(12, 8)), dtype=torch.float32)
    obj = np.where(np.arange(12) % 2 == 0, 1, 2)
    bbox = np.concatenate([rng.uniform(50, 500, (12, 2)), np.full((12, 2), 60.0)], 1)
    logits = torch.as_tensor(rng.normal(size=(12, len(QUATS))), dtype=torch.float32)
    R = rerank_rotations(logits, QUATS, lut, HeadCoding(rotation=frame), mu, obj, bbox, K, k=1)
    R_lut, _, _ = lut.estimate(mu, obj, bbox, K)
    assert np.allclose(R, R_lut, atol=1e-9)


def test_the_grid_picks_among_the_candidates_and_the_similarity_weighs_in():
    """With no weight on the similarity the candidate whose cell the grid favours wins (its pose carried to the
    test box's ray); with a large one the most similar code wins, as the LUT's; a missing object is NaN."""
    lut = _codebook()
    coding = HeadCoding(rotation="allocentric")
    rng = np.random.default_rng(3)
    mu = torch.as_tensor(rng.normal(size=(6, 8)), dtype=torch.float32)
    obj = np.array([1, 2, 1, 2, 1, 7])
    bbox = np.concatenate([rng.uniform(50, 500, (6, 2)), np.full((6, 2), 60.0)], 1)
    idx, _ = top_same_object(lut.codes, torch.as_tensor(lut.obj_ids), mu, torch.as_tensor(obj), 5)
    pick = np.array([4, 2, 1, 3, 0, 0])  # the favoured candidate's rank among the 5 nearest
    chosen = idx[torch.arange(6), torch.as_tensor(pick)].clamp_min(0).numpy()
    R_allo = to_allocentric(lut.R[chosen], lut.K[chosen], lut.bbox[chosen])
    logits = torch.zeros(6, len(QUATS))
    logits[torch.arange(6), _cell_of(R_allo)] = 50.0
    R = rerank_rotations(logits, QUATS, lut, coding, mu, obj, bbox, K, k=5, weight=0.0)
    assert np.allclose(R[:5], to_camera(R_allo[:5], K, bbox[:5]), atol=1e-9)
    assert np.isnan(R[5]).all()
    R_sim = rerank_rotations(logits, QUATS, lut, coding, mu, obj, bbox, K, k=5, weight=1e4)
    R_lut, _, _ = lut.estimate(mu, obj, bbox, K)
    assert np.allclose(R_sim[:5], R_lut[:5], atol=1e-9)
