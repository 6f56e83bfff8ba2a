"""BOP JSON readers/writers: hand-written files in the exact BOP layout, exact round trips, and errors
that name the file and the field."""

import json

import numpy as np
import pytest

from cvampose.bop import files
from cvampose.bop.records import Camera, GtInfo, GtPose, ObjectInfo, SceneCamera
from cvampose.bop.records import TestTarget as Target
from cvampose.errors import CvamInputError

CAMERA_JSON = '{"cx": 325.2611, "cy": 242.04899, "depth_scale": 0.1, "fx": 572.4114, "fy": 573.57043, "height": 480, "width": 640}'

SCENE_CAMERA_JSON = """{
  "0": {"cam_K": [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0], "depth_scale": 1.0},
  "3": {"cam_K": [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0], "cam_R_w2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_w2c": [0, 0, 10.5], "depth_scale": 0.1}
}"""

SCENE_GT_JSON = """{
  "0": [{"cam_R_m2c": [0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0], "cam_t_m2c": [-105.3, -20.1, 1005.7], "obj_id": 1},
        {"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 800], "obj_id": 5}],
  "3": []
}"""

SCENE_GT_INFO_JSON = """{
  "0": [{"bbox_obj": [274, 188, 51, 47], "bbox_visib": [275, 190, 40, 45], "px_count_all": 1883, "px_count_valid": 1883, "px_count_visib": 1540, "visib_fract": 0.8178438661710037},
        {"bbox_obj": [-1, -1, -1, -1], "bbox_visib": [-1, -1, -1, -1], "px_count_all": 0, "px_count_valid": 0, "px_count_visib": 0, "visib_fract": 0.0}],
  "3": []
}"""

MODELS_INFO_JSON = """{
  "1": {"diameter": 102.099, "min_x": -37.9343, "min_y": -38.7996, "min_z": -45.8845, "size_x": 75.8686, "size_y": 77.5992, "size_z": 91.769},
  "10": {"diameter": 164.628, "min_x": -50.0, "min_y": -40.0, "min_z": -30.0, "size_x": 100.0, "size_y": 80.0, "size_z": 60.0,
         "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]},
  "2": {"diameter": 50.0, "min_x": -10, "min_y": -10, "min_z": -20, "size_x": 20, "size_y": 20, "size_z": 40,
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
}"""

TARGETS_JSON = '[{"im_id": 3, "inst_count": 1, "obj_id": 1, "scene_id": 2}, {"im_id": 0, "inst_count": 2, "obj_id": 5, "scene_id": 2}]'


