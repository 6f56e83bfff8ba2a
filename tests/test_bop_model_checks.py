"""The checks of a user's meshes (cvampose.bop.model_checks): units, ids, colours, surfaces and symmetries
found by geometry, each a property that a wrong check would break."""

import json

import numpy as np
import pytest
import trimesh
from trimesh import creation

from cvampose.bop.model_checks import (
    check_mesh,
    check_models,
    closest_points_on_triangles,
    model_files,
)
from cvampose.bop.models import compute_object_info, load_model
from cvampose.errors import CvamInputError


def _export(mesh, path, rgb=None):
    if rgb is not None:
        mesh.visual.vertex_colors = np.c_[np.asarray(rgb, np.uint8), np.full(len(mesh.vertices), 255, np.uint8)]
    mesh.export(path)
    return path


def _hammer():
    head = creation.box((70, 26, 26))
    head.apply_translation((18, 0, 70))
    return trimesh.util.concatenate([creation.box((20, 20, 140)), head])


def _axes_angles(check, geometric_only=True):
    return {(tuple(np.round(t.axis, 3)), t.angle_deg) for t in check.suspected if t.geometric or not geometric_only}


# ------------------------------------------------------------------------------------------- symmetries


def test_a_box_is_symmetric_under_180_degrees_about_its_axes_and_not_90(tmp_path):
    check = check_mesh(1, _export(creation.box((90, 40, 20)), tmp_path / "box.ply"))
    found = _axes_angles(check)
    for axis in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)):
        assert (axis, 180.0) in found
        assert (axis, 90.0) not in found  # the sides differ
    assert all(t.max_distance < 0.01 for t in check.suspected if t.geometric)


def test_a_square_prism_is_4_fold_and_a_cylinder_continuous(tmp_path):
    prism = check_mesh(1, _export(creation.box((30, 30, 100)), tmp_path / "prism.ply"))
    assert ((0.0, 0.0, 1.0), 90.0) in _axes_angles(prism)
    assert ((1.0, 0.0, 0.0), 90.0) not in _axes_angles(prism)
    cyl = check_mesh(1, _export(creation.cylinder(30, 80, sections=48), tmp_path / "cyl.ply"))
    cont = [t for t in cyl.suspected if t.angle_deg is None]
    assert len(cont) == 1 and np.allclose(cont[0].axis, (0, 0, 1)) and cont[0].geometric


def test_a_clearly_asymmetric_mesh_has_no_symmetry(tmp_path):
    check = check_mesh(1, _export(_hammer(), tmp_path / "hammer.ply"))
    assert not [t for t in check.suspected if t.geometric]
    assert all(t.max_distance > 0.01 for t in check.suspected)


def test_a_small_feature_makes_a_near_symmetry_not_a_symmetry(tmp_path):
    knob = creation.box((3, 3, 3))
    knob.apply_translation((40, 15, 11.5))
    check = check_mesh(1, _export(trimesh.util.concatenate([creation.box((90, 40, 20)), knob]), tmp_path / "k.ply"))
    assert not [t for t in check.suspected if t.geometric]
    assert [t for t in check.suspected if t.near]  # look-alike views


def test_colours_that_differ_break_a_geometric_symmetry(tmp_path):
    box = creation.box((90, 40, 20))
    ramp = (box.vertices[:, 0] - box.vertices[:, 0].min()) / 90.0  # dark to bright along x
    rgb = np.stack([40 + 200 * ramp, 80 + 0 * ramp, 200 - 150 * ramp], 1)
    check = check_mesh(1, _export(box, tmp_path / "ramp.ply", rgb))
    by_axis = {tuple(np.round(t.axis, 3)): t for t in check.suspected if t.angle_deg == 180.0}
    assert by_axis[(1.0, 0.0, 0.0)].geometric and by_axis[(1.0, 0.0, 0.0)].coloured_alike  # x stays x
    assert by_axis[(0.0, 1.0, 0.0)].geometric and not by_axis[(0.0, 1.0, 0.0)].coloured_alike  # x becomes -x
    warnings = " ".join(check_models(tmp_path).warnings())
    assert "180° about [1, 0, 0]" in warnings and "180° about [0, 1, 0]" not in warnings


