"""The whole method in one command: synthesise → preprocess → train CVAE and heads → predict (CVAM-Pose and
the LUT baseline) → evaluate (BOP19) → report, on the embedded synthetic dataset.

Each stage is a ``cvampose`` command (see :mod:`cvampose.pipeline`), so what the demo does is exactly what a
user would type, and a rerun skips the stages already finished.
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from cvampose.fileio import read_json, write_json
from cvampose.pipeline import Stage, StageRunner

DATASET_NAME = "synlmo"  # the folder name, hence the DATASET part of the BOP results file names
METRIC_KEYS = ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")


@dataclass(frozen=True)
class DemoSettings:
    """What the demo runs: a synthetic dataset and one recipe for every method stage (``cpu``: the
    settings chosen on the validation split, see ``cvampose recipes show cpu``). ``quick`` is the tiny
    version used by the end-to-end test (recipe ``quick``)."""

    synth_preset: str = "demo"
    # Synthetic training images (None: the preset's 5,000). 2,500 keeps the demo near 20 minutes on a 2-core
    # Skylake Xeon without bf16, where synthesis alone runs at ~11 images/s (README, "Figures measured here").
    train_images: int | None = 2500
    recipe: str = "cpu"
    seed: int = 0
    # Torch threads of the training stages (None: every available core, see cvampose.threads). The figures
    # depend on it in the last digits (another thread count sums in another order), so a rerun that must
    # match an earlier summary.json to the bit names the count that summary records.
    threads: int | None = None

    @classmethod
    def quick(cls) -> "DemoSettings":
        """The tiny version: the tiny synthetic dataset (its own image count) and the ``quick`` recipe."""
        return cls(synth_preset="tiny", train_images=None, recipe="quick")

    def cvae_epochs(self) -> int:
        """The CVAE epoch cap of the recipe."""
        from cvampose.recipes import load_recipe

        return load_recipe(self.recipe).resolved("train_cvae").resolved_epochs()

    def pose_weight(self) -> float:
        """The pose-aware loss weight of the recipe."""
        from cvampose.recipes import load_recipe

        return load_recipe(self.recipe).resolved("train_cvae").pose_weight


def demo_stages(out: Path, settings: DemoSettings) -> list[Stage]:
    """The demo's stages, in order, with the files each one must leave behind."""
    recipe = ["--recipe", settings.recipe]
    threads = [] if settings.threads is None else ["--threads", str(settings.threads)]
    dataset = out / DATASET_NAME
    store = out / "store"
    run = out / "run"
    detections = dataset / "detections" / "synth-detector_test.json"
    csv = {m: run / "results" / f"{m}_{DATASET_NAME}-test.csv" for m in ("cvam", "lut")}
    evals = {m: run / "eval" / f"{m}.json" for m in ("cvam", "lut")}
    stages = [
        Stage("synth", ["synth", str(dataset), "--preset", settings.synth_preset, "--seed", str(settings.seed),
                        *([] if settings.train_images is None else ["--train-images", str(settings.train_images)])],
              (detections, dataset / "test_targets_bop19.json")),
        Stage("preprocess-train", ["preprocess", str(dataset), "--split", "train_pbr", "--out", str(store), *recipe],
              (store / "train" / "manifest.json", store / "val" / "manifest.json")),
        Stage("preprocess-test", ["preprocess", str(dataset), "--split", "test", "--detections", str(detections),
                                  "--out", str(store), *recipe],
              (store / "test" / "manifest.json",)),
        Stage("train-cvae", ["train", "cvae", "--store", str(store), "--out", str(run), *recipe, *threads],
              (run / "cvae" / "model.safetensors", run / "latents" / "train.safetensors")),
        Stage("train-heads", ["train", "heads", "--run", str(run), *recipe, *threads],
              (run / "heads" / "model.safetensors",)),
    ]
    for method in ("cvam", "lut"):
        stages.append(Stage(f"predict-{method}", ["predict", "--run", str(run), "--dataset", str(dataset),
                                                  "--split", "test", "--detections", str(detections),
                                                  "--out", str(csv[method]), "--method", method],
                            (csv[method],)))
    for method in ("cvam", "lut"):
        stages.append(Stage(f"evaluate-{method}", ["evaluate", str(dataset), str(csv[method]), "--split", "test",
                                                   "--out", str(evals[method])],
                            (evals[method],)))
    stages.append(Stage("report", ["report", str(run), "--dataset", str(dataset)],
                        (run / "report" / "report.md",)))
    return stages


def run_demo(out: str | Path, settings: DemoSettings) -> dict:
    """Run (or resume) the demo in ``out``; write and return ``out/summary.json``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    runner = StageRunner(out / "stages.json")
    stage_seconds = runner.run_all(demo_stages(out, settings))
    run = out / "run"
    summary = {
        m: {k: read_json(run / "eval" / f"{m}.json")[k] for k in METRIC_KEYS} for m in ("cvam", "lut")
    }
    summary.update(
        stage_seconds=stage_seconds,
        total_seconds=round(sum(stage_seconds.values()), 1),
        this_invocation_seconds=round(time.perf_counter() - start, 1),
        settings=asdict(settings),
        threads_used=_threads_used(run),
        dataset=str(out / DATASET_NAME),
        run=str(run),
        report=str(run / "report" / "report.md"),
    )
    write_json(out / "summary.json", summary)
    return summary


def _threads_used(run: Path) -> dict[str, int | None]:
    """The torch thread count each training stage ran with (recorded in its config; every available core
    when the demo does not pin it): what a rerun passes as ``--threads`` to reproduce the figures."""
    found: dict[str, int | None] = {}
    for stage, path in (("train-cvae", run / "config.json"), ("train-heads", run / "heads" / "config.json")):
        found[stage] = read_json(path).get("train", {}).get("threads") if path.is_file() else None
    return found


def format_summary(summary: dict) -> str:
    """The closing AR table of the demo as plain text."""
    lines = [f"{'method':<10}" + "".join(f"{k:>9}" for k in METRIC_KEYS)]
    for method, label in (("cvam", "CVAM-Pose"), ("lut", "LUT")):
        lines.append(f"{label:<10}" + "".join(f"{summary[method][k]:>9.3f}" for k in METRIC_KEYS))
    lines.append(f"total stage time {summary['total_seconds']:.0f} s; report: {summary['report']}")
    return "\n".join(lines)


def main_demo(out: str | Path, quick: bool, threads: int | None = None) -> int:
    """CLI body of ``cvampose demo``."""
    from dataclasses import replace

    from cvampose.pipeline import StageFailed

    settings = replace(DemoSettings.quick() if quick else DemoSettings(), threads=threads)
    try:
        summary = run_demo(out, settings)
    except StageFailed as exc:
        print(f"cvampose demo: error: {exc}; rerun the same command to resume", file=sys.stderr)
        return 2
    print(format_summary(summary))
    return 0
