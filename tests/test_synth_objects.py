"""Procedural objects, backgrounds and scene sampling of the synthetic benchmark (no rendering)."""

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

from cvampose.synth import backgrounds
from cvampose.synth.objects import LMO_OBJ_IDS, distractor_models, procedural_objects
from cvampose.synth.scene import LayoutParams, noise_bank, random_rotation, sample_layout, sensor_effects

OBJECTS = {o.model.obj_id: o for o in procedural_objects()}


def _maps_onto_itself(model, R, tol=1e-6):
    """Whether R maps every vertex onto a vertex of the same colour."""
    v = model.vertices
    d, idx = cKDTree(v).query(v @ R.T)
    return bool(np.all(d < tol) and np.array_equal(model.vertex_colors[idx], model.vertex_colors))


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.deg2rad(deg) * np.asarray(axis, float)).as_matrix()


def test_ids_sizes_and_watertight():
    import trimesh

    assert tuple(OBJECTS) == LMO_OBJ_IDS
    for obj_id, o in OBJECTS.items():
        m = o.model
        mesh = trimesh.Trimesh(m.vertices, m.faces, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent, o.name
        assert mesh.volume > 0, f"{o.name}: faces point inwards"
        diameter = pdist(m.vertices).max()
        assert 60 <= diameter <= 250, (o.name, diameter)
        assert m.vertex_colors.shape == m.vertices.shape and m.vertex_colors.dtype == np.uint8
        assert len(np.unique(m.vertex_colors, axis=0)) >= 3, f"{o.name}: needs a colour pattern"


def test_objects_are_distinct():
    sig = [np.r_[np.sort(np.ptp(o.model.vertices, 0)), o.model.vertex_colors.mean(0)] for o in OBJECTS.values()]
    d = pdist(np.array(sig))
    assert d.min() > 5.0


def test_eggbox_discrete_symmetry_maps_vertices_and_colours():
    egg = OBJECTS[10]
    assert len(egg.symmetries_discrete) == 1 and not egg.symmetries_continuous
    S = egg.symmetries_discrete[0]
    assert S.shape == (4, 4) and np.allclose(S[:3, 3], 0) and np.allclose(S[3], [0, 0, 0, 1])
    assert np.allclose(S[:3, :3], _rot([0, 0, 1], 180))
    assert _maps_onto_itself(egg.model, S[:3, :3])
    # ... and it has no other symmetry: the 90° turn and the flips break it
    for axis, deg in (([0, 0, 1], 90), ([1, 0, 0], 180), ([0, 1, 0], 180)):
        assert not _maps_onto_itself(egg.model, _rot(axis, deg), tol=1e-3)


def test_can_continuous_symmetry_colours_depend_on_height_only():
    can = OBJECTS[5]
    (axis, offset), = can.symmetries_continuous
    assert np.allclose(axis, [0, 0, 1]) and np.allclose(offset, 0)
    v, c = can.model.vertices, can.model.vertex_colors
    r = np.hypot(v[:, 0], v[:, 1])
    for key in np.unique(np.round(np.c_[r, v[:, 2]], 6), axis=0):
        ring = np.all(np.isclose(np.c_[r, v[:, 2]], key, atol=1e-6), axis=1)
        assert len(np.unique(c[ring], axis=0)) == 1
    assert _maps_onto_itself(can.model, _rot([0, 0, 1], 360 / 48))  # the lathe's own step
    assert not _maps_onto_itself(can.model, _rot([1, 0, 0], 180), tol=1e-3)  # top and bottom differ


def test_other_objects_are_asymmetric():
    for obj_id, o in OBJECTS.items():
        if obj_id in (5, 10):
            continue
        assert not o.symmetries_discrete and not o.symmetries_continuous
        for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1]):
            assert not _maps_onto_itself(o.model, _rot(axis, 180), tol=1e-3), (o.name, axis)


def test_distractors_are_seeded_and_watertight():
    import trimesh

    a = distractor_models(np.random.default_rng(3), 10)
    b = distractor_models(np.random.default_rng(3), 10)
    assert all(np.array_equal(x.vertices, y.vertices) for x, y in zip(a, b))
    for m in a:
        assert trimesh.Trimesh(m.vertices, m.faces, process=False).is_watertight


@pytest.mark.parametrize("kind", sorted(backgrounds.GENERATORS))
def test_backgrounds(kind):
    f = backgrounds.GENERATORS[kind]
    a = f(np.random.default_rng(5), 48, 64)
    b = f(np.random.default_rng(5), 48, 64)
    assert a.shape == (48, 64, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert a.std() > 0.5 or kind == "gradient"


def test_random_rotation_uniform_and_orthonormal():
    rng = np.random.default_rng(0)
    Rs = np.array([random_rotation(rng) for _ in range(4000)])
    assert np.allclose(Rs @ Rs.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(Rs), 1.0)
    # Haar measure: E[R] = 0 and the rotation angle has density (1 - cos a) / pi, mean pi/2 + 2/pi
    assert np.abs(Rs.mean(0)).max() < 0.05
    angle = np.arccos(np.clip((np.trace(Rs, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert abs(angle.mean() - (np.pi / 2 + 2 / np.pi)) < 0.03


def test_layout_ranges():
    K = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]])
    rng = np.random.default_rng(1)
    p = LayoutParams()
    for _ in range(50):
        poses = sample_layout(rng, np.full(10, 150.0), np.r_[np.zeros(8, bool), np.ones(2, bool)], K, 640, 480, p)
        z = np.array([t[2] for _, t in poses])
        assert np.all((z[:8] >= 400) & (z[:8] <= 1500))
        uv = np.array([(K @ t)[:2] / t[2] for _, t in poses])
        lim = 0.3 * K[0, 0] * 150 / z[:, None] + 1
        assert np.all(uv > -lim) and np.all(uv < np.array([640, 480]) + lim)


def test_sensor_effects_change_image_mildly():
    rng = np.random.default_rng(2)
    img = np.full((48, 64, 3), 128, np.uint8)
    out = sensor_effects(rng, img, noise_bank(rng, 48, 64, margin=8))
    assert out.shape == img.shape and out.dtype == np.uint8
    assert 0 < np.abs(out.astype(int) - 128).mean() < 30
