"""`cvampose report`: page + PNGs + summary.json from small fake evaluations; MAE hand-checked; gaps stated."""

import json

import numpy as np
import pytest

from cvampose.cli import main
from test_predict_cli import K, make_dataset, make_run


def _proj(t):
    p = K @ np.asarray(t, float)
    return p[:2] / p[2]


def _fake_eval(ar):
    return {"AR": ar, "AR_VSD": ar - 0.1, "AR_MSSD": ar, "AR_MSPD": ar + 0.1, "n_targets": 4, "n_estimates": 3,
            "protocol": "bop", "per_object": {"1": {"AR": ar, "AR_VSD": ar, "AR_MSSD": ar, "AR_MSPD": ar, "n_targets": 2}}}


@pytest.fixture(scope="module")
def run_with_results(tmp_path_factory):
    from cvampose.bop.dataset import BopDataset
    from cvampose.bop.records import PoseEstimate
    from cvampose.bop.results import write_results_csv
    from cvampose.data.store import empty_meta

    tmp = tmp_path_factory.mktemp("rep")
    root, _ = make_dataset(tmp / "tinyds")
    run = make_run(tmp / "run", tmp / "store")
    ds = BopDataset(root, "test")
    cvam, lut = [], []
    for scene, im in ds.images():
        for g in ds.annotations(scene, im).gts:
            if g.obj_id == 6:
                continue  # a target without estimate
            dz = 10.0 if (im, g.obj_id) == (0, 1) else 0.0
            cvam.append(PoseEstimate(scene, im, g.obj_id, 0.9, g.R_m2c, g.t_m2c + [0, 0, dz], 0.01))
            lut.append(PoseEstimate(scene, im, g.obj_id, 0.9, g.R_m2c, g.t_m2c + [5.0, 0, 0], 0.01))
    write_results_csv(run / "results" / "cvam_tinyds-test.csv", cvam)
    write_results_csv(run / "results" / "lut_tinyds-test.csv", lut)
    (run / "eval").mkdir()
    (run / "eval" / "cvam.json").write_text(json.dumps(_fake_eval(0.6)))
    (run / "eval" / "lut.json").write_text(json.dumps(_fake_eval(0.4)))
    # a val store with targets for the reconstruction grid
    val = tmp / "store" / "val"
    val.mkdir(parents=True)
    rng = np.random.default_rng(0)
    np.save(val / "inputs.npy", rng.integers(0, 255, (3, 16, 16, 3), dtype=np.uint8))
    np.save(val / "targets.npy", rng.integers(0, 255, (3, 16, 16, 3), dtype=np.uint8))
    meta = empty_meta(3)
    meta["obj_id"][:] = [1, 5, 1]
    meta["label"][:] = [0, 1, 0]
    np.savez(val / "meta.npz", **meta)
    (val / "manifest.json").write_text(json.dumps({"objects": [1, 5], "size": 16, "count": 3, "border": "pad"}))
    return tmp, root, run, ds


def test_report_page_pngs_and_hand_checked_mae(run_with_results):
    tmp, root, run, ds = run_with_results
    assert main(["report", str(run), str(root), "--quiet"]) == 0
    rep = run / "report"
    page = (rep / "report.md").read_text()
    for png in ("mspd_recall_vs_visibility.png", "centre_error_vs_visibility.png", "reconstructions_val.png"):
        assert (rep / png).is_file() and (rep / png).stat().st_size > 1000
        assert f"({png})" in page
    overlays = sorted(rep.glob("overlay_*.png"))
    assert len(overlays) == 4  # 2 images × 2 methods
    from cvampose.bop.images import read_rgb
    from cvampose.eval.overlay import EST_COLOR, GT_COLOR

    panel = read_rgb(overlays[0])[120:]  # the legend panel below the 160×120 image
    assert np.all(panel == EST_COLOR, axis=2).sum() > 20 and np.all(panel == GT_COLOR, axis=2).sum() > 20
    assert "CVAM-Pose AR_VSD" in page and "| **mean** | 0.500 | 0.600 | 0.700 | 0.600 |" in page
    assert "`bop`" in page
    summary = json.loads((rep / "summary.json").read_text())
    assert summary["ar"]["cvam"]["AR"] == 0.6 and summary["ar"]["lut"]["AR"] == 0.4
    cv, lu = summary["mae"]["cvam"]["overall"], summary["mae"]["lut"]["overall"]
    # targets: (im0, obj1) (im0, obj5) (im1, obj1) (im1, obj6, no estimate) → 3 matched of 4
    assert cv["n_targets"] == 4 and cv["n_matched"] == 3
    assert cv["distance_mm"] == pytest.approx(10.0 / 3)
    gt01 = np.array([-80.0, 0, 600])
    assert cv["centre_px"] == pytest.approx(np.linalg.norm(_proj(gt01 + [0, 0, 10]) - _proj(gt01)) / 3)
    # LUT: 5 mm along x at depths 600, 500, 700 → 200·5/z px each, no distance error
    assert lu["distance_mm"] == pytest.approx(0.0)
    assert lu["centre_px"] == pytest.approx(np.mean([200 * 5 / 600, 200 * 5 / 500, 200 * 5 / 700]))
    assert lu["centre_y_px"] == pytest.approx(0.0)
    # visibility bins: obj 1 targets at 1.0 (bin 9), obj 5 / 6 at 0.5 (bin 5); the miss counts as wrong
    rec = summary["mspd_recall_by_visibility"]["CVAM-Pose"]
    assert rec["50-60%"]["n"] == 2 and rec["90-100%"]["n"] == 2
    assert rec["50-60%"]["median_recall"] == pytest.approx(0.5)


