"""The demo's sizes: the ladder, choosing a size by the predicted minutes, the time model, the calibration
(on its quick path), the summary's new keys and resuming the recorded size."""

import json
import math
import random
from pathlib import Path

import numpy as np
import pytest

from conftest import within
from cvampose import cli
from cvampose.demo import calibration, demo, sizes, time_model
from cvampose.demo.sizes import SIZES, choose_size, size_named
from cvampose.demo.time_model import predict_ladder, predict_seconds
from cvampose.errors import CvamInputError


def _one_line_error(capsys, flag: str) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and flag in err, err
    return err


def test_the_ladder_doubles_the_training_images_at_the_same_epochs():
    assert [s.name for s in SIZES] == ["1x", "2x", "4x", "8x", "16x"]
    assert SIZES[0].train_images == demo.DemoSettings().train_images == 2500  # 1x is today's demo
    epochs = demo.DemoSettings().cvae_epochs()
    assert SIZES[0].crop_steps(epochs) == 16001 * epochs  # the 1x demo's 16,001 training crops
    for a, b in zip(SIZES, SIZES[1:]):
        assert b.train_images == 2 * a.train_images
        assert b.crop_steps(epochs) == pytest.approx(2 * a.crop_steps(epochs), abs=1)
    for s in SIZES:
        assert demo.DemoSettings.for_size(s.name).train_images == s.train_images
        assert demo.DemoSettings.for_size(s.name).size_name() == s.name
    assert demo.DemoSettings.quick().size_name() == sizes.QUICK
    assert demo.DemoSettings(train_images=1250).size_name() is None  # accuracy_budget's 0.5x: no rung


def test_size_names_parse():
    assert size_named("4x") is size_named("4X") is size_named("4") is size_named(" 4x ") is SIZES[2]
    with pytest.raises(CvamInputError, match="--size.*unknown size '3x'.*1x, 2x, 4x, 8x, 16x"):
        size_named("3x")


def test_an_unknown_size_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "d"
    assert cli.main(["demo", "--out", str(out), "--size", "3x"]) == 2
    assert "unknown size" in _one_line_error(capsys, "--size")
    assert cli.main(["demo", "--out", str(out), "--size", "2x", "--quick"]) == 2
    _one_line_error(capsys, "--size")
    assert cli.main(["demo", "--out", str(out), "--minutes", "0"]) == 2
    _one_line_error(capsys, "--minutes")
    assert not out.exists()


def test_help_lists_the_sizes_with_their_crop_steps(capsys):
    with pytest.raises(SystemExit):
        cli.main(["demo", "--help"])
    text = capsys.readouterr().out
    for s in SIZES:
        assert f"{s.name}  {s.train_images:>6,} training images" in text
    assert "~48k CVAE crop-steps" in text and "~768k CVAE crop-steps" in text


def test_choose_size_takes_the_largest_that_fits_else_the_smallest():
    minutes = {"1x": 4.0, "2x": 8.5, "4x": 17.0, "8x": 35.0, "16x": 70.0}
    size, note = choose_size(minutes, 20)
    assert size.name == "4x" and "largest" in note and "17.0 of 18.0 min" in note
    assert choose_size(minutes, 19.0)[0].name == "4x"  # 17.0 of 17.1 minutes: fits, with the headroom
    assert choose_size(minutes, 18.0)[0].name == "2x"  # 17 minutes predicted is too close to 18
    assert choose_size(minutes, 1000)[0].name == "16x"
    size, note = choose_size(minutes, 3)
    assert size.name == "1x" and "no size" in note and "smallest" in note


@pytest.mark.parametrize("name", sorted(time_model.REFERENCE_RUNS))
def test_the_time_model_predicts_its_reference_runs(name):
    run = time_model.REFERENCE_RUNS[name]
    predicted = predict_seconds(run["train_images"], run["calibration"], cvae_epochs=run["cvae_epochs"],
                                head_epochs=run["head_epochs"], refine=False)  # the recipe when it ran
    assert set(predicted["stages"]) == set(run["stage_seconds"]) == set(time_model.STAGES)
    assert predicted["total"] == pytest.approx(sum(run["stage_seconds"].values()), rel=0.05)  # the goal: 15 %
    for stage in time_model.TAIL:  # the fixed tail of the 1x run, scaled by the machine's speed
        if name == "1x":
            assert predicted["stages"][stage] == pytest.approx(run["stage_seconds"][stage], abs=0.1)


