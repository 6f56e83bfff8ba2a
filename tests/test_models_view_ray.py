"""Allocentric rotations: the ray rotation, the round trip, and why the rotation head predicts them."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from cvampose.models.coding import HeadCoding
from cvampose.models.view_ray import to_allocentric, to_camera, view_ray_rotation
from cvampose.render import mask_bbox
from cvampose.render.object_view import render_crop_view
from test_render_object_view import box

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def test_ray_rotation_turns_the_optical_axis_onto_the_box_centre_ray():
    boxes = np.array([[0, 0, 40, 40], [325.2611 - 20, 242.04899 - 20, 40, 40], [600, 400, 30, 60]])
    R = view_ray_rotation(K, boxes)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    uv1 = np.stack([boxes[:, 0] + boxes[:, 2] / 2, boxes[:, 1] + boxes[:, 3] / 2, np.ones(3)], 1)
    d = np.linalg.solve(K, uv1.T).T
    np.testing.assert_allclose(R[:, :, 2], d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-12)
    np.testing.assert_allclose(R[1], np.eye(3), atol=1e-12)  # a box at the principal point: no turn
    # the smallest turn: its axis lies in the image plane (no roll about the optical axis)
    rv = Rotation.from_matrix(R[[0, 2]]).as_rotvec()
    np.testing.assert_allclose(rv[:, 2], 0.0, atol=1e-12)


def test_round_trip_and_coding():
    R = Rotation.random(5, random_state=0).as_matrix()
    boxes = np.random.default_rng(0).uniform([0, 0, 20, 20], [600, 440, 80, 80], (5, 4))
    np.testing.assert_allclose(to_camera(to_allocentric(R, K, boxes), K, boxes), R, atol=1e-12)
    allo = HeadCoding(rotation="allocentric")
    np.testing.assert_allclose(allo.decode_rotation(allo.encode_rotation(R, boxes, K), boxes, K), R, atol=1e-12)
    cam = HeadCoding()  # a coding saved before the key existed reads as the published camera frame
    assert cam.rotation == "camera" and HeadCoding.from_dict(cam.to_dict()).rotation == "camera"
    np.testing.assert_allclose(cam.encode_rotation(R, boxes, K), R)


def _view(R, t):
    """Mask of the crop view of an elongated box at pose (R, t), cut around its own projected box."""
    rm = box(100.0, 60.0, 30.0)
    full = render_crop_view(rm, R, t, K, [0, 0, 640, 640], 320, supersample=1).max(axis=2) > 0
    bbox = np.asarray(mask_bbox(full), np.float64) * 2.0  # BOP [x, y, w, h]; the 320 px view covered 640 px
    return render_crop_view(rm, R, t, K, bbox, 64, supersample=1).max(axis=2) > 0


def test_same_allocentric_rotation_looks_more_alike_in_the_crop_than_same_camera_rotation():
    """An object seen off-axis looks like the on-axis object at its *allocentric* rotation (up to the
    unrectified crop's stretch), not like the on-axis object at the same camera-frame rotation."""
    iou = lambda a, b: (a & b).sum() / (a | b).sum()  # noqa: E731
    for ray in ([-150.0, 0.0, 572.0], [-200.0, -150.0, 572.0]):  # 15° and 24° off the optical axis
        t_off = np.array(ray) / np.linalg.norm(ray) * 800.0
        uv = K @ t_off
        centre_box = np.array([[uv[0] / uv[2] - 1, uv[1] / uv[2] - 1, 2, 2]])
        same_allo, same_cam = [], []
        for R in Rotation.random(5, random_state=0).as_matrix():
            on_axis = _view(R, np.array([0.0, 0.0, 800.0]))
            same_allo.append(iou(on_axis, _view(to_camera(R[None], K, centre_box)[0], t_off)))
            same_cam.append(iou(on_axis, _view(R, t_off)))
        assert np.median(same_allo) > np.median(same_cam) + 0.05, (ray, same_allo, same_cam)
