"""Dataset conventions (`cvampose.bop.conventions`) and every stage on T-LESS-, YCB-V- and ITODD-shaped folders.

The shaped folders (conftest ``shaped_datasets``) are one tiny synthetic test split renamed and padded: T-LESS
(camera_primesense.json, test_primesense/, 720x540), YCB-V (camera_uw.json, scenes 48 and 49), ITODD (grey
gray/*.tif images, .tif depth, 1280x960, VSD delta 5 mm). The expected ARs are what the BOP toolkit's
``eval_bop19_pose.py`` (thodan/bop_toolkit at cea62d6, vispy renderer) printed for the same folders and CSVs
(``perturbed_estimates``); the models_eval/ folders it read were padded with copies for the dataset's other
object ids, which no estimate refers to.
"""

from __future__ import annotations

import json
import logging

import pytest

from conftest import perturbed_estimates
from cvampose import cli
from cvampose.bop import conventions as cv
from cvampose.bop.dataset import BopDataset
from cvampose.bop.results import results_name_parts, write_results_csv
from test_predict_cli import make_run

# (AR_VSD, AR_MSSD, AR_MSPD, AR) of eval_bop19_pose.py on pert_{name}-test.csv
TOOLKIT = {
    "tless": (0.1526190476190476, 0.48809523809523814, 0.5142857142857143, 0.38500000000000006),
    "ycbv": (0.1492857142857143, 0.48809523809523814, 0.4738095238095238, 0.37039682539682534),
    "itodd": (0.15547619047619046, 0.48809523809523814, 0.6928571428571428, 0.4454761904761904),
}


def test_table_facts():
    assert set(cv.DATASETS) == {"lm", "lmo", "tless", "itodd", "hb", "icbin", "tudl", "tyol", "ruapc", "icmi",
                                "ycbv", "hope", "hopev2", "handal"}
    t = cv.DATASETS["tless"]
    assert t.camera_file == "camera_primesense.json" and t.resolve_split("test") == "test_primesense"
    assert t.resolve_split("test_kinect") == "test_kinect" and t.resolve_split("train_pbr") == "train_pbr"
    assert t.folder("test_primesense").size_wh == (720, 540) and t.obj_ids == tuple(range(1, 31))
    assert cv.DATASETS["hb"].camera_file == "camera_primesense.json" and cv.DATASETS["hb"].resolve_split("val") == "val_primesense"
    assert cv.DATASETS["ycbv"].camera_file == "camera_uw.json" and cv.DATASETS["ycbv"].resolve_split("test") == "test"
    assert cv.DATASETS["ycbv"].resolve_split("train") == "train_real"
    it = cv.DATASETS["itodd"]
    assert it.vsd_delta == 5.0 and all(c.vsd_delta == 15.0 for n, c in cv.DATASETS.items() if n != "itodd")
    assert (it.folder("test").modality, it.folder("test").image_ext, it.folder("test").depth_ext) == ("gray", ".tif", ".tif")
    assert it.folder("train_pbr").image_ext == ".jpg" and cv.DATASETS["handal"].folder("test").image_ext == ".jpg"
    assert cv.DATASETS["lmo"].obj_ids == (1, 5, 6, 8, 9, 10, 11, 12)
    # results file names as the toolkit reads them
    assert t.results_split("test_primesense") == "test" and t.results_split("test_kinect") == "test-kinect"
    assert cv.DATASETS["lmo"].results_split("train_pbr") == "train-pbr"


def test_unknown_name_falls_back_and_says_so_once(caplog):
    with caplog.at_level(logging.WARNING, logger="cvampose"):
        a, b = cv.conventions_for("mydata-x1"), cv.conventions_for("mydata-x1")
    assert not a.known and a.camera_file == "camera.json" and a.vsd_delta == 15.0 and b.resolve_split("test") == "test"
    assert len([r for r in caplog.records if "mydata-x1" in r.getMessage()]) == 1


@pytest.mark.parametrize("name, parts", [
    ("cvam_tless-test.csv", ("tless", "test", None, "cvam_tless-test")),
    ("/x/my-method_tless-test-kinect.csv", ("tless", "test", "kinect", "my-method_tless-test-kinect")),
    ("m_ycbv-test_1a2b.csv", ("ycbv", "test", None, "m_ycbv-test_1a2b")),
])
def test_results_name_parts(name, parts):
    p = results_name_parts(name)
    assert (p.dataset, p.split, p.split_type, p.result_name) == parts
    assert results_name_parts("results.csv") is None and results_name_parts("a_b.csv") is None