def test_the_time_model_constants_are_its_data_file():
    """The fitted constants and the runs they were fitted on are package data beside the module (shipped:
    pyproject's package-data), each run with its command, recipe and machine; the model on them predicts the
    ladder it predicted when they were Python literals (the 1x reference's calibration, 3 CVAE and 30 head
    epochs)."""
    path = time_model.CONSTANTS_FILE
    assert path.parent == Path(time_model.__file__).resolve().parent and path.suffix == ".json"
    data = json.loads(path.read_text(encoding="utf-8"))
    assert data["reference_runs"] == time_model.REFERENCE_RUNS and time_model.REFERENCE is time_model.REFERENCE_RUNS["1x"]
    assert (data["stage_factors"], data["stage_fixed_s"]) == (time_model.STAGE_FACTORS, time_model.STAGE_FIXED_S)
    for run in data["reference_runs"].values():
        assert {"command", "recipe", "machine", "train_images", "stage_seconds", "calibration"} <= set(run)
        assert set(run["stage_seconds"]) == set(time_model.STAGES)
    pyproject = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text(encoding="utf-8")
    assert '"cvampose.demo" = ["*.json"]' in pyproject
    cal = time_model.REFERENCE["calibration"]
    totals = {s.name: predict_seconds(s.train_images, cal, cvae_epochs=3, head_epochs=30, refine=False)["total"]
              for s in SIZES}
    assert totals == {"1x": 565.5, "2x": 1034.7, "4x": 1973.2, "8x": 3850.3, "16x": 7604.5}


def test_the_time_model_counts_the_refinement():
    """A refining recipe's demo: each predict stage adds the test detections' refinement over the workers
    (the same at every size: one test split), and the unrefined predict and evaluate stages are the
    plain ones' seconds again."""
    cal = time_model.REFERENCE["calibration"]
    plain = predict_seconds(2500, cal, refine=False)["stages"]
    refined = predict_seconds(2500, cal, refine=True)["stages"]
    assert set(refined) == set(plain) | set(time_model.UNREFINED_STAGES)
    assert list(refined)[-1] == "report"  # in the order the demo runs them
    detections = time_model.TEST_CROPS * time_model.DETECTIONS_PER_TEST_CROP
    for method in ("cvam", "lut"):
        added = refined[f"predict-{method}"] - plain[f"predict-{method}"]
        expected = detections * time_model.REFINE["s_per_detection"][method] / cal["crop_workers"] \
            + time_model.REFINE["fixed_s"]
        assert added == pytest.approx(expected * time_model.machine_speed(cal), abs=0.2)
        assert refined[f"predict-{method}-unrefined"] == plain[f"predict-{method}"]
        assert refined[f"evaluate-{method}-unrefined"] == plain[f"evaluate-{method}"]
    assert predict_seconds(2500, cal)["stages"] == refined  # the cpu recipe refines
    assert set(predict_seconds(2500, cal, "paper")["stages"]) == set(time_model.STAGES)  # the paper does not
    bigger = predict_seconds(20000, cal, refine=True)["stages"]
    assert bigger["predict-cvam"] == refined["predict-cvam"]


def test_the_time_model_grows_with_the_size():
    cal = time_model.REFERENCE["calibration"]
    one = predict_seconds(2500, cal)
    ladder = predict_ladder(cal)
    totals = [ladder[s.name]["total"] for s in SIZES]
    assert all(b > a for a, b in zip(totals, totals[1:]))
    fixed = time_model.fixed_seconds(cal)
    assert all(0 < f < 60 for f in fixed.values())
    # at fixed head epochs (the recipe's rotation cap rises to its min_steps at 1x only)
    ladder = {s.name: predict_seconds(s.train_images, cal, head_epochs=30) for s in SIZES}
    for a, b in zip(SIZES, SIZES[1:]):
        for stage in time_model.STAGES:
            if stage in time_model.TAIL:  # the fixed tail: the same test split at every size
                assert ladder[b.name]["stages"][stage] == ladder[a.name]["stages"][stage]
            else:  # twice the images: the part beyond the stage's fixed seconds about doubles
                grown = (ladder[b.name]["stages"][stage] - fixed[stage]) / (ladder[a.name]["stages"][stage] - fixed[stage])
                assert 1.9 < grown < 2.1, (stage, grown)
    # a machine twice as fast everywhere is predicted about twice as fast
    fast = {k: (v if v is None else v / 2 if k.endswith(("_s_per_image", "_s_per_crop", "_s_per_row", "_fixed_s",
                                                          "_overhead_s", "_geometry_s"))
                else 2 * v if k.endswith("_per_s") else v) for k, v in cal.items()}
    assert predict_seconds(2500, fast)["total"] == pytest.approx(one["total"] / 2, rel=0.02)


