"""`cvampose demo --models MESHES`: the user's meshes checked first (one line each; metres, duplicate ids, an
empty mesh stop with one error line), then the demo's stages on them; its run folder predicts a separate dataset
of the same objects, through the CLI and the Predictor. The procedural demo's stages stay what they were."""

import json

import numpy as np
import pytest
import trimesh

from cvampose import cli
from cvampose.demo import calibration, demo, sizes, time_model
from cvampose.demo.demo import DemoSettings, demo_stages

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    """The benchmark's six part-like meshes as a BOP models folder (one continuous symmetry declared)."""
    from conftest import load_benchmark

    return load_benchmark("own_objects").make_models(tmp_path_factory.mktemp("own") / "models")


@pytest.fixture(scope="module")
def models_demo(meshes, tmp_path_factory):
    """``(DEMO_DIR, stdout)`` of one ``cvampose demo --models MESHES --quick``."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("models_demo") / "demo"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert cli.main(["demo", "--models", str(meshes), "--out", str(out), "--quick"]) == 0
    return out, printed.getvalue()


def _one_line_error(capsys, *words: str) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "error" in err, err
    for w in words:
        assert w in err, err
    return err


def test_the_models_demo_checks_the_meshes_then_runs_every_stage(models_demo, meshes):
    out, printed = models_demo
    lines = printed.splitlines()
    first_stage = next(i for i, line in enumerate(lines) if line.startswith("demo size"))
    said = "\n".join(lines[:first_stage])  # before the size and the first stage
    for start in ("meshes: 6 in", "models_info.json: read", "units: millimetres assumed", "vertex colours: 5, 6;",
                  "symmetries declared: obj 4: continuous about [0, 0, 1]", "symmetries suspected"):
        assert f"\n  {start}" in said, start
    summary = json.loads((out / "summary.json").read_text())
    assert summary["size"] == "quick" and summary["dataset"] == str(out / "objects")
    assert summary["models"]["path"] == str(meshes.resolve())
    assert set(summary["models"]["val_score"]) == {"cvam", "lut"}
    checks = json.loads((out / demo.MODEL_CHECKS).read_text())
    assert [m["obj_id"] for m in checks["meshes"]] == [1, 2, 3, 4, 5, 6] and checks["found"][0].startswith("meshes:")
    assert json.loads((out / demo.SIZE_RECORD).read_text())["models"] == str(meshes.resolve())
    info = json.loads((out / "objects" / "models" / "models_info.json").read_text())
    assert sorted(info, key=int) == ["1", "2", "3", "4", "5", "6"] and info["4"]["symmetries_continuous"]
    assert (out / "run" / "report" / "report.md").is_file()
    assert "val AR_MSSD / AR_MSPD: CVAM-Pose" in printed


def test_the_run_predicts_a_separate_dataset_of_the_same_objects(models_demo, meshes, tmp_path):
    from cvampose import Predictor
    from cvampose.bop.dataset import BopDataset
    from cvampose.bop.detections import read_detections
    from cvampose.bop.images import read_rgb
    from cvampose.bop.results import read_results_csv

    out, _ = models_demo
    other = tmp_path / "own"
    assert cli.main(["synth", str(other), "--models", str(meshes), "--preset", "tiny", "--seed", "5",
                     "--train-images", "0", "--quiet"]) == 0
    det = other / "detections" / "synth-detector_test.json"
    csv = tmp_path / "cvam_own-test.csv"
    assert cli.main(["predict", str(out / "run"), str(other), "--detections", str(det), "--out", str(csv),
                     "--quiet"]) == 0
    estimates = read_results_csv(csv)
    assert estimates and {e.obj_id for e in estimates} <= {1, 2, 3, 4, 5, 6}
    assert cli.main(["evaluate", str(other), str(csv), "--out", str(tmp_path / "cvam.json"), "--quiet"]) == 0
    assert 0.0 <= json.loads((tmp_path / "cvam.json").read_text())["AR"] <= 1.0
    data, dets = BopDataset(other, split="test"), read_detections(det)
    scene, im = dets[0].scene_id, dets[0].im_id
    boxes = [{"obj_id": d.obj_id, "bbox": d.bbox_xywh, "score": d.score}
             for d in dets if (d.scene_id, d.im_id) == (scene, im)]
    poses = Predictor.from_run(out / "run", device="cpu").predict(read_rgb(data.rgb_path(scene, im)), boxes,
                                                                  data.annotations(scene, im).camera.K)
    assert len(poses) == len(boxes)
    for pose in poses:
        assert np.allclose(pose["R"] @ pose["R"].T, np.eye(3), atol=1e-6) and pose["t"][2] > 0


def test_a_demo_folder_of_other_objects_is_one_line(models_demo, meshes, tmp_path, capsys):
    out, _ = models_demo
    stamp = (out / "summary.json").stat().st_mtime_ns
    assert cli.main(["demo", "--out", str(out), "--quick"]) == 2  # no --models on a folder of meshes
    _one_line_error(capsys, "--models", str(meshes.resolve()))
    assert (out / "summary.json").stat().st_mtime_ns == stamp
    procedural = tmp_path / "d"
    (procedural).mkdir()
    (procedural / demo.SIZE_RECORD).write_text(json.dumps({"size": "quick"}))
    assert cli.main(["demo", "--models", str(meshes), "--out", str(procedural), "--quick"]) == 2
    _one_line_error(capsys, "procedural objects")


def test_the_ablations_of_a_models_demo_use_its_meshes(models_demo, meshes):
    from cvampose.demo.ablate import _demo_size_settings, plan_ablation

    out, _ = models_demo
    settings = _demo_size_settings(out)
    assert settings.models == str(meshes.resolve()) and settings.dataset_name() == "objects"
    plan = plan_ablation("alpha", out, None, settings)
    synth = next(s for s in plan.stages if s.name == "synth")
    assert synth.argv[-2:] == ["--models", str(meshes.resolve())]
    assert all(str(out / "synlmo") not in " ".join(s.argv) for s in plan.stages)


@pytest.mark.parametrize("case", ["metres", "duplicate ids", "no triangles"])
def test_meshes_that_cannot_work_stop_the_demo_with_one_line_before_anything_is_written(tmp_path, capsys, case):
    folder = tmp_path / "meshes"
    folder.mkdir()
    if case == "metres":
        trimesh.creation.box((0.09, 0.04, 0.02)).export(folder / "part.ply")
        words = ("part.ply", "diameter", "metres")
    elif case == "duplicate ids":
        trimesh.creation.box((90, 40, 20)).export(folder / "obj_000001.ply")
        trimesh.creation.box((60, 40, 20)).export(folder / "obj_000001.obj")
        words = ("obj_000001.obj", "duplicate obj_id 1")
    else:
        (folder / "cloud.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float "
                                          "y\nproperty float z\nelement face 0\nproperty list uchar int vertex_indices\n"
                                          "end_header\n0 0 0\n10 0 0\n0 10 0\n")
        words = ("cloud.ply",)
    out = tmp_path / "demo"
    assert cli.main(["demo", "--models", str(folder), "--out", str(out), "--quick"]) == 2
    _one_line_error(capsys, *words)
    assert not out.exists()


def test_without_models_info_the_sizes_are_planned_on_the_meshes(tmp_path, monkeypatch, capsys):
    folder = tmp_path / "plain"
    folder.mkdir()
    for k, size in enumerate(((90, 40, 20), (60, 50, 30), (40, 40, 120))):
        trimesh.creation.box(size).export(folder / f"part_{k}.obj")
    seen = {}

    def fake_calibrate(*args, **kwargs):
        seen.update(kwargs)
        return dict(time_model.REFERENCE_RUNS["1x"]["calibration"], seconds=20.0, others_busy_cores=0.0)

    monkeypatch.setattr(calibration, "calibrate", fake_calibrate)
    monkeypatch.setattr(demo, "run_demo", lambda out, settings, sizing=None: seen.update(settings=settings) or
                        {"cvam": {k: 0.0 for k in demo.METRIC_KEYS}, "lut": {k: 0.0 for k in demo.METRIC_KEYS},
                         "total_seconds": 1.0, "report": "r", "size": sizing["size"],
                         "predicted_minutes": sizing["predicted_minutes"]})
    out = tmp_path / "d"
    assert cli.main(["demo", "--models", str(folder), "--out", str(out), "--minutes", "20"]) == 0
    printed = capsys.readouterr().out
    assert "  models_info.json: none, computed from the meshes" in printed
    assert "ids 1, 2, 3 (1..N in file-name order)" in printed
    assert seen["models_dir"] == str(folder.resolve())  # the calibration renders the user's meshes
    assert seen["settings"].models == str(folder.resolve()) and seen["settings"].dataset_name() == "objects"
    record = json.loads((out / demo.SIZE_RECORD).read_text())
    cal = record["calibration"]
    three = time_model.predict_ladder(cal, crop_share=sizes.crop_share(3))
    assert record["ladder_predicted_minutes"]["1x"] == pytest.approx(three["1x"]["total"] / 60, abs=0.01)
    eight = time_model.predict_ladder(cal)
    assert three["1x"]["stages"]["train-cvae"] < eight["1x"]["stages"]["train-cvae"]  # 3 of 8 objects' crops
    assert sizes.crop_share(3) == 3 / 8 and sizes.crop_share(30) == 1.0


def test_the_procedural_demo_stages_are_unchanged(tmp_path):
    stages = {s.name: s.argv for s in demo_stages(tmp_path, DemoSettings())}
    assert stages["synth"] == ["synth", str(tmp_path / "synlmo"), "--preset", "demo", "--seed", "0",
                               "--train-images", "2500"]
    assert stages["predict-cvam"][:2] == ["predict", str(tmp_path / "run")]
    assert str(tmp_path / "run" / "results" / "cvam_synlmo-test.csv") in stages["predict-cvam"]
    assert DemoSettings().size_name() == "1x" and DemoSettings.quick().size_name() == "quick"
    assert DemoSettings(models="/m").size_name() == "1x" and DemoSettings(models="/m").dataset_name() == "objects"


def test_a_models_demo_without_its_size_record_is_read_from_its_stages(tmp_path):
    out = tmp_path / "old"
    out.mkdir()
    argv = ["synth", str(out / "objects"), "--preset", "demo", "--seed", "0", "--train-images", "2500",
            "--models", "/meshes"]
    (out / "stages.json").write_text(json.dumps({"stages": {"synth": {"argv": argv, "seconds": 90.0}}}))
    record = demo.read_size_record(out)
    assert record["size"] == "1x" and record["models"] == "/meshes"
