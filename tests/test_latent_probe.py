"""benchmarks/latent_probe.py: the nearest-neighbour and head rotation errors it reports."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from conftest import load_benchmark


def _probe():
    return load_benchmark("latent_probe")


def test_angles_up_to_symmetry_and_nearest_neighbour_of_the_same_object():
    probe = _probe()
    R = Rotation.random(4, random_state=0).as_matrix()
    flip = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    syms = [torch.eye(3)[None], torch.from_numpy(np.stack([np.eye(3), flip])).float()]
    turned = R @ flip  # each GT turned by the symmetry of label 1
    labels = np.array([0, 0, 1, 1])
    e = probe.angle_errors(turned, R, labels, syms)
    np.testing.assert_allclose(e[:2], 180.0, atol=1e-3)  # label 0 has no symmetry: a half turn is 180°
    np.testing.assert_allclose(e[2:], 0.0, atol=1e-3)  # label 1: the same pose
    np.testing.assert_allclose(probe.angle_errors(turned, R, labels, None), 180.0, atol=1e-3)  # plain angles

    # training features: row k holds the code of rotation k; rows 0 and 3 (the other object) are nearer but excluded
    feat_t = np.eye(4)
    feat_v = np.array([[1.0, 0.1, 0, 0.9]])
    err = probe.nn_rotation_errors(feat_t, feat_v, np.array([0, 1, 1, 0]), np.array([1]), R, R[1:2], cosine=True)
    np.testing.assert_allclose(err, 0.0, atol=1e-3)  # same-object neighbour: row 1 (label 1), not row 0 or 3