def test_the_time_model_counts_each_heads_epochs_as_train_heads_caps_them():
    from cvampose.recipes import load_recipe

    heads = load_recipe("cpu").resolved("train_heads")
    for size in SIZES:
        w = time_model.workload(size.train_images)
        rows = int(round(w.train_crops))
        assert w.rotation_epochs == heads.epoch_cap("rotation", rows)
        assert w.translation_epochs == heads.epoch_cap("distance", rows) == heads.epoch_cap("centre", rows)
    one, two = time_model.workload(2500), time_model.workload(5000)
    assert one.rotation_epochs == 29 and two.rotation_epochs == 20  # 16 steps an epoch at 1x: min_steps 450 rules
    cal = time_model.REFERENCE["calibration"]
    fewer = predict_seconds(5000, cal)["stages"]["train-heads"]
    assert fewer < predict_seconds(5000, cal, head_epochs=30)["stages"]["train-heads"]


def test_the_quick_calibration_is_fast_finite_and_leaves_the_random_state(tmp_path):
    import glob
    import tempfile

    import torch

    before = (torch.random.get_rng_state().clone(), np.random.get_state()[1].copy(), random.getstate(),
              torch.get_num_threads())
    cal = calibration.calibrate("quick", "tiny", threads=1, quick=True)
    after = (torch.random.get_rng_state(), np.random.get_state()[1], random.getstate(), torch.get_num_threads())
    assert torch.equal(before[0], after[0]) and (before[1] == after[1]).all() and before[2:] == after[2:]
    rates = [k for k in cal if k.endswith(("_per_s", "_s_per_image", "_s_per_crop", "_s_per_row"))]
    assert len(rates) >= 9
    for k in rates:
        assert math.isfinite(cal[k]) and cal[k] > 0, (k, cal[k])
    assert cal["threads"] == 1 and cal["seconds"] < 60
    assert cal["rotation_hidden"] == [128, 64, 32, 16]  # the quick recipe's heads, as the recipe says
    json.dumps(cal)  # recorded in summary.json as it is
    assert not glob.glob(f"{tempfile.gettempdir()}/cvampose-calibrate-*")
    prediction = predict_seconds(2500, cal, "quick")
    assert all(math.isfinite(v) and v > 0 for v in prediction["stages"].values())


def test_the_heads_config_follows_the_recipe():
    from dataclasses import replace

    from cvampose.recipes import load_recipe

    settings = load_recipe("cpu").resolved("train_heads")
    cfg = calibration.heads_config_for(settings, 256, 8)
    assert cfg.rotation_hidden == tuple(int(w) for w in settings.rotation_hidden.split(","))
    assert cfg.rotation_head == settings.rotation_head
    other = replace(settings, rotation_hidden="64,32", rotation_head="grid", rotation_cells=512)
    cfg = calibration.heads_config_for(other, 256, 8)
    assert (cfg.rotation_hidden, cfg.rotation_head, cfg.rotation_cells) == ((64, 32), "grid", 512)


def test_the_quick_demo_summary_has_the_size_keys(quick_demo):
    out, printed = quick_demo
    summary = json.loads((out / "summary.json").read_text())
    assert summary["size"] == "quick"
    assert summary["calibration"] is None and summary["predicted_minutes"] is None  # --quick: no calibration
    actual = summary["actual_minutes"]
    assert actual["total"] == pytest.approx(summary["total_seconds"] / 60, abs=0.01)
    assert set(actual["stages"]) == set(summary["stage_seconds"])
    assert json.loads((out / demo.SIZE_RECORD).read_text())["size"] == "quick"
    assert "size quick" in printed