def test_report_uses_eval_target_records(run_with_results, tmp_path):
    tmp, root, run, ds = run_with_results
    ev = _fake_eval(0.6)
    t_gt, t_est = [0, 0, 500.0], [3.0, 4.0, 520.0]
    ev["targets"] = [{"scene_id": 2, "im_id": 0, "obj_id": 5, "gt_idx": 1, "visib_fract": 0.35, "est_index": 1,
                      "mspd": 4.0, "t_gt": t_gt, "t_est": t_est, "centre_gt": [80.0, 60.0], "centre_est": [83.0, 64.0]},
                     {"scene_id": 2, "im_id": 1, "obj_id": 6, "gt_idx": 1, "visib_fract": 0.35, "est_index": None,
                      "mspd": None, "t_gt": t_gt, "t_est": None, "centre_gt": [1.0, 1.0], "centre_est": None}]
    ev["settings"] = {"image_width": 160}
    (run / "eval" / "cvam.json").write_text(json.dumps(ev))
    try:
        assert main(["report", str(run), str(root), "--out", str(tmp_path / "r"), "--quiet"]) == 0
    finally:
        (run / "eval" / "cvam.json").write_text(json.dumps(_fake_eval(0.6)))
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    o = s["mae"]["cvam"]["overall"]
    assert o["n_targets"] == 2 and o["n_matched"] == 1
    assert o["centre_px"] == pytest.approx(5.0) and o["distance_mm"] == pytest.approx(20.0)
    # mspd 4 px at width 160 → 16 px at 640: correct from threshold 17 on → 34 of 50 thresholds, half the bin
    rec = s["mspd_recall_by_visibility"]["CVAM-Pose"]["30-40%"]
    assert rec["n"] == 2


def test_report_states_missing_pieces(tmp_path):
    run = tmp_path / "emptyrun"
    run.mkdir()
    assert main(["report", str(run), "--quiet"]) == 0
    page = (run / "report" / "report.md").read_text()
    assert "Not available" in page and "cvam.json" in page and "lut.json" in page and "config.json" in page
    s = json.loads((run / "report" / "summary.json").read_text())
    assert len(s["missing"]) >= 3


def test_report_missing_run_is_input_error(tmp_path, capsys):
    assert main(["report", str(tmp_path / "nope")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_reconstruction_mosaic_puts_each_crop_in_its_tile():
    from cvampose.eval.plots import reconstruction_mosaic

    rng = np.random.default_rng(3)
    a, b = (rng.integers(0, 200, (3, 5, 5, 3), dtype=np.uint8) for _ in range(2))
    m = reconstruction_mosaic([a, b], gap=2)
    assert m.shape == (3 * 7 - 2, 2 * 7 - 2, 3) and m.dtype == np.uint8
    for i in range(3):
        np.testing.assert_array_equal(m[7 * i:7 * i + 5, 0:5], a[i])  # row i, column 0: input i
        np.testing.assert_array_equal(m[7 * i:7 * i + 5, 7:12], b[i])  # row i, column 1: output i
    assert (m[5:7] == 255).all() and (m[:, 5:7] == 255).all()  # white gaps between tiles


def test_report_names_the_objects_whose_val_score_is_low(run_with_results, tmp_path):
    from cvampose.eval.report import low_objects

    tmp, root, run, ds = run_with_results
    path = run / "heads" / "config.json"
    before = path.read_text()

    def score(ar1, ar5):
        per = {"1": {"AR_MSSD": ar1, "AR_MSPD": ar1, "AR_MSSD_MSPD": ar1, "crops": 30},
               "5": {"AR_MSSD": ar5, "AR_MSPD": ar5, "AR_MSSD_MSPD": ar5, "crops": 10}}
        mean = (30 * ar1 + 10 * ar5) / 40
        return {"AR_MSSD": mean, "AR_MSPD": mean, "AR_MSSD_MSPD": mean, "crops": 40, "per_object": per}

    assert low_objects({"cvam": score(0.5, 0.2)}) == [(5, 0.2)]  # under 60 % of all objects' 0.425
    assert low_objects({"cvam": score(0.3, 0.2)}) == []  # within 60 % of 0.275 and over the floor
    assert low_objects({"cvam": score(0.09, 0.09)}) == [(1, 0.09), (5, 0.09)]  # under the floor: all of them
    assert low_objects({"cvam": {"AR_MSSD_MSPD": 0.3}}) == []  # heads from before the per-object score
    config = json.loads(before)
    config["val_score"] = {"cvam": score(0.5, 0.2), "lut": score(0.3, 0.1)}
    path.write_text(json.dumps(config))
    try:
        assert main(["report", str(run), str(root), "--out", str(tmp_path / "r"), "--quiet"]) == 0
    finally:
        path.write_text(before)
    page = (tmp_path / "r" / "report.md").read_text()
    assert "| 5 | 10 | 0.200 | 0.200 | 0.100 | 0.100 |" in page
    colours = ds.load_model(5).vertex_colors
    plain = colours is None or len(np.unique(colours, axis=0)) == 1
    assert f"object 5 (0.20, {'plain colour' if plain else 'vertex-coloured'}, " in page
    assert "**Low val score**" in page and "object 1 (" not in page and "look alike" in page
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["val_low_objects"] == [5]
