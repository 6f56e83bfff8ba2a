"""The demo's time model: the predicted seconds of every stage of every size (:func:`predict_seconds`) from a
calibration of this machine (:func:`cvampose.demo.calibration.calibrate`).

The model multiplies each calibration figure by the work a size asks for (images, crops, crop-steps, head rows
per epoch, val crops scored; :func:`workload`) and by one constant per stage (:data:`STAGE_FACTORS`), and adds
each stage's fixed seconds (:data:`STAGE_FIXED_S`: starting the process pool, loading and writing models and
latents), both fitted on a 1x and an 8x run with their own calibrations (:data:`REFERENCE_RUNS`); the fixed
tail (test crops, predict, evaluate, report) is the 1x reference's seconds scaled by how fast this machine runs
the generator and the cropping against the reference; a refining recipe adds its seconds per test detection
(:data:`REFINE`, scaled the same way) and the unrefined predict and evaluate stages. The fitted constants and the runs they were fitted on
(command, recipe, machine, stage seconds, calibration) are the data file ``time_model.json`` beside this
module. The prediction is as good as the calibration's moment is typical of the run: another process busy
meanwhile (``others_busy_cores``) or a virtual machine whose speed drifts makes it off by as much.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from cvampose.demo.sizes import SIZES, TEST_CROPS, TEST_IMAGES, TRAIN_CROPS_PER_IMAGE, VAL_CROPS_PER_IMAGE
from cvampose.fileio import read_json
from cvampose.recipes import load_recipe

STAGES = ("synth", "preprocess-train", "preprocess-test", "train-cvae", "train-heads", "predict-cvam",
          "predict-lut", "evaluate-cvam", "evaluate-lut", "report")
TAIL = ("preprocess-test", "predict-cvam", "predict-lut", "evaluate-cvam", "evaluate-lut", "report")
HEADS = ("rotation", "centre", "distance")
UNREFINED_STAGES = ("predict-cvam-unrefined", "predict-lut-unrefined", "evaluate-cvam-unrefined",
                    "evaluate-lut-unrefined")
"""The stages a refining recipe adds: the unrefined poses of both methods, predicted and evaluated apart."""
UNREFINED_AS = {"predict-cvam-unrefined": "predict-cvam", "predict-lut-unrefined": "predict-lut",
                "evaluate-cvam-unrefined": "evaluate-cvam", "evaluate-lut-unrefined": "evaluate-lut"}
DETECTIONS_PER_TEST_CROP = 732 / 693  # the demo's detector: 732 detections of the 693 annotated test crops

CONSTANTS_FILE = Path(__file__).resolve().with_name("time_model.json")
"""The fitted constants and the runs they were fitted on (its ``about`` says how they were fitted)."""
_CONSTANTS = read_json(CONSTANTS_FILE)

REFERENCE_RUNS: dict[str, dict[str, Any]] = _CONSTANTS["reference_runs"]
"""The runs and calibrations the constants were fitted on, by size: command, recipe, machine, conditions,
training images, epochs, ``stage_seconds`` and the run's ``calibration``."""
REFERENCE: dict[str, Any] = REFERENCE_RUNS[_CONSTANTS["reference"]]
"""The run whose machine the fixed tail's seconds and the stages' fixed seconds are scaled from (1x)."""
STAGE_FACTORS: dict[str, float] = _CONSTANTS["stage_factors"]
"""Per scaling stage: seconds = factor x modelled seconds + fixed seconds x the stage's speed against the
reference (:func:`stage_speeds`), solved exactly on the two reference runs."""
STAGE_FIXED_S: dict[str, float] = _CONSTANTS["stage_fixed_s"]
"""Per scaling stage, the seconds that do not grow with the size, at the reference's speed."""
HEAD_EPOCH_OVERHEAD_S: float = _CONSTANTS["head_epoch_overhead_s"]
"""Seconds per head and epoch that do not scale with the rows (the fit loop, checkpoints, the metrics file),
at the reference's speed (scaled by :func:`machine_speed`)."""
REFINE: dict[str, Any] = _CONSTANTS["refine"]
"""The refinement's seconds at the reference's speed: ``s_per_detection`` per method (one process) and
``fixed_s`` per predict stage (the worker processes and their meshes), measured as the data file says."""