def test_declared_symmetries_are_kept_tested_and_a_wrong_one_warned(tmp_path):
    folder = tmp_path / "models"
    folder.mkdir()
    _export(creation.box((90, 40, 20)), folder / "obj_000001.ply")
    _export(_hammer(), folder / "obj_000002.ply")
    flip_z = np.diag([-1.0, -1.0, 1.0, 1.0]).reshape(-1).tolist()
    info = {str(i): {"diameter": 50.0 if i == 1 else 167.1, "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 1, "size_y": 1, "size_z": 1,
                     "symmetries_discrete": [flip_z]} for i in (1, 2)}
    (folder / "models_info.json").write_text(json.dumps(info))
    check = check_models(folder)
    assert [m.obj_id for m in check.meshes] == [1, 2] and check.has_models_info
    assert all(len(m.info.symmetries_discrete) == 1 for m in check.meshes)  # kept, never changed
    assert check.meshes[0].declared[0].max_distance < 0.01 and check.meshes[1].declared[0].max_distance > 0.05
    warnings = check.warnings()
    assert any("obj 2" in w and "declared symmetry" in w for w in warnings)
    assert not any("obj 1" in w and "declared symmetry" in w for w in warnings)
    assert any("obj 1" in w and "diameter 50 mm" in w for w in warnings)  # the mesh's is 100.5: it is used
    assert check.meshes[0].info.diameter == pytest.approx(np.sqrt(90**2 + 40**2 + 20**2))
    assert not any("obj 2" in w and "says diameter" in w for w in warnings)
    assert any(line.startswith("symmetries declared: obj 1: 180° about [0, 0, 1]") for line in check.found())


def test_closest_points_on_triangles_beat_every_sample_of_the_triangle():
    rng = np.random.default_rng(0)
    n = 400
    a, b, c = rng.normal(size=(3, n, 3)) * 10
    p = rng.normal(size=(n, 3)) * 15
    bary = closest_points_on_triangles(p, a, b, c)
    assert np.all(bary >= -1e-9) and np.allclose(bary.sum(1), 1)
    closest = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    d = np.linalg.norm(p - closest, axis=1)
    r1, r2 = np.sqrt(rng.random((500, 1, 1))), rng.random((500, 1, 1))
    samples = (1 - r1) * a + r1 * (1 - r2) * b + r1 * r2 * c  # (500, n, 3)
    assert np.all(d <= np.linalg.norm(samples - p, axis=2).min(0) + 1e-9)


# ------------------------------------------------------------------------------------------- bad meshes


def test_a_mesh_in_metres_is_one_clear_error(tmp_path):
    _export(creation.box((0.09, 0.04, 0.02)), tmp_path / "metres.ply")
    with pytest.raises(CvamInputError) as err:
        check_models(tmp_path)
    assert "metres.ply" in str(err.value) and "metres" in err.value.problem and "1000" in err.value.problem
    assert err.value.field == "diameter"


def test_a_mesh_in_micrometres_is_one_clear_error(tmp_path):
    _export(creation.box((90_000, 40_000, 20_000)), tmp_path / "um.ply")
    with pytest.raises(CvamInputError, match="micrometres"):
        check_models(tmp_path)


