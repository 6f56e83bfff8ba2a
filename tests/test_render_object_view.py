"""Clean object views: tight square, centred, black background, rotation-dependent."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from cvampose.bop.records import ObjectModel
from cvampose.errors import CvamInputError
from cvampose.render import RenderModel, mask_bbox
from cvampose.render.object_view import object_view_camera, render_object_view


def box(sx: float, sy: float, sz: float) -> RenderModel:
    v = np.array([[x, y, z] for x in (-sx / 2, sx / 2) for y in (-sy / 2, sy / 2) for z in (-sz / 2, sz / 2)])
    return RenderModel(ObjectModel(1, v, ConvexHull(v).simplices.astype(np.int64)))


def sphere() -> RenderModel:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=3, radius=40.0)
    return RenderModel(ObjectModel(2, np.asarray(m.vertices), np.asarray(m.faces, np.int64)))


def test_sphere_view_is_centred_and_touches_all_borders():
    rm = sphere()
    for R in Rotation.random(3, random_state=1).as_matrix():
        img = render_object_view(rm, R, 64)
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8
        mask = img.max(axis=2) > 0
        np.testing.assert_array_equal(mask_bbox(mask), [0, 0, 63, 63])  # fills the square (BOP box: w = max - min)
        for c in [(0, 0), (0, 63), (63, 0), (63, 63)]:
            assert (img[c] == 0).all()  # black background in the corners
        vs, us = np.nonzero(mask)
        assert abs(us.mean() - 31.5) < 0.3 and abs(vs.mean() - 31.5) < 0.3


def test_square_face_fills_the_whole_view():
    img = render_object_view(box(60, 60, 30), np.eye(3), 32, supersample=1)
    assert (img.max(axis=2) > 0).all()


def test_elongated_box_touches_two_opposite_borders_and_is_centred():
    rm = box(100, 40, 10)
    img = render_object_view(rm, np.eye(3), 64, supersample=1)
    x, y, w, h = mask_bbox(img.max(axis=2) > 0)
    w, h = w + 1, h + 1  # pixel extent (BOP boxes have w = max - min)
    assert (x, w) == (0, 64)  # left and right borders
    # the front face (Z = d - 5) is the silhouette: 40 / 100 of the side, centred vertically
    assert abs(h - 64 * 0.4) <= 1 and abs((y + h / 2) - 32) <= 0.5


def test_rotation_changes_the_view_as_expected():
    rm = box(100, 40, 10)
    a = render_object_view(rm, np.eye(3), 48, supersample=1).max(axis=2) > 0
    Rz = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    b = render_object_view(rm, Rz, 48, supersample=1).max(axis=2) > 0
    assert (a != b).sum() > 0.3 * a.sum()  # the view changed ...
    assert (a != b.T).sum() <= 2 * 48  # ... into the transposed silhouette (up to edge pixels)
    Rx = Rotation.from_euler("x", 60, degrees=True).as_matrix()
    c = render_object_view(rm, Rx, 48)
    assert not np.array_equal(c, render_object_view(rm, np.eye(3), 48))


def test_camera_maps_the_silhouette_square_onto_the_image():
    rm = box(80, 30, 20)
    R = Rotation.from_euler("xyz", [20, 30, 40], degrees=True).as_matrix()
    K, t = object_view_camera(rm, R, 100)
    p = (rm.vertices @ R.T + t) @ K.T
    uv = p[:, :2] / p[:, 2:]
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    side = (hi - lo).max()
    assert side == pytest.approx(100.0)
    np.testing.assert_allclose((lo + hi) / 2, [50.0, 50.0], atol=1e-9)
    assert t[0] == 0 and t[1] == 0 and t[2] > 3 * np.linalg.norm(rm.vertices, axis=1).max()


def test_area_default_averages_supersample_blocks():
    import cv2

    rm = sphere()
    R = Rotation.from_euler("x", 50, degrees=True).as_matrix()
    big = render_object_view(rm, R, 128, supersample=1)
    small = render_object_view(rm, R, 32, supersample=4)  # the same square at 4x: 4 x 4 block means
    blocks = big.reshape(32, 4, 32, 4, 3).astype(float).mean(axis=(1, 3))
    assert np.abs(small - blocks).max() <= 1.0
    assert np.array_equal(small, cv2.resize(big, (32, 32), interpolation=cv2.INTER_AREA))


def test_supersampled_view_is_close_to_plain_and_deterministic():
    rm = sphere()
    R = Rotation.from_euler("y", 30, degrees=True).as_matrix()
    a = render_object_view(rm, R, 64, supersample=2)
    assert np.array_equal(a, render_object_view(rm, R, 64, supersample=2))
    b = render_object_view(rm, R, 64, supersample=1)
    c = render_object_view(rm, R, 64, supersample=2, interpolation="cubic")
    assert np.abs(a.astype(int) - b).mean() < 4 and np.abs(c.astype(int) - b).mean() < 4


def test_object_view_bad_inputs():
    rm = sphere()
    with pytest.raises(CvamInputError):
        render_object_view(rm, np.eye(3), 0)
    with pytest.raises(CvamInputError):
        render_object_view(rm, np.eye(2), 64)
    with pytest.raises(CvamInputError):
        render_object_view(rm, np.eye(3), 64, interpolation="nearest")
    with pytest.raises(CvamInputError):
        render_object_view(rm, np.eye(3), 64, distance=1.0)


def test_crop_view_is_the_crop_of_the_full_frame_render():
    """render_crop_view casts only the crop's rays, but gives what crop_and_resize cuts from a full render."""
    from cvampose.data.crop import crop_and_resize
    from cvampose.render import render
    from cvampose.render.object_view import render_crop_view

    K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
    rm = box(100.0, 60.0, 30.0)
    for seed, t in ((0, [-150.0, -100.0, 700.0]), (1, [60.0, 40.0, 500.0])):
        R = Rotation.random(random_state=seed).as_matrix()
        full = (render([(rm, R, np.array(t))], K, 640, 480).depth > 0).astype(np.uint8) * 255
        ys, xs = np.nonzero(full)
        bbox = [xs.min() - 3.0, ys.min() + 5.0, xs.max() - xs.min() + 2.0, ys.max() - ys.min() - 9.0]  # a loose box
        want = crop_and_resize(np.repeat(full[:, :, None], 3, 2), bbox, 64)[:, :, 0] > 127
        got = render_crop_view(rm, R, np.array(t), K, bbox, 64, supersample=1).max(axis=2) > 0
        assert want.sum() > 500 and (want & got).sum() / (want | got).sum() > 0.95


