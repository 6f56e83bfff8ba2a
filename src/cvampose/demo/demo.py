"""The whole method in one command: synthesise → preprocess → train CVAE and heads → predict (CVAM-Pose and
the LUT baseline) → evaluate (BOP19) → report, on the embedded synthetic dataset, or on a synthetic dataset of
the user's meshes (``--models``: checked first by :mod:`cvampose.bop.model_checks`).

Each stage is a ``cvampose`` command (see :mod:`cvampose.demo.pipeline`), so what the demo does is exactly what a
user would type, and a rerun skips the stages already finished.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable, Mapping

from cvampose.bop.model_checks import ModelsCheck, check_models
from cvampose.demo import calibration as machine  # as machine: plan_size has arguments calibrate and calibration
from cvampose.demo.pipeline import Stage, StageFailed, StageRunner, read_state
from cvampose.demo.sizes import (
    PROCEDURAL_OBJECTS,
    QUICK,
    SIZE_NAMES,
    SIZES,
    choose_size,
    crop_share,
    size_named,
    size_of_train_images,
)
from cvampose.demo.time_model import predict_ladder, refines
from cvampose.errors import CvamInputError
from cvampose.fileio import read_json, write_json
from cvampose.recipes import load_recipe
from cvampose.run.folder import Run, unrefined_method

DATASET_NAME = "synlmo"  # the folder name, hence the DATASET part of the BOP results file names
MODELS_DATASET_NAME = "objects"  # the same for a demo of the user's meshes (--models)
MODEL_CHECKS = "model_checks.json"  # what the check of the user's meshes found, written before the first stage
METRIC_KEYS = ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")
SIZE_RECORD = "demo_size.json"  # the size a demo folder holds, written before its first stage
DEFAULT_MINUTES = 20.0

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoSettings:
    """What the demo runs: a synthetic dataset and one recipe for every method stage (``cpu``: the
    settings chosen on the validation split, see ``cvampose recipes show cpu``). ``quick`` is the tiny
    version used by the end-to-end test (recipe ``quick``)."""

    synth_preset: str = "demo"
    # Synthetic training images (None: the preset's 5,000). The default, 2,500, is the ladder's smallest size
    # (1x, cvampose.demo.sizes): near 20 minutes on a 2-core Skylake Xeon without bf16.
    train_images: int | None = 2500
    recipe: str = "cpu"
    seed: int = 0
    # Torch threads of the training stages (None: every available core, see cvampose.threads). The figures
    # depend on it in the last digits (another thread count sums in another order), so a rerun that must
    # match an earlier summary.json to the bit names the count that summary records.
    threads: int | None = None
    # Compute device of the torch stages (None: cuda if available, else cpu).
    device: str | None = None
    # The user's meshes instead of the procedural objects (a BOP models/ folder or PLY/OBJ files in mm; an
    # absolute path, so that a rerun from another folder names the same synth stage). None: the procedural ones.
    models: str | None = None

    @classmethod
    def quick(cls) -> "DemoSettings":
        """The tiny version: the tiny synthetic dataset (its own image count) and the ``quick`` recipe."""
        return cls(synth_preset="tiny", train_images=None, recipe="quick")

    @classmethod
    def for_size(cls, name: str) -> "DemoSettings":
        """The demo of a size of the ladder (``1x`` ... ``16x``, :mod:`cvampose.demo.sizes`) or ``quick``."""
        return cls.quick() if name == QUICK else cls(train_images=size_named(name).train_images)

    def size_name(self) -> str | None:
        """The ladder's name of these settings (``quick`` for the tiny version), None for other workloads
        (e.g. ``benchmarks/accuracy_budget.py``'s 0.5x)."""
        if self == replace(DemoSettings.quick(), threads=self.threads, device=self.device, models=self.models):
            return QUICK
        size = size_of_train_images(self.train_images)
        plain = replace(DemoSettings(), train_images=self.train_images, threads=self.threads, device=self.device,
                        models=self.models)
        return size.name if size is not None and self == plain else None

    def dataset_name(self) -> str:
        """The dataset folder's name (the DATASET part of the results file names)."""
        return DATASET_NAME if self.models is None else MODELS_DATASET_NAME

    def cvae_epochs(self) -> int:
        """The CVAE epoch cap of the recipe."""
        return load_recipe(self.recipe).resolved("train_cvae").resolved_epochs()

    def pose_weight(self) -> float:
        """The pose-aware loss weight of the recipe."""
        return load_recipe(self.recipe).resolved("train_cvae").pose_weight


def demo_stages(out: Path, settings: DemoSettings) -> list[Stage]:
    """The demo's stages, in order, with the files each one must leave behind."""
    recipe = ["--recipe", settings.recipe]
    # the run-time options of the stages that compute with torch (training and prediction)
    torch_opts = ([] if settings.threads is None else ["--threads", str(settings.threads)]) + \
        ([] if settings.device is None else ["--device", settings.device])
    name = settings.dataset_name()
    dataset = out / name
    store = out / "store"
    run = Run(out / "run")
    detections = dataset / "detections" / "synth-detector_test.json"
    methods = demo_methods(settings)
    csv = {m: run.results_path(f"{m}_{name}-test.csv") for m in methods}
    evals = {m: run.eval_path(m) for m in methods}
    stages = [
        Stage("synth", ["synth", str(dataset), "--preset", settings.synth_preset, "--seed", str(settings.seed),
                        *([] if settings.train_images is None else ["--train-images", str(settings.train_images)]),
                        *([] if settings.models is None else ["--models", settings.models])],
              (detections, dataset / "test_targets_bop19.json")),
        Stage("preprocess-train", ["preprocess", str(dataset), "--split", "train_pbr", "--out", str(store), *recipe],
              (store / "train" / "manifest.json", store / "val" / "manifest.json")),
        Stage("preprocess-test", ["preprocess", str(dataset), "--split", "test", "--detections", str(detections),
                                  "--out", str(store), *recipe],
              (store / "test" / "manifest.json",)),
        Stage("train-cvae", ["train", "cvae", str(store), "--out", str(run.folder), *recipe, *torch_opts],
              (run.cvae_weights_path, run.latents_path("train"))),
        Stage("train-heads", ["train", "heads", str(run.folder), *recipe, *torch_opts],
              (run.heads_weights_path("heads"),)),
    ]
    for method in methods:  # cvam, lut (refined where the recipe refines), then their unrefined poses
        plain = method.removesuffix("-unrefined")
        refine = ["--no-refine"] if method != plain else []
        stages.append(Stage(f"predict-{method}", ["predict", str(run.folder), str(dataset),
                                                  "--split", "test", "--detections", str(detections),
                                                  "--out", str(csv[method]), "--method", plain, *refine,
                                                  *torch_opts],
                            (csv[method],)))
    for method in methods:
        stages.append(Stage(f"evaluate-{method}", ["evaluate", str(dataset), str(csv[method]), "--split", "test",
                                                   "--out", str(evals[method])],
                            (evals[method],)))
    stages.append(Stage("report", ["report", str(run.folder), str(dataset)],
                        (run.report_path,)))
    return stages


def demo_methods(settings: DemoSettings) -> tuple[str, ...]:
    """The methods the demo predicts and evaluates: ``cvam`` and ``lut`` (refined where the recipe refines),
    and then also ``cvam-unrefined`` and ``lut-unrefined`` (the same poses before the refinement)."""
    if not refines(settings.recipe):
        return ("cvam", "lut")
    return ("cvam", "lut", unrefined_method("cvam"), unrefined_method("lut"))


def run_demo(out: str | Path, settings: DemoSettings, sizing: Mapping[str, Any] | None = None) -> dict:
    """Run (or resume) the demo in ``out``; write and return ``out/summary.json``. ``sizing`` (what
    :func:`plan_size` recorded: size, calibration, predictions) goes into the summary beside the actual
    minutes; without it the summary names the ladder's size of ``settings`` (None for other workloads)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    runner = StageRunner(out / "stages.json")
    stage_seconds = runner.run_all(demo_stages(out, settings))
    run = Run(out / "run")
    summary: dict[str, Any] = {
        m: {k: read_json(run.eval_path(m))[k] for k in METRIC_KEYS} for m in ("cvam", "lut")
    }
    refined = refines(settings.recipe)
    summary["refined"] = refined
    if refined:  # the same poses before the refinement, and what the refinement cost
        summary["unrefined"] = {m: {k: read_json(run.eval_path(unrefined_method(m)))[k] for k in METRIC_KEYS}
                                for m in ("cvam", "lut")}
        summary["refinement_seconds"] = _refinement_seconds(stage_seconds)
    total = sum(stage_seconds.values())
    sizing = dict(sizing or {})
    summary.update(
        size=sizing.get("size", settings.size_name()),
        stage_seconds=stage_seconds,
        total_seconds=round(total, 1),
        this_invocation_seconds=round(time.perf_counter() - start, 1),
        actual_minutes={"stages": {k: round(v / 60.0, 2) for k, v in stage_seconds.items()},
                        "total": round(total / 60.0, 2)},
        predicted_minutes=sizing.get("predicted_minutes"),
        ladder_predicted_minutes=sizing.get("ladder_predicted_minutes"),
        calibration=sizing.get("calibration"),
        settings=asdict(settings),
        threads_used=_threads_used(run),
        dataset=str(out / settings.dataset_name()),
        run=str(run.folder),
        report=str(run.report_path),
    )
    if settings.models is not None:
        summary["models"] = _models_summary(out, settings.models)
    write_json(out / "summary.json", summary)
    return summary


def _refinement_seconds(stage_seconds: Mapping[str, float]) -> dict[str, Any]:
    """What the refinement added to the demo: per method its predict stage's seconds beyond the unrefined
    one's, the unrefined stages the comparison adds, and both as shares of the whole demo's seconds."""
    total = sum(stage_seconds.values())
    added = {m: round(max(0.0, stage_seconds.get(f"predict-{m}", 0.0)
                          - stage_seconds.get(f"predict-{unrefined_method(m)}", 0.0)), 1) for m in ("cvam", "lut")}
    comparison = round(sum(v for k, v in stage_seconds.items() if k.endswith("-unrefined")), 1)
    return {"refine": added, "unrefined_stages": comparison,
            "share_refine": round(sum(added.values()) / total, 3) if total else None,
            "share_with_unrefined_stages": round((sum(added.values()) + comparison) / total, 3) if total else None}


def _models_summary(out: Path, models: str) -> dict[str, Any]:
    """The summary's part of a demo of the user's meshes: the meshes, the check's warnings, the val score
    (AR_MSSD / AR_MSPD of the heads and the LUT) and the objects whose val score the report calls low."""
    run = Run(out / "run")
    checks = read_json(out / MODEL_CHECKS) if (out / MODEL_CHECKS).is_file() else {}
    heads = run.heads_config("heads").get("val_score", {})
    report = run.report_summary_path
    low = read_json(report).get("val_low_objects", []) if report.is_file() else []
    return {"path": models, "checks": str(out / MODEL_CHECKS), "warnings": checks.get("warnings", []),
            "val_score": {m: {k: heads[m][k] for k in ("AR_MSSD", "AR_MSPD")} for m in ("cvam", "lut") if m in heads},
            "val_low_objects": low}


def _threads_used(run: Run | Path) -> dict[str, int | None]:
    """The torch thread count each training stage ran with (recorded in its config; every available core
    when the demo does not pin it): what a rerun passes as ``--threads`` to reproduce the figures."""
    run = Run.at(run)
    records = {"train-cvae": run.config.values if run.config_path.is_file() else None,
               "train-heads": run.heads_config("heads") if run.heads_config_path("heads").is_file() else None}
    return {stage: None if record is None else record.get("train", {}).get("threads") for stage, record in records.items()}


def format_summary(summary: dict) -> str:
    """The closing AR table of the demo as plain text."""
    refined = bool(summary.get("refined"))
    width = 20 if refined else 10
    lines = [f"{'method':<{width}}" + "".join(f"{k:>9}" for k in METRIC_KEYS)]
    rows = [(summary[m], label + (" refined" if refined else "")) for m, label in (("cvam", "CVAM-Pose"), ("lut", "LUT"))]
    if refined and summary.get("unrefined"):
        rows += [(summary["unrefined"][m], f"{label} unrefined") for m, label in (("cvam", "CVAM-Pose"), ("lut", "LUT"))]
    for scores, label in rows:
        lines.append(f"{label:<{width}}" + "".join(f"{scores[k]:>9.3f}" for k in METRIC_KEYS))
    predicted = summary.get("predicted_minutes")
    timing = f"total stage time {summary['total_seconds']:.0f} s ({summary['total_seconds'] / 60:.1f} min"
    timing += f"; predicted {predicted['total']:.1f} min)" if predicted else ")"
    size = f"size {summary['size']}; " if summary.get("size") else ""
    lines.append(f"{size}{timing}; report: {summary['report']}")
    spent = summary.get("refinement_seconds")
    if spent:
        lines.append(f"refinement: {spent['refine']['cvam']:.0f} s (CVAM-Pose) + {spent['refine']['lut']:.0f} s (LUT), "
                     f"{100 * (spent['share_refine'] or 0):.1f} % of the total; the unrefined comparison "
                     f"{spent['unrefined_stages']:.0f} s more")
    models = summary.get("models")
    if models and models.get("val_score"):
        val = models["val_score"]
        line = "val AR_MSSD / AR_MSPD: " + "; ".join(
            f"{label} {val[m]['AR_MSSD']:.3f} / {val[m]['AR_MSPD']:.3f}" for m, label in (("cvam", "CVAM-Pose"),
                                                                                       ("lut", "LUT")) if m in val)
        if models.get("val_low_objects"):
            line += (f"; low for objects {', '.join(str(o) for o in models['val_low_objects'])} (the report's "
                     "Validation section says what that usually means)")
        lines.append(line)
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------
# the size of a demo folder


def read_size_record(out: str | Path) -> dict | None:
    """What ``OUT/demo_size.json`` records (the size, and the calibration and predictions it was chosen
    on), or, for a folder of an older demo without one, its size read from the synth stage of
    ``OUT/stages.json``; None for a new folder. A record naming no known size is a CvamInputError."""
    out = Path(out)
    path = out / SIZE_RECORD
    if path.is_file():
        record = read_json(path)
        if record.get("size") not in (*SIZE_NAMES, QUICK):
            raise CvamInputError(path, "size", f"unknown size {record.get('size')!r} (known: "
                                 f"{', '.join(SIZE_NAMES)}, {QUICK})")
        return record
    stages = out / "stages.json"
    if not stages.is_file():
        return None
    argv = read_state(stages)["stages"].get("synth", {}).get("argv")  # torn: the folder counts as new
    if not argv:
        return None
    opt = lambda flag: argv[argv.index(flag) + 1] if flag in argv[:-1] else None  # noqa: E731
    images = opt("--train-images")
    size = size_of_train_images(int(images)) if images and images.isdigit() else None
    if opt("--preset") != "tiny" and (size is None or opt("--preset") != "demo"):
        raise CvamInputError(stages, "synth", f"this folder holds a demo of {images or 'the preset'} training images "
                             "on no size of the ladder; use another --out")
    record = {"size": QUICK if opt("--preset") == "tiny" else size.name, "chosen_by": f"read from {stages}",
              "calibration": None, "predicted_minutes": None, "ladder_predicted_minutes": None}
    if opt("--models"):  # a demo of the user's meshes whose size record is gone
        record["models"] = opt("--models")
    return record


def _minutes(prediction: Mapping[str, Any]) -> dict[str, Any]:
    return {"stages": {k: round(v / 60.0, 2) for k, v in prediction["stages"].items()},
            "total": round(prediction["total"] / 60.0, 2)}


def format_calibration(cal: Mapping[str, Any]) -> str:
    """One line: what the calibration measured."""
    dtype = "bf16" if cal.get("bf16") else "fp32"
    line = (f"calibration ({cal['seconds']:.0f} s): synthesis {cal['synth_s_per_image']:.3f} s/image and crops "
            f"{1000 * cal['crop_s_per_crop']:.1f} ms/crop per process ({cal['synth_workers']} processes), CVAE "
            f"{cal['cvae_train_crops_per_s']:.0f} crops/s ({dtype}, {cal['threads']} threads, {cal['device']}), "
            f"heads {1e6 * cal['heads_rotation_s_per_row']:.0f} us/row")
    busy = cal.get("others_busy_cores")
    if busy is not None and busy >= 0.5:
        line += f"; other processes kept {busy:.1f} cores busy meanwhile, so the figures are pessimistic"
    return line


def format_ladder(ladder_minutes: Mapping[str, float], recipe: str = "cpu", chosen: str | None = None,
                  crop_share: float = 1.0) -> str:
    """One line per size: name, training images, CVAE crop-steps (``crop_share`` of the procedural objects'
    crops per image, :func:`cvampose.demo.sizes.crop_share`), predicted minutes."""
    epochs = load_recipe(recipe).resolved("train_cvae").resolved_epochs()
    lines = []
    for s in SIZES:
        mark = "  <- runs" if s.name == chosen else ""
        lines.append(f"  {s.name:>4}  {s.train_images:>6,} training images  ~{s.crop_steps(epochs) * crop_share / 1000:,.0f}k "
                     f"CVAE crop-steps  {ladder_minutes[s.name]:6.1f} min predicted{mark}")
    return "\n".join(lines)


def plan_size(out: str | Path, size: str | None = None, minutes: float = DEFAULT_MINUTES, *,
              quick: bool = False, calibrate: bool | None = None, threads: int | None = None,
              device: str | None = None, calibration: Mapping[str, Any] | None = None,
              say: Callable[[str], None] = print, models: str | None = None, n_objects: int | None = None) -> dict:
    """The size the demo in ``out`` runs, recorded in ``OUT/demo_size.json`` before any stage: the recorded
    one where the folder has one (a different ``size`` or ``quick`` is a CvamInputError), else ``quick``,
    else ``size``, else the largest size predicted to fit ``minutes`` with headroom
    (:func:`cvampose.demo.sizes.choose_size`; the smallest if none does).
    ``calibrate`` (default: only when choosing by ``minutes``) measures the machine first
    (:func:`cvampose.demo.calibration.calibrate`), unless a ``calibration`` is given; with one, the predicted
    minutes of every size are printed (``say``) and recorded. ``models``: the user's meshes (``n_objects`` of
    them), which the calibration renders and the record names (a folder of other objects is a CvamInputError).
    Returns the record."""
    out = Path(out)
    requested = QUICK if quick else (size_named(size).name if size is not None else None)
    record = read_size_record(out)
    if record is not None:
        if record.get("models") != models:
            held = f"the meshes of {record['models']}" if record.get("models") else "the procedural objects"
            again = f"--models {record['models']}" if record.get("models") else "no --models"
            raise CvamInputError(out / SIZE_RECORD, "--models", f"this folder holds the demo of {held}: rerun with "
                                 f"{again} to resume it, or choose another --out")
        if requested is not None and requested != record["size"]:
            flag = "--quick" if quick else "--size"
            same = "--quick" if record["size"] == QUICK else f"--size {record['size']}"
            raise CvamInputError(out / SIZE_RECORD, flag, f"this folder holds the {record['size']} demo, not "
                                 f"{requested}: rerun without {flag} (or with {same}) to resume it, or choose "
                                 "another --out")
        if (out / SIZE_RECORD).is_file():
            say(f"demo size {record['size']}: resuming the size recorded in {out / SIZE_RECORD}")
        else:  # an older demo's folder: its size, recorded from now on
            say(f"demo size {record['size']}: resuming the size of the stages in {out / 'stages.json'}")
            write_json(out / SIZE_RECORD, record)
        return record
    settings = DemoSettings.quick() if quick else DemoSettings()
    if calibration is None and (calibrate if calibrate is not None else requested is None) and not quick:
        say("calibrating this machine (~30 s: a few images, crops and training steps with the demo's code) ...")
        calibration = machine.calibrate(settings.recipe, settings.synth_preset, threads=threads, device=device,
                                           models_dir=models)
    record = {"size": requested, "chosen_by": "--quick" if quick else ("--size" if requested else f"--minutes {minutes:g}"),
              "calibration": dict(calibration) if calibration is not None and not quick else None,
              "predicted_minutes": None, "ladder_predicted_minutes": None}
    if models is not None:
        record["models"] = models
    share = 1.0 if models is None else crop_share(int(n_objects or PROCEDURAL_OBJECTS))
    if record["calibration"] is not None:
        ladder = predict_ladder(record["calibration"], settings.recipe, crop_share=share)
        totals = {name: _minutes(p)["total"] for name, p in ladder.items()}
        if requested is None:
            chosen, note = choose_size(totals, minutes)
            record.update(size=chosen.name, note=note)
        record.update(ladder_predicted_minutes=totals, predicted_minutes=_minutes(ladder[record["size"]]))
        say(format_calibration(record["calibration"]))
        say(format_ladder(totals, settings.recipe, record["size"], crop_share=share))
        say(record.get("note") or f"running size {record['size']} (--size)")
    else:
        if requested is None:  # told not to calibrate, with no size: the smallest
            record.update(size=SIZES[0].name, chosen_by="the smallest (no calibration)")
        say(f"demo size {record['size']} ({record['chosen_by']})")
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / SIZE_RECORD, record)
    return record


def check_meshes(models: str | Path, say: Callable[[str], None] = print) -> ModelsCheck:
    """Check the user's meshes (:func:`cvampose.bop.model_checks.check_models`) and say what was found and
    assumed, one line each, then the warnings (logged too, so they close the command's output again)."""
    say(f"checking the meshes of {models} (ids, units, colours, surfaces, symmetries) ...")
    check = check_models(models)
    for line in check.found():
        say(f"  {line}")
    for line in check.warnings():
        say(f"  warning: {line}")
        _log.warning("%s", line)
    return check


def main_demo(out: str | Path, quick: bool, threads: int | None = None, device: str | None = None,
              size: str | None = None, minutes: float = DEFAULT_MINUTES, calibrate: bool = False,
              models: str | Path | None = None) -> int:
    """CLI body of ``cvampose demo``; ``models``: the user's meshes, checked before anything else."""
    check = None
    if models is not None:
        models = str(Path(models).resolve())
        check = check_meshes(models)
    record = plan_size(out, size, minutes, quick=quick, calibrate=calibrate or None, threads=threads, device=device,
                       models=models, n_objects=None if check is None else len(check.meshes))
    if check is not None:
        write_json(Path(out) / MODEL_CHECKS, check.to_json())
    settings = replace(DemoSettings.for_size(record["size"]), threads=threads, device=device, models=models)
    try:
        summary = run_demo(out, settings, record)
    except StageFailed as exc:
        print(f"cvampose demo: error: {exc}; rerun the same command to resume", file=sys.stderr)
        return 2
    print(format_summary(summary))
    return 0