@dataclass(frozen=True)
class Workload:
    """What a number of training images asks of each stage."""

    train_images: int
    images: int  # synthesised, test split included
    train_crops: float
    val_crops: float
    test_crops: float
    cvae_epochs: int
    rotation_epochs: int
    translation_epochs: int  # of the centre head and of the distance head


def workload(train_images: int, recipe: str = "cpu", cvae_epochs: int | None = None,
             head_epochs: int | None = None, crop_share: float = 1.0) -> Workload:
    """The images, crops and epochs of a demo with ``train_images`` synthetic training images (the epochs:
    the recipe's, each head's cap raised to its ``min_steps`` as ``train heads`` does, or ``head_epochs`` for
    every head; the crops: ``crop_share`` of the procedural objects', :func:`crop_share`)."""
    r = load_recipe(recipe)
    heads = r.resolved("train_heads")
    train_crops = TRAIN_CROPS_PER_IMAGE * train_images * crop_share
    rows = int(round(train_crops))
    return Workload(train_images=int(train_images), images=int(train_images) + TEST_IMAGES,
                    train_crops=train_crops, val_crops=VAL_CROPS_PER_IMAGE * train_images * crop_share,
                    test_crops=float(TEST_CROPS) * crop_share,
                    cvae_epochs=int(cvae_epochs or r.resolved("train_cvae").resolved_epochs()),
                    rotation_epochs=int(head_epochs or heads.epoch_cap("rotation", rows)),
                    translation_epochs=int(head_epochs or heads.epoch_cap("centre", rows)))


def _reranked(recipe: str) -> bool:
    """Whether the recipe's ``train heads`` also scores the re-ranked rotations on val (a grid head that may
    take them)."""
    h = load_recipe(recipe).resolved("train_heads")
    return h.rotation_head == "grid" and h.rotation_decoder != "head"


def _modelled(w: Workload, cal: Mapping[str, Any]) -> dict[str, float]:
    """Each scaling stage's seconds before its factor and fixed seconds: the calibration's unit costs
    times the workload (the processes of the synthesis and cropping stages share the images evenly)."""
    cvae = (w.cvae_epochs * (w.train_crops / cal["cvae_train_crops_per_s"] + w.val_crops / cal["cvae_val_crops_per_s"])
            + (w.train_crops + w.val_crops + w.test_crops) / cal["cvae_encode_crops_per_s"]
            + w.cvae_epochs * cal.get("cvae_epoch_overhead_s", 0.0))
    heads = 0.0
    for head in HEADS:
        key = "rotation" if head == "rotation" else "centre"
        epochs = w.rotation_epochs if head == "rotation" else w.translation_epochs
        heads += epochs * (w.train_crops * (cal[f"heads_{key}_s_per_row"] + cal["heads_draw_s_per_row"])
                                  + w.val_crops * cal[f"heads_{key}_val_s_per_row"]
                                  + HEAD_EPOCH_OVERHEAD_S * machine_speed(cal))
    return {
        "synth": w.images * cal["synth_s_per_image"] / max(1, int(cal["synth_workers"])) + cal.get("synth_fixed_s", 0.0),
        "preprocess-train": (w.train_crops + w.val_crops) * cal["crop_s_per_crop"] / max(1, int(cal["crop_workers"]))
        + cal.get("crop_fixed_s", 0.0),
        "train-cvae": cvae,
        "train-heads": heads,
    }


def stage_speeds(cal: Mapping[str, Any]) -> dict[str, float]:
    """Per scaling stage, how much longer this machine takes for it than the 1x reference (1: as fast), from the
    calibration's figure of that stage: seconds per image, per crop, CVAE crops per second, rotation-head
    seconds per row."""
    ref = REFERENCE["calibration"]
    return {"synth": cal["synth_s_per_image"] / ref["synth_s_per_image"],
            "preprocess-train": cal["crop_s_per_crop"] / ref["crop_s_per_crop"],
            "train-cvae": ref["cvae_train_crops_per_s"] / cal["cvae_train_crops_per_s"],
            "train-heads": cal["heads_rotation_s_per_row"] / ref["heads_rotation_s_per_row"]}


