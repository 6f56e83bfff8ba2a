"""The whole method in one command: synthesise → preprocess → train CVAE and heads → predict (CVAM-Pose and
the LUT baseline) → evaluate (BOP19) → report, on the embedded synthetic dataset.

Each stage is a ``cvampose`` command (see :mod:`cvampose.pipeline`), so what the demo does is exactly what a
user would type, and a rerun skips the stages already finished.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from cvampose.fileio import write_json
from cvampose.pipeline import Stage, StageRunner

DATASET_NAME = "synlmo"  # the folder name, hence the DATASET part of the BOP results file names
METRIC_KEYS = ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")


@dataclass(frozen=True)
class DemoSettings:
    """What the demo runs; ``quick`` is the tiny version used by the end-to-end test."""

    synth_preset: str = "demo"
    # Synthetic training images (None: the preset's 5,000). 2,500 keeps the demo near 20 minutes on a 2-core
    # Skylake Xeon without bf16, where synthesis alone runs at ~11 images/s (README, "Figures measured here").
    train_images: int | None = 2500
    cvae_preset: str = "compact"
    cvae_epochs: int = 3  # ~210 s each (32k crops, fp32, 2 Skylake cores): the whole demo stays near 20 minutes
    # The paper's lr 1e-4 and bootstrapped loss are tuned for ~1000 epochs on a GPU; in the CPU budget of the
    # demo the plain sum with lr 1e-3 reaches a lower validation loss (measured on the val split; see README).
    cvae_lr: float = 1e-3
    cvae_bootstrap: float = 1.0  # fraction of pixels in the training loss: 1.0 = plain sum
    bf16: bool | None = None  # bfloat16 autocast; None: where it is native (AMX/AVX512_BF16; emulated it is slower)
    # Clean targets pixel-aligned with the input crop: on the val split the latent's same-object nearest
    # neighbour rotation error fell from 71° to 62° at equal training time, and the val loss kept falling
    # where the centred targets overfit after ~10 epochs without augmentation (README, "Demo diagnosis").
    target_view: str = "crop"
    # The synthetic images already vary light, noise, blur and background; the input augmentation on top
    # slowed learning within the demo's budget (val loss 567 vs ~690 after 1,750 steps without it).
    augment: bool = False
    # Gradient norms run ~300-470 late in training; clipping at ~3x that bounds a bad step (one run without
    # it blew up at epoch 19 of 32: train KL 12,335 for an epoch, best val loss stuck at epoch 17).
    grad_clip: float = 1000.0
    # Pose-aware code (beyond the paper): small pose heads on mu trained with the CVAE (README, "Demo diagnosis").
    pose_weight: float = 0.0
    heads_epochs: int = 80  # minibatches of 1024 on 32k crops: the val error flattened by epoch ~90 (demo data)
    seed: int = 0

    @classmethod
    def quick(cls) -> "DemoSettings":
        return cls(synth_preset="tiny", train_images=None, cvae_preset="smoke", cvae_epochs=2, heads_epochs=200)

    def cvae_flags(self) -> list[str]:
        """Training flags of `cvampose train cvae` beyond store/out/preset/epochs."""
        from cvampose.hardware import native_bf16

        import torch

        bf16 = native_bf16("cuda" if torch.cuda.is_available() else "cpu") if self.bf16 is None else self.bf16
        return (["--lr", str(self.cvae_lr), "--bootstrap", str(self.cvae_bootstrap)] + (["--bf16"] if bf16 else [])
                + ([] if self.augment else ["--no-augment"]) + ["--grad-clip", str(self.grad_clip)]
                + ["--pose-weight", str(self.pose_weight)])


def demo_stages(out: Path, settings: DemoSettings) -> list[Stage]:
    """The demo's stages, in order, with the files each one must leave behind."""
    from cvampose.models.presets import PRESETS

    size = PRESETS[settings.cvae_preset]["input_size"]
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
        Stage("preprocess-train", ["preprocess", str(dataset), "--split", "train_pbr", "--out", str(store),
                                   "--size", str(size), "--target-view", settings.target_view],
              (store / "train" / "manifest.json", store / "val" / "manifest.json")),
        Stage("preprocess-test", ["preprocess", str(dataset), "--split", "test", "--detections", str(detections),
                                  "--out", str(store), "--size", str(size)],
              (store / "test" / "manifest.json",)),
        Stage("train-cvae", ["train", "cvae", "--store", str(store), "--out", str(run), "--preset",
                             settings.cvae_preset, "--epochs", str(settings.cvae_epochs), *settings.cvae_flags()],
              (run / "cvae" / "model.safetensors", run / "latents" / "train.safetensors")),
        Stage("train-heads", ["train", "heads", "--run", str(run), "--epochs", str(settings.heads_epochs)],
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
        m: {k: json.loads((run / "eval" / f"{m}.json").read_text())[k] for k in METRIC_KEYS} for m in ("cvam", "lut")
    }
    summary.update(
        stage_seconds=stage_seconds,
        total_seconds=round(sum(stage_seconds.values()), 1),
        this_invocation_seconds=round(time.perf_counter() - start, 1),
        settings=asdict(settings),
        dataset=str(out / DATASET_NAME),
        run=str(run),
        report=str(run / "report" / "report.md"),
    )
    write_json(out / "summary.json", summary)
    return summary


def format_summary(summary: dict) -> str:
    """The closing AR table of the demo as plain text."""
    lines = [f"{'method':<10}" + "".join(f"{k:>9}" for k in METRIC_KEYS)]
    for method, label in (("cvam", "CVAM-Pose"), ("lut", "LUT")):
        lines.append(f"{label:<10}" + "".join(f"{summary[method][k]:>9.3f}" for k in METRIC_KEYS))
    lines.append(f"total stage time {summary['total_seconds']:.0f} s; report: {summary['report']}")
    return "\n".join(lines)


def main_demo(out: str | Path, quick: bool) -> int:
    """CLI body of ``cvampose demo``."""
    from cvampose.pipeline import StageFailed

    settings = DemoSettings.quick() if quick else DemoSettings()
    try:
        summary = run_demo(out, settings)
    except StageFailed as exc:
        print(f"cvampose demo: error: {exc}; rerun the same command to resume", file=sys.stderr)
        return 2
    print(format_summary(summary))
    return 0
