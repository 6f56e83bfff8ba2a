"""End to end: `cvampose demo --quick` runs every stage on tiny generated data, a rerun skips them all, and
its results are the recorded ones to the last digit where they were recorded."""

import csv
import hashlib
import io
import json
from pathlib import Path

import pytest

from cvampose import cli
from cvampose.demo.demo import METRIC_KEYS
from cvampose.hardware import cpu_model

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
    # the quick recipe refines: the summary, the report and the printed table hold both, refined and not
    assert summary["refined"] is True and set(summary["unrefined"]) == {"cvam", "lut"}
    assert {"predict-cvam-unrefined", "evaluate-lut-unrefined"} <= set(summary["stage_seconds"])
    assert summary["cvam"] != summary["unrefined"]["cvam"]  # the refinement moved the poses
    spent = summary["refinement_seconds"]
    assert spent["refine"]["cvam"] > 0 and 0 < spent["share_refine"] < 1
    report = (out / "run" / "report" / "report.md").read_text()
    assert "## Refinement" in report and "CVAM-Pose unrefined" in report and "LUT refined" in report
    assert "CVAM-Pose refined" in printed and "LUT unrefined" in printed

    # a rerun skips every finished stage
    capsys.readouterr()
    assert cli.main(["demo", "--out", str(out), "--quick"]) == 0
    err = capsys.readouterr().err
    assert err.count("skipped") == len(summary["stage_seconds"])


# The quick demo's results CSVs (every column but `time`, the measured seconds), as SHA-256 of their text, on
# the machines they were recorded on: floating-point sums depend on the CPU's kernels (torch's capability,
# the CPU model) and the thread count, so the digits are the same only there. A change of the code that
# changes a pose changes them; where a change is meant to change them, record the new ones (the skip or the
# failure prints them). The unrefined CSVs (`predict --no-refine`) are the digits recorded before the
# refinement existed: --no-refine reproduces them.
QUICK_DEMO_DIGITS = [
    {"cpu": "AMD EPYC", "capability": "AVX2", "torch": "2.13.0+cpu", "threads": 1,
     "csv_sha256": {"cvam-unrefined_synlmo-test.csv": "a7fa3b2cf6f72d037fc0a7230f989a56700e106fb2024f357a28953b22d311f7",
                    "lut-unrefined_synlmo-test.csv": "89d39d8bcbc20e1274ef28016aeaba08857d303a18eec16546b38c57dda51f68",
                    "cvam_synlmo-test.csv": "b5b9efeb0658ced3e1fab946c0e474571e17ea6b8af915e5328e669e72fa7309",
                    "lut_synlmo-test.csv": "a40fd95c5504c298379b8ae015e3622f09b72f31fde73df1a7c6ea01891523f2"}},
    {"cpu": "AMD EPYC", "capability": "AVX2", "torch": "2.13.0+cpu", "threads": 2,
     "csv_sha256": {"cvam-unrefined_synlmo-test.csv": "95b1dad86c8cac5a6ebfd5d74f58d1bd453c96bba47ea9a5403d97e259b34862",
                    "lut-unrefined_synlmo-test.csv": "733002ec3c7bc388868d9d14f679ce0ac4b4167d45be73d01ef8152423e9bad1",
                    "cvam_synlmo-test.csv": "6957bc41f9781676916903d135ebc3a7082ad019f72e84eb6c742be6423b752e",
                    "lut_synlmo-test.csv": "eca0c46a183d57a3c8960a344142ff8845c0a524c7cc80971985fa008eb31e7d"}},
]


def results_digest(path: Path) -> str:
    """SHA-256 of a results CSV's text without its `time` column."""
    rows = list(csv.DictReader(path.open(newline="")))
    buf = io.StringIO()
    cols = [c for c in (rows[0] if rows else {}) if c != "time"]
    writer = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return hashlib.sha256(buf.getvalue().encode()).hexdigest()


def test_quick_demo_gives_the_recorded_digits(quick_demo):
    """The procedural demo unchanged to the last digit at a fixed thread count: its results CSVs (all but the
    measured `time`) are the recorded ones, on a machine and thread count they were recorded for."""
    import torch

    out, _ = quick_demo
    summary = json.loads((out / "summary.json").read_text())
    threads = summary["threads_used"]["train-cvae"]
    key = {"cpu": cpu_model(), "capability": torch.backends.cpu.get_cpu_capability(), "torch": torch.__version__,
           "threads": threads}
    got = {p.name: results_digest(p) for p in sorted((out / "run" / "results").glob("*.csv"))}
    record = next((r for r in QUICK_DEMO_DIGITS if all(r[k] == v for k, v in key.items())), None)
    if record is None:
        pytest.skip(f"no recorded digits for {key}: {got}")
    assert got == record["csv_sha256"], f"the quick demo's results changed on {key}: {got}"