def _random_rotation(rng):
    """A random proper rotation (QR of a Gaussian matrix, det +1), with float64 round-off in every digit."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def _err(fn, path, *fields):
    with pytest.raises(CvamInputError) as exc:
        fn(path)
    msg = str(exc.value)
    assert str(path) in msg
    for f in fields:
        assert f in msg, (f, msg)
    return msg


def test_camera_reads_bop_file_and_round_trips(tmp_path):
    p = _write(tmp_path, "camera.json", CAMERA_JSON)
    cam = files.read_camera(p)
    np.testing.assert_array_equal(cam.K, [[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]])
    assert (cam.width, cam.height, cam.depth_scale) == (640, 480, 0.1)
    q = tmp_path / "out.json"
    files.write_camera(q, cam)
    assert json.loads(q.read_text()) == json.loads(CAMERA_JSON)
    back = files.read_camera(q)
    assert np.array_equal(back.K, cam.K) and back.depth_scale == cam.depth_scale


def test_camera_errors(tmp_path):
    _err(files.read_camera, tmp_path / "missing.json", "file not found")
    obj = json.loads(CAMERA_JSON)
    del obj["fx"]
    _err(files.read_camera, _write(tmp_path, "a.json", json.dumps(obj)), "fx", "missing key")
    obj = json.loads(CAMERA_JSON)
    obj["width"] = "640"
    _err(files.read_camera, _write(tmp_path, "b.json", json.dumps(obj)), "width", "integer")
    with pytest.raises(CvamInputError, match="skew"):
        files.write_camera(tmp_path / "c.json", Camera(K=np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]), width=2, height=2))


def test_bad_json_syntax_names_file_and_position(tmp_path):
    p = _write(tmp_path, "scene_gt.json", '{\n  "0": [{"obj_id": 1,}]\n}')
    msg = _err(files.read_scene_gt, p, "line 2 column", "invalid JSON")
    assert "line 2" in msg


def test_scene_camera(tmp_path):
    cams = files.read_scene_camera(_write(tmp_path, "scene_camera.json", SCENE_CAMERA_JSON))
    assert list(cams) == [0, 3]
    assert cams[0].R_w2c is None and cams[0].depth_scale == 1.0
    assert cams[3].K[0, 0] == 572.4114 and cams[3].K.shape == (3, 3)
    np.testing.assert_array_equal(cams[3].t_w2c, [0, 0, 10.5])
    q = tmp_path / "out.json"
    files.write_scene_camera(q, cams)
    back = files.read_scene_camera(q)
    for k in cams:
        assert np.array_equal(back[k].K, cams[k].K) and back[k].depth_scale == cams[k].depth_scale
    np.testing.assert_array_equal(back[3].R_w2c, np.eye(3))
    bad = json.loads(SCENE_CAMERA_JSON)
    bad["3"]["cam_K"] = bad["3"]["cam_K"][:8]
    _err(files.read_scene_camera, _write(tmp_path, "b.json", json.dumps(bad)), '["3"].cam_K', "expected 9 numbers, got 8")


def test_scene_gt_reads_round_trips_and_sorts_keys(tmp_path):
    gts = files.read_scene_gt(_write(tmp_path, "scene_gt.json", SCENE_GT_JSON))
    assert list(gts) == [0, 3] and gts[3] == []
    g = gts[0][0]
    assert g.obj_id == 1 and g.R_m2c.shape == (3, 3) and g.R_m2c[0, 1] == 1.0 and g.R_m2c[1, 0] == -1.0
    np.testing.assert_array_equal(g.t_m2c, [-105.3, -20.1, 1005.7])

    rng = np.random.default_rng(0)
    poses = {
        10: [GtPose(3, _random_rotation(rng), rng.normal(size=3) * 1000 + [0, 0, 5000])],
        2: [GtPose(1, _random_rotation(rng), rng.normal(size=3) + [0, 0, 9]), GtPose(2, np.eye(3), np.array([0, 0, 1.0]))],
    }
    q1, q2 = tmp_path / "a.json", tmp_path / "b.json"
    files.write_scene_gt(q1, poses)
    files.write_scene_gt(q2, dict(reversed(list(poses.items()))))
    assert q1.read_bytes() == q2.read_bytes()  # deterministic, insertion order does not matter
    text = q1.read_text()
    assert text.index('"2"') < text.index('"10"')  # numeric key order, not string order
    assert '"cam_R_m2c": [' in text and '"obj_id": 3' in text
    back = files.read_scene_gt(q1)
    assert list(back) == [2, 10]
    for k in poses:
        for a, b in zip(poses[k], back[k]):
            assert a.obj_id == b.obj_id
            assert np.array_equal(a.R_m2c, b.R_m2c) and np.array_equal(a.t_m2c, b.t_m2c)  # bit for bit


@pytest.mark.parametrize(
    "mutate, fields",
    [
        (lambda e: e.update(cam_R_m2c=[1, 0, 0, 0, 1, 0, 0, 0]), ['["0"][0].cam_R_m2c', "expected 9 numbers, got 8"]),
        (lambda e: e.update(cam_t_m2c=[1, 2]), ['["0"][0].cam_t_m2c', "expected 3 numbers, got 2"]),
        (lambda e: e.pop("obj_id"), ['["0"][0].obj_id', "missing key"]),
        (lambda e: e.update(cam_t_m2c=[1, "x", 3]), ['["0"][0].cam_t_m2c[1]', "expected a number"]),
        (lambda e: e.update(cam_t_m2c=[1, float("nan"), 3]), ['["0"][0].cam_t_m2c[1]', "finite"]),
        (lambda e: e.update(obj_id=1.5), ['["0"][0].obj_id', "integer"]),
    ],
)
def test_scene_gt_errors(tmp_path, mutate, fields):
    obj = json.loads(SCENE_GT_JSON)
    mutate(obj["0"][0])
    _err(files.read_scene_gt, _write(tmp_path, "scene_gt.json", json.dumps(obj)), *fields)


def test_scene_gt_bad_key_and_top_level(tmp_path):
    _err(files.read_scene_gt, _write(tmp_path, "a.json", '{"x": []}'), '["x"]', "integer id")
    _err(files.read_scene_gt, _write(tmp_path, "b.json", "[]"), "expected a JSON object")
    _err(files.read_scene_gt, _write(tmp_path, "c.json", '{"0": {}}'), '["0"]', "expected a list")


def test_scene_gt_info(tmp_path):
    infos = files.read_scene_gt_info(_write(tmp_path, "scene_gt_info.json", SCENE_GT_INFO_JSON))
    a, b = infos[0]
    np.testing.assert_array_equal(a.bbox_obj, [274, 188, 51, 47])
    assert a.bbox_obj.dtype == np.float64 and a.px_count_visib == 1540 and a.visib_fract == 0.8178438661710037
    np.testing.assert_array_equal(b.bbox_visib, [-1, -1, -1, -1])
    q = tmp_path / "out.json"
    files.write_scene_gt_info(q, infos)
    assert json.loads(q.read_text()) == json.loads(SCENE_GT_INFO_JSON)
    assert '"bbox_obj": [274, 188, 51, 47]' in q.read_text()  # ints, not 274.0
    bad = json.loads(SCENE_GT_INFO_JSON)
    bad["0"][1]["bbox_visib"] = [1, 2, 3]
    _err(files.read_scene_gt_info, _write(tmp_path, "b.json", json.dumps(bad)), '["0"][1].bbox_visib', "expected 4")
    bad = json.loads(SCENE_GT_INFO_JSON)
    bad["0"][0]["visib_fract"] = 1.5
    _err(files.read_scene_gt_info, _write(tmp_path, "c.json", json.dumps(bad)), '["0"][0].visib_fract')


def test_models_info(tmp_path):
    infos = files.read_models_info(_write(tmp_path, "models_info.json", MODELS_INFO_JSON))
    assert list(infos) == [1, 2, 10]
    o = infos[1]
    assert o.obj_id == 1 and o.diameter == 102.099 and not o.is_symmetric
    np.testing.assert_array_equal(o.min_xyz, [-37.9343, -38.7996, -45.8845])
    np.testing.assert_array_equal(o.size_xyz, [75.8686, 77.5992, 91.769])
    assert infos[10].symmetries_discrete[0].shape == (4, 4) and infos[10].symmetries_discrete[0][0, 0] == -1
    (axis, offset), = infos[2].symmetries_continuous
    np.testing.assert_array_equal(axis, [0, 0, 1])
    q = tmp_path / "out.json"
    files.write_models_info(q, infos)
    assert json.loads(q.read_text()) == json.loads(MODELS_INFO_JSON)
    bad = json.loads(MODELS_INFO_JSON)
    bad["10"]["symmetries_discrete"][0] = bad["10"]["symmetries_discrete"][0][:12]
    _err(files.read_models_info, _write(tmp_path, "b.json", json.dumps(bad)), '["10"].symmetries_discrete[0]', "16")
    bad = json.loads(MODELS_INFO_JSON)
    del bad["2"]["size_z"]
    _err(files.read_models_info, _write(tmp_path, "c.json", json.dumps(bad)), '["2"].size_z', "missing key")
    bad = json.loads(MODELS_INFO_JSON)
    bad["2"]["symmetries_continuous"][0]["axis"] = [0, 0]
    _err(files.read_models_info, _write(tmp_path, "d.json", json.dumps(bad)), '["2"].symmetries_continuous[0].axis')


def test_test_targets(tmp_path):
    targets = files.read_test_targets(_write(tmp_path, "test_targets_bop19.json", TARGETS_JSON))
    assert targets == [Target(2, 3, 1, 1), Target(2, 0, 5, 2)]
    q = tmp_path / "out.json"
    files.write_test_targets(q, targets)
    assert json.loads(q.read_text()) == json.loads(TARGETS_JSON)
    assert files.read_test_targets(q) == targets
    bad = json.loads(TARGETS_JSON)
    del bad[1]["inst_count"]
    _err(files.read_test_targets, _write(tmp_path, "b.json", json.dumps(bad)), "[1].inst_count", "missing key")


def test_writers_refuse_nan(tmp_path):
    with pytest.raises(CvamInputError, match="cam_t_m2c"):
        files.write_scene_gt(tmp_path / "x.json", {0: [GtPose(1, np.eye(3), np.array([0, np.nan, 1.0]))]})
    assert not (tmp_path / "x.json").exists()


def test_writers_take_records_built_by_hand(tmp_path):
    # SceneCamera/GtInfo/ObjectInfo are what the readers return; the writers take ones built by hand, write the
    # BOP layout (optional keys only where set) and the readers give the same records back.
    K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
    cams = {0: SceneCamera(K=np.eye(3)), 3: SceneCamera(K=K, depth_scale=0.1, R_w2c=np.eye(3), t_w2c=np.array([0, 0, 10.5]))}
    path = tmp_path / "scene_camera.json"
    files.write_scene_camera(path, cams)
    raw = json.loads(path.read_text())
    assert set(raw) == {"0", "3"} and "cam_R_w2c" not in raw["0"] and raw["3"]["cam_t_w2c"] == [0.0, 0.0, 10.5]
    back = files.read_scene_camera(path)
    assert back[0].R_w2c is None and back[0].depth_scale == 1.0 and np.array_equal(back[0].K, np.eye(3))
    assert np.array_equal(back[3].K, K) and back[3].depth_scale == 0.1 and np.array_equal(back[3].R_w2c, np.eye(3))

    infos = {0: [GtInfo(np.zeros(4), np.zeros(4), 0, 0, 0, 0.0),
                 GtInfo(np.array([274.0, 188, 51, 47]), np.array([275.0, 190, 40, 45]), 1883, 1883, 1540, 0.8178)]}
    path = tmp_path / "scene_gt_info.json"
    files.write_scene_gt_info(path, infos)
    assert json.loads(path.read_text())["0"][1]["bbox_obj"] == [274, 188, 51, 47]  # boxes as ints
    back = files.read_scene_gt_info(path)
    for a, b in zip(back[0], infos[0]):
        assert np.array_equal(a.bbox_obj, b.bbox_obj) and np.array_equal(a.bbox_visib, b.bbox_visib)
        assert (a.px_count_all, a.px_count_valid, a.px_count_visib, a.visib_fract) == \
               (b.px_count_all, b.px_count_valid, b.px_count_visib, b.visib_fract)

    objects = {1: ObjectInfo(1, 1.0, np.zeros(3), np.ones(3)),
               2: ObjectInfo(2, 50.0, np.array([-10.0, -10, -20]), np.array([20.0, 20, 40]),
                             symmetries_continuous=((np.array([0.0, 0, 1]), np.zeros(3)),))}
    path = tmp_path / "models_info.json"
    files.write_models_info(path, objects)
    raw = json.loads(path.read_text())
    assert "symmetries_continuous" not in raw["1"] and "symmetries_discrete" not in raw["2"]
    back = files.read_models_info(path)
    for obj_id, o in objects.items():
        b = back[obj_id]
        assert (b.obj_id, b.diameter) == (o.obj_id, o.diameter) and b.is_symmetric == o.is_symmetric
        assert np.array_equal(b.min_xyz, o.min_xyz) and np.array_equal(b.size_xyz, o.size_xyz)
    (axis, offset), = back[2].symmetries_continuous
    assert np.array_equal(axis, [0, 0, 1]) and np.array_equal(offset, [0, 0, 0])
    again = tmp_path / "again.json"
    files.write_models_info(again, back)
    assert again.read_bytes() == path.read_bytes()  # deterministic: the records read back write the same bytes