def test_published_target_keeps_the_full_pose():
    """``scripts_data/recon.py``: the model at its GT (R, t) through a camera at the origin, tight square.
    On the optical axis that is the centred view at the same distance; near the image corner the object is
    seen along its oblique viewing ray, which the centred view is not."""
    rm = box(60, 40, 30)
    R = Rotation.from_euler("xyz", [30, -20, 50], degrees=True).as_matrix()
    on_axis = render_object_view(rm, R, 48, t_m2c=np.array([0.0, 0.0, 500.0]))
    assert np.array_equal(on_axis, render_object_view(rm, R, 48, distance=500.0))
    t_corner = np.array([260.0, 190.0, 500.0])  # ~31° off the axis, a corner of a Linemod-like camera
    corner = render_object_view(rm, R, 48, t_m2c=t_corner)
    centred = render_object_view(rm, R, 48, distance=float(np.linalg.norm(t_corner)))
    assert np.abs(corner.astype(int) - centred.astype(int)).mean() > 5  # grey levels
    mask = corner.max(axis=2) > 0
    assert mask.sum() > 0.3 * 48 * 48
    rows, cols = mask.any(axis=1), mask.any(axis=0)  # tight square: both borders of the longer side touched
    assert (rows[0] and rows[-1]) or (cols[0] and cols[-1])
    with pytest.raises(CvamInputError, match="in front of the camera"):
        render_object_view(rm, R, 48, t_m2c=np.array([0.0, 0.0, 10.0]))
