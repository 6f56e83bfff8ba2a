"""`cvampose vis`: outlines land where a known pose projects the model; legend, errors, index page; bad input."""

import numpy as np
import pytest

from cvampose.cli import main

K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
W, H = 160, 120
HALF = 20.0
T_GT = np.array([-40.3, 1.7, 600.0])  # off-round, so no pixel centre lies exactly on an edge
T_EST = T_GT + [80.0, 0, 0]


def _cube_vertices():
    return np.array([[x, y, z] for x in (-HALF, HALF) for y in (-HALF, HALF) for z in (-HALF, HALF)], float)


def _write_dataset(root):
    """A 160×120 BOP folder: one cube (obj 1) at identity rotation, T_GT, in test scene 1 image 0 (grey)."""
    from cvampose.bop import files
    from cvampose.bop.images import write_rgb
    from cvampose.bop.models import compute_object_info, save_model_ply
    from cvampose.bop.records import Camera, GtPose, ObjectModel, SceneCamera, TestTarget

    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    model = ObjectModel(obj_id=1, vertices=_cube_vertices(), faces=f,
                        vertex_colors=np.full((8, 3), 180, np.uint8))
    files.write_camera(root / "camera.json", Camera(K=K, width=W, height=H))
    for sub in ("models", "models_eval"):
        save_model_ply(root / sub / "obj_000001.ply", model)
        files.write_models_info(root / sub / "models_info.json", {1: compute_object_info(model)})
    scene = root / "test" / "000001"
    write_rgb(scene / "rgb" / "000000.png", np.full((H, W, 3), 100, np.uint8))
    files.write_scene_camera(scene / "scene_camera.json", {0: SceneCamera(K=K, depth_scale=1.0)})
    files.write_scene_gt(scene / "scene_gt.json", {0: [GtPose(obj_id=1, R_m2c=np.eye(3), t_m2c=T_GT)]})
    files.write_test_targets(root / "test_targets_bop19.json", [TestTarget(1, 0, 1, 1)])
    return root


def _expected_outline(t):
    """The outline band (2 px) of the cube's silhouette at (I, t), from its projected corners alone: pixel
    (u, v) is inside when its centre (u + 0.5, v + 0.5) lies in the convex hull of the 8 projections."""
    import cv2
    from matplotlib.path import Path as MplPath

    from cvampose.eval.overlay import outline

    p = (K @ (_cube_vertices() + t).T).T
    uv = p[:, :2] / p[:, 2:]
    hull = uv[cv2.convexHull(uv.astype(np.float32), returnPoints=False)[:, 0]]
    uu, vv = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    mask = MplPath(hull).contains_points(np.stack([uu.ravel(), vv.ravel()], 1)).reshape(H, W)
    return outline(mask, 2)


@pytest.fixture(scope="module")
def drawn(tmp_path_factory):
    from cvampose.bop.records import PoseEstimate
    from cvampose.bop.results import write_results_csv

    tmp = tmp_path_factory.mktemp("vis")
    root = _write_dataset(tmp / "cubeds")
    csv = tmp / "cvam_cubeds-test.csv"
    write_results_csv(csv, [PoseEstimate(1, 0, 1, 0.8, np.eye(3), T_EST, 0.01),
                            PoseEstimate(1, 0, 1, 0.3, np.eye(3), T_EST + 30, 0.01)])  # lower score: not drawn
    assert main(["vis", str(root), str(csv), "--out", str(tmp / "out"), "--quiet"]) == 0
    return tmp, root, csv


def test_outlines_land_where_the_poses_project(drawn):
    from cvampose.bop.images import read_rgb
    from cvampose.eval.overlay import EST_COLOR, GT_COLOR

    tmp, _, _ = drawn
    img = read_rgb(tmp / "out" / "vis_000001_000000.png")
    assert img.shape[0] > H and img.shape[1] >= W  # the panel is below the image
    region = img[:H, :W]
    for t, color in ((T_EST, EST_COLOR), (T_GT, GT_COLOR)):
        expected = _expected_outline(t)
        got = np.all(region == color, axis=2)
        assert expected.sum() > 80
        # every expected outline pixel is drawn, and nothing else in that colour (the 0.3 estimate is not drawn)
        assert np.array_equal(got, expected), (t, int((got != expected).sum()))
    # elsewhere the image is the dimmed grey (or the white id tag above the estimate)
    other = ~(_expected_outline(T_EST) | _expected_outline(T_GT))
    vals = {tuple(v) for v in region[other].reshape(-1, 3)}
    assert (60, 60, 60) in vals and EST_COLOR not in vals and GT_COLOR not in vals
    # the legend in the panel shows both colours
    panel = img[H:]
    assert np.all(panel == EST_COLOR, axis=2).sum() > 20 and np.all(panel == GT_COLOR, axis=2).sum() > 20


def test_index_page_names_object_and_its_errors(drawn):
    tmp, _, _ = drawn
    page = (tmp / "out" / "index.html").read_text()
    assert "vis_000001_000000.png" in page and "scene 1 image 0" in page
    # a pure 80 mm translation along x: MSSD = |dt| = 80 mm, no rotation error, MSPD = 200·80/580 px (front face)
    assert "obj 1  score 0.80  MSSD 80.0 mm  MSPD 27.6 px  dR 0.0 deg  dt 80.0 mm" in page
    assert "score 0.30" not in page


def test_scene_image_selection_and_bad_input(drawn, tmp_path, capsys):
    tmp, root, csv = drawn
    assert main(["vis", str(root), str(csv), "--out", str(tmp_path / "one"), "--scene", "1", "--image", "0",
                 "--quiet"]) == 0
    assert (tmp_path / "one" / "vis_000001_000000.png").is_file()
    capsys.readouterr()
    assert main(["vis", str(root), str(csv), "--out", str(tmp_path / "x"), "--scene", "1", "--image", "7"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--image" in err and len(err.splitlines()) == 1
    bad = tmp_path / "bad.csv"
    bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,0,1,0.5,1 0 0,0 0 600,0.1\n")
    assert main(["vis", str(root), str(bad), "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err.strip()
    assert "bad.csv" in err and len(err.splitlines()) == 1
    from cvampose.bop.records import PoseEstimate
    from cvampose.bop.results import write_results_csv

    for name, row in (("obj.csv", PoseEstimate(1, 0, 99, 0.5, np.eye(3), T_EST, 0.1)),
                      ("scene.csv", PoseEstimate(4, 0, 1, 0.5, np.eye(3), T_EST, 0.1))):
        write_results_csv(tmp_path / name, [row])
        assert main(["vis", str(root), str(tmp_path / name), "--out", str(tmp_path / "w"), "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert name in err and ("obj_id" in err or "scene_id" in err) and len(err.splitlines()) == 1
    assert main(["vis", str(root), str(csv), "--out", str(tmp_path / "z"), "--image", "0"]) == 2
    assert "--scene" in capsys.readouterr().err


def test_select_images_spreads_and_filters():
    from cvampose.eval.vis import select_images

    keys = [(2, i) for i in range(10)] + [(1, 5)]
    assert select_images(keys, 3) == [(1, 5), (2, 4), (2, 9)]
    assert select_images(keys, 0, scene=2) == [(2, i) for i in range(10)]
    assert select_images(keys, 5, scene=1, image=5) == [(1, 5)]
