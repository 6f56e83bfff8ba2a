"""`cvampose ablate`: every variant becomes a column of a paper-format table; shared CVAEs are trained once."""

import json
from pathlib import Path

import pytest

from cvampose import cli
from cvampose.demo.ablate import plan_ablation
from cvampose.demo.demo import DemoSettings

pytestmark = pytest.mark.slow


def test_variants_with_the_same_cvae_share_one_training():
    plan = plan_ablation("label-embedding", Path("/tmp/never-written"), 8, DemoSettings())
    cvae_stages = [s.name for s in plan.stages if s.name.endswith("train-cvae")]
    assert len(cvae_stages) == 2  # original CVAE + the one shared by "Ours" and "MLPs without labels"
    assert list(plan.evals) == ["original CVAE", "MLPs without labels", "Ours"]
    alpha = plan_ablation("alpha", Path("/tmp/never-written"), None, DemoSettings())
    # alpha=0.1 is the demo's configuration: it reuses the demo's run and its evaluation
    assert alpha.evals["alpha=0.1"] == Path("/tmp/never-written/run/eval/cvam.json")


def test_quick_label_embedding_ablation_writes_table(quick_demo, capsys):
    demo, _ = quick_demo  # the demo's stages are skipped: only the variants that differ from it run
    assert cli.main(["ablate", "label-embedding", "--demo-dir", str(demo), "--quick"]) == 0
    result = json.loads((demo / "ablations" / "label-embedding.json").read_text())
    assert set(result["variants"]) == {"original CVAE", "MLPs without labels", "Ours"}
    table = (demo / "ablations" / "label-embedding.md").read_text()
    assert table.count("\n| AR") == 4  # rows AR_VSD, AR_MSSD, AR_MSPD, AR, as in the paper's tables
    out = capsys.readouterr().out
    for row in ("AR_VSD", "AR_MSSD", "AR_MSPD"):
        assert row in out


def test_pose_weight_ablation_compares_the_published_two_stage_run_with_the_demo():
    plan = plan_ablation("pose-weight", Path("/tmp/never-written"), None, DemoSettings())
    labels = list(plan.evals)
    assert labels[0].startswith("W=0") and any("(demo)" in lbl for lbl in labels)
    demo_label = next(lbl for lbl in labels if "(demo)" in lbl)
    assert plan.evals[demo_label] == Path("/tmp/never-written/run/eval/cvam.json")  # the demo's own run
    w0 = next(s for s in plan.stages if s.name.startswith("pose-weight/") and s.name.endswith("train-cvae"))
    i = len(w0.argv) - 1 - w0.argv[::-1].index("--pose-weight")
    assert w0.argv[i + 1] == "0"  # typed after the demo's flags: the last --pose-weight wins


def test_quick_demo_uses_the_tiny_presets_image_count():
    """The demo's own image count (2,500) must not leak into the tiny version (tests would synthesise 2,500)."""
    assert DemoSettings.quick().train_images is None
    synth = next(s for s in plan_ablation("alpha", Path("/tmp/never-written"), None, DemoSettings.quick()).stages
                 if s.name == "synth")
    assert "--train-images" not in synth.argv