def machine_speed(cal: Mapping[str, Any]) -> float:
    """How much longer this machine takes for the numpy/Embree work than the reference: the mean of the
    ratios of its seconds per synthesised image and per crop (1: as fast as the reference)."""
    speeds = stage_speeds(cal)
    return 0.5 * (speeds["synth"] + speeds["preprocess-train"])


def fixed_seconds(cal: Mapping[str, Any]) -> dict[str, float]:
    """Each scaling stage's seconds that do not grow with the size, on the calibrated machine."""
    speeds = stage_speeds(cal)
    return {name: STAGE_FIXED_S[name] * speeds[name] for name in STAGE_FIXED_S}


def refines(recipe: str) -> bool:
    """Whether the recipe refines its poses (the demo then also predicts and evaluates them unrefined)."""
    return bool(load_recipe(recipe).resolved("refine").refine)


def refine_seconds(w: Workload, cal: Mapping[str, Any], method: str) -> float:
    """The refinement's seconds of one method's predict stage: the test detections over the calibration's
    worker processes at the reference's seconds per detection, scaled by :func:`machine_speed`."""
    detections = w.test_crops * DETECTIONS_PER_TEST_CROP
    workers = max(1, int(cal.get("crop_workers") or 1))
    return machine_speed(cal) * (detections * REFINE["s_per_detection"][method] / workers + REFINE["fixed_s"])


def predict_seconds(train_images: int, cal: Mapping[str, Any], recipe: str = "cpu", *,
                    cvae_epochs: int | None = None, head_epochs: int | None = None,
                    crop_share: float = 1.0, refine: bool | None = None) -> dict[str, Any]:
    """Predicted seconds of every stage of a demo with ``train_images`` training images on the calibrated
    machine (epochs: the recipe's, or as given; ``crop_share``: see :func:`workload`; ``refine``: whether
    the predict stages refine, None: as the recipe says, :func:`refines`; refining adds the
    :data:`UNREFINED_STAGES`): ``{"stages": {stage: s}, "total": s}``."""
    w = workload(train_images, recipe, cvae_epochs, head_epochs, crop_share)
    fixed = fixed_seconds(cal)
    stages = {name: STAGE_FACTORS[name] * s + fixed[name] for name, s in _modelled(w, cal).items()}
    if cal.get("heads_val_score_s_per_crop") is not None:  # train heads scores the val poses of the heads, the
        scored = 3 if _reranked(recipe) else 2  # LUT and (--rotation-decoder auto) the re-ranked rotations
        stages["train-heads"] += scored * w.val_crops * cal["heads_val_score_s_per_crop"] + (cal.get("heads_geometry_s") or 0.0)
    speed = machine_speed(cal)
    stages.update({name: REFERENCE["stage_seconds"][name] * speed for name in TAIL})
    names = STAGES
    if refines(recipe) if refine is None else refine:
        for method in ("cvam", "lut"):
            stages[f"predict-{method}"] += refine_seconds(w, cal, method)
        stages.update({name: REFERENCE["stage_seconds"][UNREFINED_AS[name]] * speed for name in UNREFINED_STAGES})
        names = STAGES[:-1] + UNREFINED_STAGES + STAGES[-1:]
    stages = {name: round(stages[name], 1) for name in names}
    return {"stages": stages, "total": round(sum(stages.values()), 1)}


def predict_ladder(cal: Mapping[str, Any], recipe: str = "cpu", crop_share: float = 1.0,
                   refine: bool | None = None) -> dict[str, dict[str, Any]]:
    """:func:`predict_seconds` of every size, by name."""
    return {s.name: predict_seconds(s.train_images, cal, recipe, crop_share=crop_share, refine=refine) for s in SIZES}