def test_a_different_size_on_the_quick_demo_folder_is_one_line(quick_demo, capsys):
    out, _ = quick_demo
    stamp = (out / "summary.json").stat().st_mtime_ns
    assert cli.main(["demo", "--out", str(out), "--size", "1x"]) == 2
    err = _one_line_error(capsys, "--size")
    assert "quick" in err and "another --out" in err
    assert (out / "summary.json").stat().st_mtime_ns == stamp


FAKE_CAL = dict(time_model.REFERENCE_RUNS["1x"]["calibration"])


@pytest.fixture
def no_stages(monkeypatch):
    """main_demo without running any stage: the settings it would run, and no calibration unless faked."""
    ran = []
    monkeypatch.setattr(demo, "run_demo", lambda out, settings, sizing=None: ran.append((settings, sizing)) or
                        {"cvam": {k: 0.0 for k in demo.METRIC_KEYS}, "lut": {k: 0.0 for k in demo.METRIC_KEYS},
                         "total_seconds": 1.0, "report": "r", "size": sizing["size"],
                         "predicted_minutes": sizing["predicted_minutes"]})

    def never(*a, **k):
        raise AssertionError("calibrated")

    monkeypatch.setattr(calibration, "calibrate", never)
    return ran


def test_no_flags_calibrate_print_every_size_and_run_the_largest_that_fits(tmp_path, monkeypatch, capsys, no_stages):
    monkeypatch.setattr(calibration, "calibrate", lambda *a, **k: dict(FAKE_CAL, seconds=20.0, others_busy_cores=0.1))
    totals = {name: p["total"] / 60 for name, p in predict_ladder(FAKE_CAL).items()}
    limit = (totals["2x"] + totals["4x"]) / 2
    assert cli.main(["demo", "--out", str(tmp_path / "d"), "--minutes", f"{limit:.2f}"]) == 0
    printed = capsys.readouterr().out
    for s in SIZES:
        assert sum(1 for line in printed.splitlines() if line.strip().startswith(f"{s.name} ")) == 1
    assert "running size 2x" in printed
    settings, sizing = no_stages[-1]
    assert settings.train_images == 5000 and sizing["size"] == "2x"
    record = json.loads((tmp_path / "d" / demo.SIZE_RECORD).read_text())
    assert record["size"] == "2x" and record["calibration"]["seconds"] == 20.0
    assert record["predicted_minutes"]["total"] == pytest.approx(totals["2x"], abs=0.01)
    assert set(record["predicted_minutes"]["stages"]) == set(time_model.STAGES) | set(time_model.UNREFINED_STAGES)
    # nothing fits: the smallest, saying so
    assert cli.main(["demo", "--out", str(tmp_path / "e"), "--minutes", "0.5"]) == 0
    assert "no size is predicted to fit" in capsys.readouterr().out
    assert no_stages[-1][0].train_images == 2500


def test_a_rerun_resumes_the_recorded_size(tmp_path, capsys, no_stages):
    out = tmp_path / "d"
    assert cli.main(["demo", "--out", str(out), "--size", "4x"]) == 0  # pinned: no calibration
    assert no_stages[-1][0].train_images == 10000
    record = json.loads((out / demo.SIZE_RECORD).read_text())
    assert record["size"] == "4x" and record["calibration"] is None
    assert cli.main(["demo", "--out", str(out)]) == 0  # no flags: the recorded size, not a calibration
    assert no_stages[-1][0].train_images == 10000 and "resuming" in capsys.readouterr().out
    assert cli.main(["demo", "--out", str(out), "--size", "4X"]) == 0
    assert cli.main(["demo", "--out", str(out), "--size", "2x"]) == 2
    assert "holds the 4x demo" in _one_line_error(capsys, "--size")
    assert cli.main(["demo", "--out", str(out), "--quick"]) == 2
    _one_line_error(capsys, "--quick")
    assert len(no_stages) == 3