def test_an_empty_mesh_is_an_error(tmp_path):
    (tmp_path / "points.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                                         "property float y\nproperty float z\nend_header\n0 0 0\n10 0 0\n0 10 0\n")
    with pytest.raises(CvamInputError, match="points.ply: vertex: the model has no vertices"):
        check_models(tmp_path)  # trimesh reads a PLY without faces as a point cloud: no mesh vertices
    (tmp_path / "points.ply").unlink()
    flat = creation.box((60, 60, 60))
    flat.vertices[:, 1:] = 0.0  # every vertex on a line: no triangle has an area to render
    _export(flat, tmp_path / "flat.ply")
    with pytest.raises(CvamInputError, match="flat.ply: face: every triangle has zero area"):
        check_models(tmp_path)


def test_an_open_surface_is_a_warning_not_an_error(tmp_path):
    box = creation.box((60, 60, 60))
    box.update_faces(np.arange(len(box.faces)) >= 2)  # one side removed: a hole
    check = check_models(tmp_path) if _export(box, tmp_path / "open.ply") else None
    mesh = check.meshes[0]
    assert not mesh.surface.closed and mesh.surface.boundary_edges == 4
    assert any("not closed" in w for w in check.warnings())
    assert "surfaces: closed except 1 (see the warnings)" in check.found()


def test_a_missing_models_info_is_computed_and_equals_compute_object_info(tmp_path):
    _export(creation.box((90, 40, 20)), tmp_path / "a.ply")
    _export(creation.cylinder(20, 70), tmp_path / "b.obj")
    check = check_models(tmp_path)
    assert not check.has_models_info and check.ids_from == "1..N in file-name order"
    for obj_id, name in ((1, "a.ply"), (2, "b.obj")):
        want = compute_object_info(load_model(tmp_path / name, obj_id))
        got = check.infos[obj_id]
        assert got.diameter == want.diameter and np.array_equal(got.min_xyz, want.min_xyz)
        assert np.array_equal(got.size_xyz, want.size_xyz) and not got.is_symmetric
    assert any(line.startswith("models_info.json: none, computed") for line in check.found())


def test_bop_names_give_the_ids_and_duplicate_ids_are_errors(tmp_path):
    _export(creation.box((90, 40, 20)), tmp_path / "obj_000003.ply")
    _export(_hammer(), tmp_path / "obj_000007.ply")
    files, given, how = model_files(tmp_path)
    assert [i for i, _ in files] == [3, 7] and given is None and "names" in how
    _export(_hammer(), tmp_path / "obj_000007.obj")
    with pytest.raises(CvamInputError, match="duplicate obj_id 7"):
        model_files(tmp_path)


@pytest.mark.parametrize("text", ['{"1": E, "1": E}', '{"1": E, "01": E}'])
def test_duplicate_keys_in_models_info_are_an_error(tmp_path, text):
    _export(creation.box((90, 40, 20)), tmp_path / "obj_000001.ply")
    entry = json.dumps({"diameter": 100.0, "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 1, "size_y": 1, "size_z": 1})
    (tmp_path / "models_info.json").write_text(text.replace("E", entry))
    with pytest.raises(CvamInputError, match="duplicate obj_id 1") as err:
        check_models(tmp_path)
    assert "models_info.json" in str(err.value)


def test_a_listed_id_without_its_file_is_an_error(tmp_path):
    entry = {"diameter": 100.0, "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 1, "size_y": 1, "size_z": 1}
    (tmp_path / "models_info.json").write_text(json.dumps({"4": entry}))
    with pytest.raises(CvamInputError, match="obj_000004.ply"):
        check_models(tmp_path)


def test_the_lines_say_units_ids_colours_and_symmetries(tmp_path):
    _export(creation.box((90, 40, 20)), tmp_path / "a_box.ply")
    hammer = _hammer()
    _export(hammer, tmp_path / "b_hammer.ply", np.tile([200, 30, 30], (len(hammer.vertices), 1)))
    check = check_models(tmp_path)
    found = check.found()
    assert found[0].startswith("meshes: 2 in") and "ids 1, 2 (1..N in file-name order)" in found[0]
    assert any(line.startswith("units: millimetres assumed; diameters 100.5–") for line in found)
    assert "vertex colours: 2; plain colour: 1, 2 (no colours in the file: the generator gives each one plain " \
           "colour)" in found
    assert "symmetries declared: none" in found
    assert any(line.startswith("symmetries suspected") and line.endswith(": 1") for line in found)
    assert [w for w in check.warnings() if "obj 1 (a_box.ply): no symmetry declared" in w]
    assert not [w for w in check.warnings() if "obj 2" in w]
    json.dumps(check.to_json())  # JSON-ready


def test_synth_reads_the_ids_as_the_checks_do(tmp_path):
    from cvampose.synth.generate import user_object_set

    _export(creation.box((90, 40, 20)), tmp_path / "obj_000003.ply")
    _export(_hammer(), tmp_path / "obj_000007.ply")
    objects = user_object_set(tmp_path, progress=False)
    assert objects.obj_ids == [i for i, _ in model_files(tmp_path)[0]] == [3, 7]