@pytest.mark.parametrize("kind", ["tless", "ycbv", "itodd"])
def test_inspect_counts(shaped_datasets, kind, capsys):
    root = shaped_datasets[kind]
    assert cli.main(["inspect", str(root), "--json", "--quiet"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["ok"] and r["dataset_name"] == kind and r["n_images"] == 6 and r["n_instances"] == 48
    assert r["n_scenes"] == (2 if kind == "ycbv" else 1) and r["targets"]["n_targets"] == 42
    assert r["split"] == ("test_primesense" if kind == "tless" else "test")
    assert r["conventions"]["vsd_delta"] == (5.0 if kind == "itodd" else 15.0)
    assert tuple(r["conventions"]["image_size"]) == {"tless": (720, 540), "ycbv": (640, 480), "itodd": (1280, 960)}[kind]


def test_explicit_split_folder_and_grey_images(shaped_datasets):
    ds = BopDataset(shaped_datasets["tless"], "test_primesense")
    assert ds.split == "test_primesense" and ds.camera.width == 720
    it = BopDataset(shaped_datasets["itodd"], "test")
    assert it.rgb_path(1, 0).suffix == ".tif" and it.rgb_path(1, 0).parent.name == "gray"
    assert it.depth_path(1, 0).suffix == ".tif"
    from cvampose.bop.images import read_depth, read_rgb

    assert read_rgb(it.rgb_path(1, 0)).shape == (960, 1280, 3)
    assert read_depth(it.depth_path(1, 0), 0.1).max() > 300


@pytest.mark.parametrize("kind", ["tless", "ycbv", "itodd"])
def test_predict_runs_and_names_the_csv(shaped_datasets, kind, tmp_path, capsys):
    root = shaped_datasets[kind]
    run = make_run(tmp_path / "run", tmp_path / "store")
    out = tmp_path / "results"
    out.mkdir()
    argv = ["predict", str(run), str(root), "--detections",
            str(root / "detections" / "synth-detector_test.json"), "--out", str(out) + "/", "--quiet", "--device", "cpu"]
    assert cli.main(argv) == 0
    csv = out / f"cvam_{kind}-test.csv"
    assert csv.is_file() and len(csv.read_text().splitlines()) > 1


@pytest.mark.parametrize("kind", ["tless", "ycbv", "itodd"])
def test_evaluate_agrees_with_the_toolkit(shaped_datasets, kind, tmp_path, capsys):
    root = shaped_datasets[kind]
    csv = tmp_path / f"pert_{kind}-test.csv"
    write_results_csv(csv, perturbed_estimates(BopDataset(root, "test")))
    out = tmp_path / "eval.json"
    assert cli.main(["evaluate", str(root), str(csv), "--quiet", "--workers", "1", "--out", str(out),
                     "--eval-dir", str(tmp_path / "eval")]) == 0
    r = json.loads(out.read_text())
    assert r["split"] == ("test_primesense" if kind == "tless" else "test")
    assert r["settings"]["vsd_delta"] == (5.0 if kind == "itodd" else 15.0)
    ours = (r["AR_VSD"], r["AR_MSSD"], r["AR_MSPD"], r["AR"])
    for a, b in zip(ours, TOOLKIT[kind]):
        assert a == pytest.approx(b, abs=0.005)
    scores = json.loads((tmp_path / "eval" / f"pert_{kind}-test" / "scores_bop19.json").read_text())
    assert scores == {"bop19_average_recall": r["AR"], "bop19_average_recall_vsd": r["AR_VSD"],
                      "bop19_average_recall_mssd": r["AR_MSSD"], "bop19_average_recall_mspd": r["AR_MSPD"],
                      "bop19_average_time_per_image": 0.25}


def test_results_name_must_match_the_dataset(shaped_datasets, tmp_path, capsys):
    root = shaped_datasets["ycbv"]
    csv = tmp_path / "cvam_lmo-test.csv"
    write_results_csv(csv, perturbed_estimates(BopDataset(root, "test"))[:3])
    assert cli.main(["evaluate", str(root), str(csv), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(csv) in err[0] and "file name" in err[0] and "'lmo'" in err[0] and "'ycbv'" in err[0]
    assert cli.main(["evaluate", str(root), str(csv), "--quiet", "--dataset-name", "ycbv"]) == 2
    capsys.readouterr()
    # a folder with another name takes the conventions from the CSV's name (tless: camera_primesense.json)
    other = tmp_path / "copy_of_data"
    import shutil

    shutil.copytree(shaped_datasets["tless"], other)
    csv = tmp_path / "cvam_tless-test.csv"
    write_results_csv(csv, perturbed_estimates(BopDataset(other, "test", dataset_name="tless"))[:3])
    out = tmp_path / "e.json"
    assert cli.main(["evaluate", str(other), str(csv), "--quiet", "--workers", "1", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["dataset_name"] == "tless" and r["split"] == "test_primesense" and r["settings"]["image_width"] == 720


@pytest.mark.parametrize("kind", ["tless", "itodd"])
def test_preprocess_crops_the_default_test_folder(shaped_datasets, kind, tmp_path, capsys):
    import numpy as np

    root = shaped_datasets[kind]
    store = tmp_path / "store"
    argv = ["preprocess", str(root), "--split", "test", "--detections",
            str(root / "detections" / "synth-detector_test.json"), "--out", str(store), "--size", "16",
            "--workers", "1", "--quiet"]
    assert cli.main(argv) == 0
    man = json.loads((store / "test" / "manifest.json").read_text())
    assert man["source"]["split"] == ("test_primesense" if kind == "tless" else "test") and man["count"] > 30
    x = np.load(store / "test" / "inputs.npy")
    assert x.shape[1:] == (16, 16, 3) and x.max() > 0
    if kind == "itodd":  # grey images become three equal channels
        assert np.array_equal(x[..., 0], x[..., 1]) and np.array_equal(x[..., 0], x[..., 2])


def test_predict_paper_protocol_keeps_the_first_confident_detection(shaped_datasets, tmp_path):
    from cvampose.bop.detections import read_detections
    from cvampose.bop.results import read_results_csv
    from cvampose.eval.paper import first_confident_detections

    root = shaped_datasets["tless"]
    det = root / "detections" / "synth-detector_test.json"
    run = make_run(tmp_path / "run", tmp_path / "store")
    csv = tmp_path / "paper.csv"
    assert cli.main(["predict", str(run), str(root), "--detections", str(det), "--out", str(csv),
                     "--quiet", "--device", "cpu", "--protocol", "paper"]) == 0
    rows = read_results_csv(csv)
    ds = BopDataset(root, "test")
    keep = first_confident_detections(read_detections(det), ds.test_targets())
    want = {k for k in keep if k[2] in (1, 5)}  # the run's objects
    assert {(e.scene_id, e.im_id, e.obj_id) for e in rows} == want and len(rows) == len(want)
    assert all(e.score > 0.9 for e in rows)