def test_an_older_demo_folder_is_read_as_its_size(tmp_path, capsys, no_stages):
    out = tmp_path / "old"
    out.mkdir()
    argv = ["synth", str(out / "synlmo"), "--preset", "demo", "--seed", "0", "--train-images", "2500"]
    (out / "stages.json").write_text(json.dumps({"stages": {"synth": {"argv": argv, "seconds": 90.0}}}))
    assert cli.main(["demo", "--out", str(out)]) == 0
    assert no_stages[-1][0].train_images == 2500
    assert json.loads((out / demo.SIZE_RECORD).read_text())["size"] == "1x"
    assert cli.main(["demo", "--out", str(out), "--size", "8x"]) == 2
    _one_line_error(capsys, "--size")
    odd = tmp_path / "odd"
    odd.mkdir()
    argv[-1] = "1250"
    (odd / "stages.json").write_text(json.dumps({"stages": {"synth": {"argv": argv, "seconds": 45.0}}}))
    assert cli.main(["demo", "--out", str(odd)]) == 2
    assert "no size of the ladder" in _one_line_error(capsys, "synth")


def test_the_ladder_benchmark_reads_a_summary(tmp_path, capsys):
    from conftest import load_benchmark

    ladder = load_benchmark("demo_ladder")
    summary = {"size": "2x", "settings": {"recipe": "cpu"},
               "cvam": {"AR": 0.2, "AR_VSD": 0.1, "AR_MSSD": 0.2, "AR_MSPD": 0.3},
               "lut": {"AR": 0.15, "AR_VSD": 0.1, "AR_MSSD": 0.1, "AR_MSPD": 0.25},
               "predicted_minutes": {"stages": {}, "total": 22.0}, "actual_minutes": {"stages": {}, "total": 20.0}}
    row = ladder.ladder_row(summary, tmp_path)
    assert row["size"] == "2x" and row["train_images"] == 5000 and row["crop_steps"] == SIZES[1].crop_steps(3)
    assert row["prediction_error"] == pytest.approx(0.1) and row["cvam_minus_lut"] == pytest.approx(0.05)
    table = ladder.markdown_table([row], "2-core test CPU")
    assert "| 2x | 5,000 | 96k | 22.0 | 20.0 | 0.200 | 0.150 |" in table
    assert ladder.main(["--sizes", "3x", "--out", str(tmp_path / "l")]) == 2
    assert "--sizes" in capsys.readouterr().err


def test_an_ablation_takes_the_size_of_its_demo_folder(tmp_path, no_stages):
    from cvampose.demo.ablate import _demo_size_settings

    assert _demo_size_settings(tmp_path / "new").train_images == 2500
    assert cli.main(["demo", "--out", str(tmp_path / "d"), "--size", "8x"]) == 0
    assert _demo_size_settings(tmp_path / "d").train_images == 20000


@pytest.mark.parametrize("state", [[], {"stages": []}, {"stages": {"synth": "x"}}, {"stages": {"synth": {"argv": 5}}},
                                   {"stages": {"synth": {"argv": ["synth"], "seconds": "9"}}}, {"stages": None}, 7])
def test_a_demo_folder_state_file_of_another_shape_is_one_line(tmp_path, capsys, state):
    """Issue 29, class 7: a stages.json that is JSON of another shape is one line naming the file, whether
    the size is read from it (an older folder) or the stages are (a folder with its size record), and no
    stage runs; a torn one (no JSON) starts afresh with a note."""
    from cvampose.demo.pipeline import StageRunner

    for with_record in (False, True):
        out = tmp_path / f"d{with_record}"
        out.mkdir()
        if with_record:
            (out / demo.SIZE_RECORD).write_text(json.dumps({"size": "quick", "chosen_by": "--quick"}))
        (out / "stages.json").write_text(json.dumps(state))
        with within(30):  # refused, not run: a demo that starts would take minutes
            assert cli.main(["demo", "--out", str(out)]) == 2
        assert "stages.json" in _one_line_error(capsys, "stages")
        assert sorted(p.name for p in out.iterdir()) == sorted(["stages.json"] + [demo.SIZE_RECORD] * with_record)
    torn = tmp_path / "torn.json"
    torn.write_text('{"stages": {"synth": {"ar')
    assert StageRunner(torn).state == {"stages": {}}
