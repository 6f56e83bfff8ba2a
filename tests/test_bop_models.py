"""Models: PLY/OBJ loading with vertex order and colours kept, binary PLY save round trip, exact diameter."""

import numpy as np
import pytest

from cvampose.bop.models import compute_object_info, load_model, max_pairwise_distance, model_diameter, save_model_ply
from cvampose.bop.records import ObjectModel
from cvampose.errors import CvamInputError

# A tetrahedron with distinct colours, vertices deliberately not in any sorted order.
V = np.array([[10.0, 0.0, -5.0], [0.0, 0.0, 0.0], [0.0, 20.0, 0.0], [0.0, 0.0, 30.0]])
F = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
C = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [7, 8, 9]], dtype=np.uint8)

ASCII_PLY = """ply
format ascii 1.0
element vertex 4
property float x
property float y
property float z
property float nx
property float ny
property float nz
property uchar red
property uchar green
property uchar blue
element face 4
property list uchar int vertex_indices
end_header
10 0 -5 0 0 1 255 0 0
0 0 0 0 0 1 0 255 0
0 20 0 0 0 1 0 0 255
0 0 30 0 0 1 7 8 9
3 0 1 2
3 0 3 1
3 0 2 3
3 1 3 2
"""


def test_load_bop_ascii_ply_keeps_order_and_colours(tmp_path):
    p = tmp_path / "obj_000001.ply"
    p.write_text(ASCII_PLY)
    m = load_model(p, 1)
    assert m.obj_id == 1 and m.path == str(p)
    np.testing.assert_array_equal(m.vertices, V)
    np.testing.assert_array_equal(m.faces, F)
    assert m.vertex_colors.dtype == np.uint8
    np.testing.assert_array_equal(m.vertex_colors, C)


def test_save_binary_ply_round_trip_with_colours(tmp_path):
    import trimesh

    model = ObjectModel(3, V + 0.125, F, C)
    p = tmp_path / "m.ply"
    save_model_ply(p, model)
    assert p.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    back = load_model(p, 3)
    np.testing.assert_array_equal(back.vertices, (V + 0.125).astype(np.float32))
    np.testing.assert_array_equal(back.faces, F)
    np.testing.assert_array_equal(back.vertex_colors, C)
    tm = trimesh.load(p, process=False)  # a third-party reader agrees
    np.testing.assert_array_equal(tm.visual.vertex_colors[:, :3], C)
    save_model_ply(tmp_path / "m2.ply", back)
    assert (tmp_path / "m2.ply").read_bytes() == p.read_bytes()  # deterministic


def test_save_without_colours_loads_none(tmp_path):
    p = tmp_path / "m.ply"
    save_model_ply(p, ObjectModel(1, V, F))
    assert load_model(p, 1).vertex_colors is None


def test_obj_with_and_without_colours(tmp_path):
    p = tmp_path / "a.obj"
    p.write_text("v 10 0 -5 1 0 0\nv 0 0 0 0 1 0\nv 0 20 0 0 0 1\nv 0 0 30 1 1 1\nf 1 2 3\nf 1 4 2\nf 1 3 4\nf 2 4 3\n")
    m = load_model(p, 2)
    np.testing.assert_array_equal(m.vertices, V)
    np.testing.assert_array_equal(m.faces, F)
    np.testing.assert_array_equal(m.vertex_colors, [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]])
    q = tmp_path / "b.obj"
    q.write_text("v 10 0 -5\nv 0 0 0\nv 0 20 0\nv 0 0 30\nf 1 2 3\nf 1 4 2\nf 1 3 4\nf 2 4 3\n")
    assert load_model(q, 2).vertex_colors is None


def test_load_errors(tmp_path):
    with pytest.raises(CvamInputError, match="model file not found"):
        load_model(tmp_path / "none.ply", 1)
    (tmp_path / "x.stl").write_text("solid")
    with pytest.raises(CvamInputError, match="unsupported model format"):
        load_model(tmp_path / "x.stl", 1)
    (tmp_path / "bad.ply").write_text("ply\nformat ascii 1.0\nelement vertex 2\nend_header\n")
    with pytest.raises(CvamInputError) as exc:
        load_model(tmp_path / "bad.ply", 1)
    assert "bad.ply" in str(exc.value)


def test_diameter_is_exact_max_vertex_distance():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(3000, 3)) * [50, 20, 10]
    naive = np.sqrt(max(((pts[i] - pts) ** 2).sum(1).max() for i in range(len(pts))))
    assert model_diameter(pts) == pytest.approx(naive, rel=0, abs=1e-9)
    assert max_pairwise_distance(pts[:500]) == pytest.approx(
        np.sqrt(max(((pts[i] - pts[:500]) ** 2).sum(1).max() for i in range(500))), abs=1e-9)
    flat = np.c_[rng.normal(size=(100, 2)), np.zeros(100)]  # coplanar: no 3D hull
    assert model_diameter(flat) == pytest.approx(max_pairwise_distance(flat), abs=1e-12)


def test_diameter_of_round_and_elongated_point_sets_is_the_all_pairs_maximum(monkeypatch):
    """The bound drops points (elongated) or none (on a sphere, every point is extreme); small blocks make
    the all-pairs pass cross many block edges; either way the brute-force maximum to float64 rounding."""
    import cvampose.bop.models as models

    monkeypatch.setattr(models, "_PAIR_BLOCK_BYTES", 8 * 700 * 7)
    rng = np.random.default_rng(5)
    sphere = rng.normal(size=(700, 3))
    sphere = 60.0 * sphere / np.linalg.norm(sphere, axis=1, keepdims=True)
    rod = rng.normal(size=(700, 3)) * [3.0, 3.0, 90.0]
    for pts in (sphere, rod, sphere + [1e5, -2e5, 3e5]):  # far from the origin: centred before the products
        naive = np.sqrt(max(((pts[i] - pts) ** 2).sum(1).max() for i in range(len(pts))))
        assert max_pairwise_distance(pts) == pytest.approx(naive, rel=1e-12)


def test_compute_object_info():
    sym = np.diag([-1.0, -1.0, 1.0, 1.0])
    o = compute_object_info(ObjectModel(4, V, F), symmetries_discrete=[sym.reshape(-1)],
                            symmetries_continuous=[([0, 0, 1], [0, 0, 0])])
    assert o.obj_id == 4
    np.testing.assert_array_equal(o.min_xyz, [0, 0, -5])
    np.testing.assert_array_equal(o.size_xyz, [10, 20, 35])
    assert o.diameter == pytest.approx(np.linalg.norm(V[0] - V[3]))  # (10,0,-5)-(0,0,30): sqrt(100+1225)
    np.testing.assert_array_equal(o.symmetries_discrete[0], sym)
    assert o.is_symmetric
