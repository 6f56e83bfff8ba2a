"""End to end: `cvampose demo --quick` runs every stage on tiny generated data, and a rerun skips them all."""

import json

import pytest

from cvampose import cli
from cvampose.demo.demo import METRIC_KEYS

pytestmark = pytest.mark.slow


def test_quick_demo_runs_every_stage_and_resumes(quick_demo, capsys):
    out, printed = quick_demo
    summary = json.loads((out / "summary.json").read_text())
    for method in ("cvam", "lut"):
        for key in METRIC_KEYS:
            assert 0.0 <= summary[method][key] <= 1.0
    # AR is the mean of the three recalls, as the BOP toolkit defines it
    for method in ("cvam", "lut"):
        s = summary[method]
        assert s["AR"] == pytest.approx((s["AR_VSD"] + s["AR_MSSD"] + s["AR_MSPD"]) / 3, abs=1e-6)
    assert set(summary["stage_seconds"]) >= {"synth", "train-cvae", "train-heads", "predict-cvam", "report"}
    assert (out / "run" / "report" / "report.md").stat().st_size > 0
    assert "CVAM-Pose" in printed and "LUT" in printed

    # a rerun skips every finished stage
    capsys.readouterr()
    assert cli.main(["demo", "--out", str(out), "--quick"]) == 0
    err = capsys.readouterr().err
    assert err.count("skipped") == len(summary["stage_seconds"])
