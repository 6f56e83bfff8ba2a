"""Recipes and one definition per setting: the paper recipe is the published method, the cpu recipe is
exactly what the demo ran before recipes existed, and flags / --config / help all come from one field."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from conftest import within
from cvampose import cli
from cvampose.settings import setting
from cvampose.settings_cli import add_setting_flags, resolve_settings

# Each published value with where it is stated (paper: /work/shared/paper/cvam-pose-bmvc2024.tex and
# DESIGN.md points 1-6; code: JZhao12/CVAM-Pose).
PUBLISHED_CVAE = {
    "preset": ("paper", "DESIGN.md 'The published network': 128x128 input, 5x5 convs, n = 256"),
    "epochs": (1000, "scripts_method/cvae.py: num_epochs = 1000 (the stop rule usually ends it)"),
    "alpha": (0.1, "paper / DESIGN.md 3: ELBO = recon + alpha KL, alpha = 0.1"),
    "batch_size": (128, "scripts_method/cvae.py: DataLoader(batch_size=128)"),
    "lr": (1e-4, "scripts_method/cvae.py: AdamW(lr=1e-4)"),
    "bootstrap": (0.25, "DESIGN.md 3: training keeps the largest quarter of the per-pixel errors (AAE)"),
    "val_criterion": ("recon", "scripts_method/cvae.py: valid loss = F.mse_loss(..., reduction='sum')"),
    "augment": (False, "scripts_method/engine.py DenseDataset: no input augmentation"),
    "lr_schedule": ("plateau", "scripts_method/cvae.py: ReduceLROnPlateau(mode='min', factor=0.2)"),
    "patience": (50, "scripts_method/cvae.py: ReduceLROnPlateau(patience=50)"),
    "min_lr": (1e-6, "scripts_method/cvae.py: ReduceLROnPlateau(min_lr=1e-6)"),
    "early_stop": (50, "scripts_method/cvae.py: epochs_no_improve == 50 once lr == 1e-6"),
    "grad_clip": (None, "scripts_method/cvae.py: no gradient clipping"),
    "bf16": (False, "scripts_method/cvae.py: fp32 training"),
    "pose_weight": (0.0, "paper: the CVAE and the MLPs are trained in two separate stages"),
    "pose_rotation": ("regress", "no pose loss at W = 0; the published rotation head regresses 6D (DESIGN.md 5)"),
    "jitter_shift": (0.0, "scripts_method/engine.py DenseDataset: the crops as stored, no box jitter"),
    "jitter_scale": (0.0, "scripts_method/engine.py DenseDataset: the crops as stored, no box jitter"),
    "seed": (0, "scripts_method/cvae.py: torch.manual_seed(0)"),
    "label_embedding": (None, "none = the preset's, layerwise (paper: labels at every stage)"),
    "latent_dim": (None, "none = the preset's, 256 (paper)"),
}
PUBLISHED_HEADS = {
    "lr": (3e-3, "scripts_method/mlp_r.py: AdamW(lr=3e-3)"),
    "batch_size": (0, "scripts_method/mlp_r.py: DataLoader(batch_size=len(mlp_train_data)) = full batch"),
    "patience": (500, "scripts_method/mlp_r.py: ReduceLROnPlateau(patience=500)"),
    "early_stop": (1000, "scripts_method/mlp_r.py: epochs_no_improve == 1000"),
    "min_lr": (1e-6, "scripts_method/mlp_r.py: ReduceLROnPlateau(min_lr=1e-6)"),
    "epochs": (100000, "scripts_method/mlp_r.py: num_epochs = 100000"),
    "rotation_hidden": ("128,64,32,16", "DESIGN.md 5: rotation head 128, 64, 32, 16"),
    "translation_hidden": ("128,64,32,16,8,4", "DESIGN.md 5: centre/distance heads 128, 64, 32, 16, 8, 4"),
    "rotation_loss": ("l1", "scripts_method/mlp_r.py: nn.L1Loss() between rotation matrices"),
    "rotation_frame": ("camera", "scripts_method/mlp_r.py: targets train_r = R_m2c"),
    "latent_sampling": ("mean", "scripts_method/mlp_r.py: inputs X['mean'] (mu)"),
    "coding": ("paper", "scripts_method/mlp_c.py, mlp_tz.py: raw bbox pixels, centre in px, T_z in mm"),
    "labels": (True, "paper: label-embedded MLPs"),
    "seed": (0, "scripts_method/mlp_r.py: torch.manual_seed(0)"),
}
PUBLISHED_PREPROCESS = {
    "size": (128, "DESIGN.md 1: resize to 128x128"),
    "border": ("clip", "DESIGN.md 1: the published code clips the square at the image border"),
    "interpolation": ("cubic", "DESIGN.md 1 and scripts_data/recon.py: cv2.INTER_CUBIC"),
    "target_view": ("published", "scripts_data/recon.py: the model at its full GT pose, camera at the origin"),
    "visib_min": (0.1, "DESIGN.md 7: instances with visib_fract >= 0.1"),
    "val_fraction": (0.1, "scripts_method/cvae.py: random_split 90 % / 10 %"),
    "clean_targets": (True, "DESIGN.md 4: clean reconstruction targets"),
    "context": (1.0, "DESIGN.md 1: the crop is the box's square, no context"),
}


def _printed(capsys, argv: list[str]) -> dict:
    assert cli.main(argv) == 0
    return yaml.safe_load(capsys.readouterr().out)


@pytest.mark.parametrize("command, published", [
    (["train", "cvae"], PUBLISHED_CVAE), (["train", "heads"], PUBLISHED_HEADS), (["preprocess"], PUBLISHED_PREPROCESS),
])
def test_paper_recipe_prints_the_published_settings(capsys, command, published):
    printed = _printed(capsys, [*command, "--recipe", "paper", "--print-config"])
    for key, (value, source) in published.items():
        assert printed[key] == value, f"{key}: printed {printed[key]!r}, published {value!r} ({source})"
    # the command line's default recipe is cpu (made for a CPU budget and little data, issue 13), and the
    # published method is one flag away: the plain command differs from it, --recipe cpu does not
    plain = _printed(capsys, [*command, "--print-config"])
    assert plain == _printed(capsys, [*command, "--recipe", "cpu", "--print-config"])
    assert plain != printed


# What the demo ran before recipes (its explicit flags resolved by the old code, captured at the change);
# val_criterion is the new name of the validation loss it used (recon + 0.1 KL); labels=True was
# no_labels=False (a bool flag named --no-X cannot be the positive form of a --X/--no-X pair); bf16 "native"
# stands for what the demo decided per machine (cvampose.hardware.native_bf16 on the training device).
# The run-time options the old code also resolved as settings (store, out, resume, workers, threads, device,
# quiet; run, out_name) are plain arguments now, not settings: they are not compared here; targets is now
# clean_targets. The heads are the cpu recipe's version 4: the grid rotation head for 30 epochs (chosen on
# val, docs/experiments/2026-12-17-rotation-heads.md), where version 1 regressed 6D for 80 epochs, and
# translation heads 2x (not 4x) the published widths (version 2 had 4x); version 4 adds min_steps 450,
# which leaves the demo's caps as they were (16 steps an epoch at 1x, 30 epochs: 480 steps); version 5 adds
# rotation_decoder auto (the grid head's own rotation or the LUT's re-ranked, whichever wins on val); version
# 6 a pose-aware code (pose_weight 300 with the grid cross-entropy as its rotation loss,
# docs/experiments/2026-12-17-pose-aware-grid.md); version 7 heads on a cosine lr, the rotation head for 20
# epochs and the translation heads for 30 (docs/experiments/2026-12-18-heads-cosine.md), in bf16 where native.
DEMO_BEFORE = {
    "preprocess-train": {"size": 64, "border": "pad", "interpolation": "auto", "visib_min": 0.1, "val_fraction": 0.1,
                         "seed": 0, "limit_per_object": None, "score_min": 0.0, "clean_targets": True,
                         "target_view": "crop", "target_supersample": 2, "context": 1.0,
                         "skip_broken": False},  # issue15: stop at a broken image (the demo has none)
    "train-cvae": {"preset": "compact", "epochs": 3, "alpha": 0.1,
                   "latent_dim": None, "label_embedding": None, "batch_size": 128, "lr": 0.001,
                   "bf16": "native", "augment": False, "lr_schedule": "plateau",
                   "patience": 50, "early_stop": 50, "min_lr": 1e-06, "bootstrap": 1.0, "grad_clip": 1000.0,
                   "pose_weight": 300.0, "pose_rotation": "grid", "jitter_shift": 0.0, "jitter_scale": 0.0,
                   "seed": 0, "val_criterion": "elbo"},
    "train-heads": {"labels": True, "epochs": 20, "translation_epochs": 30, "min_steps": 450, "batch_size": 1024,
                    "rotation_hidden": "512,256,128,64", "translation_hidden": "256,128,64,32,16,8",
                    "coding": "normalized", "rotation_loss": "symmetric", "rotation_frame": "allocentric",
                    "latent_sampling": "posterior", "rotation_head": "grid", "rotation_cells": 4096,
                    "grid_sigma": 20.0, "rotation_hypotheses": 6, "rotation_decoder": "auto", "lr": 0.003, "lr_schedule": "cosine",
                    "patience": None, "early_stop": None, "min_lr": 1e-06, "bf16": "native", "seed": 0},
}
QUICK_BEFORE = {"preprocess-train": {"size": 16}, "train-cvae": {"preset": "smoke", "epochs": 2},
                "train-heads": {"epochs": 50, "translation_epochs": 50, "min_steps": 0, "rotation_hidden": "128,64,32,16",
                                "translation_hidden": "128,64,32,16,8,4"}}


def _stage_settings(stage) -> dict:
    """What a demo stage's command line resolves to, as recorded (RUN/config.json, the store manifest)."""
    from dataclasses import asdict

    from cvampose.commands.train import resolve_cvae, resolve_heads
    from cvampose.data.config import PreprocessConfig
    from cvampose.settings_cli import stage_settings

    args = cli.build_parser().parse_args(stage.argv)
    if stage.name == "train-cvae":
        s = resolve_cvae(args)
        return asdict(s) | {"epochs": s.resolved_epochs(), "bf16": s.resolved_bf16()}  # as RUN/config.json
    if stage.name == "train-heads":
        s = resolve_heads(args)
        return asdict(s) | {"bf16": s.resolved_bf16()}  # as RUN/HEADS/config.json
    return asdict(stage_settings(args, PreprocessConfig, "preprocess"))


@pytest.mark.parametrize("quick", [False, True])
def test_the_cpu_recipe_is_what_the_demo_ran(quick):
    from cvampose.demo.demo import DemoSettings, demo_stages

    stages = {s.name: s for s in demo_stages(Path("/D"), DemoSettings.quick() if quick else DemoSettings())}
    import torch

    from cvampose.hardware import native_bf16

    native = native_bf16("cuda" if torch.cuda.is_available() else "cpu")
    for name, before in DEMO_BEFORE.items():
        expected = before | (QUICK_BEFORE[name] if quick else {})
        expected = {k: (native if v == "native" else v) for k, v in expected.items()}
        assert _stage_settings(stages[name]) == expected, name
        assert stages[name].argv[-2:] == ["--recipe", "quick" if quick else "cpu"]  # nothing more
    # test crops have no targets: their settings are the train ones (target options do not apply)
    test = _stage_settings(stages["preprocess-test"])
    assert test == DEMO_BEFORE["preprocess-train"] | (QUICK_BEFORE["preprocess-train"] if quick else {})


def test_every_recipe_crops_what_its_preset_takes():
    """The defaults of all stages come from one recipe, so the plain commands fit together."""
    from cvampose.models.presets import PRESETS
    from cvampose.recipes import load_recipe, recipe_names

    assert {"paper", "cpu"} <= set(recipe_names())
    for name in recipe_names():
        r = load_recipe(name)
        assert r.resolved("preprocess").size == PRESETS[r.resolved("train_cvae").preset]["input_size"], name
        assert r.version >= 1 and r.description


def test_flags_win_over_config_file_over_recipe(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("lr: 1e-3\nbatch-size: 64\ngrad_clip: 5\n")
    out = _printed(capsys, ["train", "cvae", "--recipe", "cpu", "--config", str(cfg), "--batch-size", "32",
                             "--print-config"])
    assert (out["lr"], out["batch_size"], out["grad_clip"], out["preset"]) == (1e-3, 32, 5.0, "compact")
    assert _printed(capsys, ["train", "cvae", "--recipe", "cpu", "--grad-clip", "none",
                             "--print-config"])["grad_clip"] is None
    js = tmp_path / "c.json"
    js.write_text(json.dumps({"epochs": 7, "coding": "normalized"}))
    out = _printed(capsys, ["train", "heads", "--recipe", "paper", "--config", str(js), "--print-config"])
    assert (out["epochs"], out["coding"], out["batch_size"]) == (7, "normalized", 0)


def test_a_shown_recipe_is_a_valid_config(tmp_path, capsys):
    assert cli.main(["recipes"]) == 0
    listing = capsys.readouterr().out
    assert "cpu (default)" in listing and "paper" in listing
    assert cli.main(["recipes", "show", "cpu"]) == 0
    shown = capsys.readouterr().out
    (tmp_path / "cpu.yaml").write_text(shown)
    direct = _printed(capsys, ["train", "heads", "--recipe", "cpu", "--print-config"])
    via_file = _printed(capsys, ["train", "heads", "--recipe", "paper", "--config", str(tmp_path / "cpu.yaml"),
                                 "--print-config"])
    assert direct == via_file and yaml.safe_load(shown)["train_heads"]["batch_size"] == 1024


@pytest.mark.parametrize("text, field", [
    ("lr: fast\n", "lr"), ("epochs: 2.5\n", "epochs"), ("bf16: 1\n", "bf16"), ("nope: 1\n", "nope"),
    ("lr_schedule: linear\n", "lr_schedule"), ("lr: [1\n", None),
])
def test_bad_config_values_are_one_line_errors(tmp_path, capsys, text, field):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    assert cli.main(["train", "cvae", "--config", str(cfg), "--print-config"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(cfg) in err and (field is None or field in err)


def test_unknown_recipe_is_a_one_line_error(capsys):
    assert cli.main(["train", "heads", "--recipe", "gpu-large", "--print-config"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "unknown recipe 'gpu-large'" in err and "paper" in err


def test_a_default_changed_in_its_field_changes_help_config_and_record(tmp_path):
    """One definition: the field's default and help are what the flag shows and what resolution yields."""
    import argparse

    for default in (3, 9):
        @dataclass
        class Toy:
            steps: int = setting(default, "how many steps")
            name: str = setting("a", "a name", choices=("a", "b"))

        p = argparse.ArgumentParser()
        add_setting_flags(p, Toy, "toy")
        assert f"how many steps (default: {default})" in " ".join(p.format_help().split())
        assert resolve_settings(Toy, "toy", None, {}).steps == default
        cfg = tmp_path / "t.json"
        cfg.write_text(json.dumps({"name": "b"}))
        got = resolve_settings(Toy, "toy", None, {}, config_file=cfg)
        assert (got.steps, got.name) == (default, "b")
        cfg.write_text(json.dumps({"steps": "many"}))
        with pytest.raises(Exception, match="steps: must be an integer"):
            resolve_settings(Toy, "toy", None, {}, config_file=cfg)


def test_every_train_flag_shows_its_fields_default():
    from cvampose.settings import format_value, setting_infos
    from cvampose.train.config import CvaeTrainSettings

    parser = cli.build_parser()
    sub = parser._subparsers._group_actions[0].choices["train"]._subparsers._group_actions[0].choices["cvae"]
    text = " ".join(sub.format_help().split())
    from cvampose.recipes import load_recipe

    shown = load_recipe().section("train_cvae")  # the default recipe's values (cpu), the rest the fields'
    for info in setting_infos(CvaeTrainSettings):
        assert info.flag_name in text
        default = shown.get(info.name, info.default)
        if default != "":
            assert f"default: {format_value(default)}" in text, info.name
        if default != info.default:  # the published value (the field's, recipe paper) is shown beside it
            assert f"recipe paper: {format_value(info.default)}" in text, info.name


# ------------------------------------------------------------------------ issue 29: ranges, checked once


def _one_line(capsys, argv: list[str], *names: str) -> str:
    """``cvampose ARGV`` exits 2 with one stderr line naming every one of ``names``, and prints nothing (a
    command still running after 30 s fails the test instead)."""
    with within(30):
        rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err and out == "", (argv, err, out)
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


def test_every_numeric_setting_has_a_range_that_help_shows():
    """Class 3: every int and float setting of every stage has both bounds (a float with none is finite:
    preprocess's --score-min), and its flag's help shows them."""
    import argparse

    from cvampose.recipes import stage_classes
    from cvampose.settings import setting_infos

    for section, cls in stage_classes().items():
        p = argparse.ArgumentParser()
        add_setting_flags(p, cls, section)
        text = " ".join(p.format_help().split())
        for info in setting_infos(cls):
            if info.type not in (int, float):
                continue
            if info.name != "score_min":
                assert info.low is not None and info.high is not None, (section, info.name)
            assert f"[range {info.range_text()}" in text, (section, info.name)


# (command, flag, value, settings key or None for a run-time flag): users' numbers a run cannot hold or end on
UNBOUNDED = [
    (["train", "heads", "RUN"], "--rotation-cells", "1000000000", "rotation_cells"),
    (["train", "heads", "RUN"], "--rotation-cells", "0", "rotation_cells"),
    (["train", "heads", "RUN", "--rotation-head", "hypotheses"], "--rotation-hypotheses", "1000000",
     "rotation_hypotheses"),
    (["train", "heads", "RUN"], "--min-steps", "1000000000000", "min_steps"),
    (["train", "heads", "RUN"], "--epochs", "1000000000", "epochs"),
    (["train", "heads", "RUN"], "--translation-epochs", "0", "translation_epochs"),
    (["train", "heads", "RUN"], "--grid-sigma", "1e9", "grid_sigma"),
    (["train", "heads", "RUN"], "--grid-sigma", "-1", "grid_sigma"),
    (["train", "heads", "RUN"], "--batch-size", "1000000000", "batch_size"),
    (["train", "heads", "RUN"], "--rotation-hidden", "1000000000,64", "rotation_hidden"),
    (["train", "heads", "RUN"], "--lr", "inf", "lr"),
    (["train", "cvae", "STORE", "--out", "RUN"], "--epochs", "-1", "epochs"),
    (["train", "cvae", "STORE", "--out", "RUN"], "--batch-size", "1000000", "batch_size"),
    (["train", "cvae", "STORE", "--out", "RUN"], "--latent-dim", "100000000", "latent_dim"),
    (["train", "cvae", "STORE", "--out", "RUN"], "--lr", "nan", "lr"),
    (["train", "cvae", "STORE", "--out", "RUN"], "--patience", "10000000000", "patience"),
    (["train", "cvae", "STORE", "--out", "RUN"], "--seed", "-3", "seed"),
    (["preprocess", "DATA", "--out", "STORE"], "--size", "100000", "size"),
    (["preprocess", "DATA", "--out", "STORE"], "--target-supersample", "9", "target_supersample"),
    (["preprocess", "DATA", "--out", "STORE"], "--val-fraction", "1", "val_fraction"),
    (["train", "cvae", "STORE", "--out", "RUN"], "--loader-workers", "1000", None),
    (["train", "cvae", "STORE", "--out", "RUN"], "--threads", "1000", None),
    (["train", "heads", "RUN"], "--threads", "0", None),
    (["preprocess", "DATA", "--out", "STORE"], "--workers", "1000", None),
]


@pytest.mark.parametrize("argv, flag, value, key", UNBOUNDED, ids=[f"{a[1]}{f}={v}" for a, f, v, _ in UNBOUNDED])
def test_a_number_out_of_its_range_is_one_line_for_flag_config_and_print_config(tmp_path, capsys, argv, flag,
                                                                                 value, key):
    """Classes 3 and 5: a flag's number outside its range is refused before anything starts, with one line
    naming the flag, and --print-config refuses it with the same line; in a --config file the line names the
    file and the key. Nothing is written (the folders named do not even need to exist)."""
    argv = [str(tmp_path / a) if a in ("RUN", "STORE", "DATA") else a for a in argv]
    line = _one_line(capsys, [*argv, flag, value], flag)
    assert _one_line(capsys, [*argv, flag, value, "--print-config"], flag) == line
    if key is not None:
        cfg = tmp_path / "cfg.yaml"
        cfg.write_text(f"{key}: {value if key != 'rotation_hidden' else repr(value)}\n")
        for extra in ([], ["--print-config"]):
            _one_line(capsys, [*argv, "--config", cfg, *extra], str(cfg), key)
    assert sorted(p.name for p in tmp_path.iterdir()) == (["cfg.yaml"] if key else [])


@pytest.mark.parametrize("argv, flag, value", [
    (["synth", "DATA", "--preset", "tiny"], "--train-images", "1000000000"),
    (["synth", "DATA", "--preset", "tiny"], "--workers", "1000"),
    (["evaluate", "DATA", "R.csv"], "--workers", "1000"),
    (["demo", "--out", "OUT"], "--minutes", "1e9"),
    (["demo", "--out", "OUT"], "--threads", "1000"),
    (["ablate", "alpha", "--demo-dir", "OUT"], "--epochs", "1000000000"),
    (["vis", "DATA", "R.csv", "--out", "OUT"], "--n", "1000000000"),
    (["inspect", "DATA"], "--rgb-sample", "-1"),
])
def test_run_time_numbers_have_ranges_too(tmp_path, capsys, argv, flag, value):
    """Class 3: the plain numeric flags of the other commands (counts of images, processes, epochs,
    minutes) are bounded as well: one line naming the flag, nothing written."""
    argv = [str(tmp_path / a) if a in ("OUT", "DATA", "R.csv") else a for a in argv]
    (tmp_path / "R.csv").write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    _one_line(capsys, [*argv, flag, value], flag)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["R.csv"]


def test_print_config_refuses_what_the_command_refuses(tmp_path, capsys):
    """Class 5: --print-config runs the same checks as the command, settings that do not go together and
    a --resume of no run included; what it prints, --config reads back."""
    for argv, names in (
        (["train", "heads", "R", "--rotation-head", "regress", "--rotation-decoder", "rerank"], ("--rotation-decoder",)),
        (["train", "cvae", "S", "--out", tmp_path / "nowhere", "--resume"], ("nowhere", "--resume")),
        (["preprocess", "D", "--out", "S", "--target-view", "crop", "--border", "clip"], ("--target-view",)),
    ):
        line = _one_line(capsys, argv, *names)
        assert _one_line(capsys, [*argv, "--print-config"], *names) == line
    for argv in (["train", "heads", "--rotation-head", "regress"], ["train", "cvae", "--epochs", "7"]):
        assert cli.main([*argv, "--print-config"]) == 0
        printed = tmp_path / "printed.yaml"
        printed.write_text(capsys.readouterr().out)
        assert cli.main([*argv, "--config", str(printed), "--print-config"]) == 0
        assert capsys.readouterr().out.split("\n", 1)[1] == printed.read_text().split("\n", 1)[1]


def test_a_flag_typed_where_it_does_nothing_is_refused_and_a_recipes_is_not(tmp_path, capsys):
    """Class 11, one rule: a flag typed where it does not apply is refused with one line saying when it
    does (as --rotation-decoder rerank with a regression head always was); the same setting coming from a
    recipe or a --config file (as --print-config writes every setting) is no mistake of the user's."""
    for argv, names in (
        (["train", "heads", "R", "--rotation-head", "regress", "--rotation-cells", "1024"],
         ("--rotation-cells", "--rotation-head grid", "regress")),
        (["train", "heads", "R", "--rotation-head", "regress", "--grid-sigma", "10"], ("--grid-sigma", "grid")),
        (["train", "heads", "R", "--rotation-hypotheses", "4"], ("--rotation-hypotheses", "hypotheses", "grid")),
        (["preprocess", "D", "--out", "S", "--no-clean-targets", "--target-supersample", "1"],
         ("--target-supersample", "--clean-targets on")),
        (["preprocess", "D", "--out", "S", "--score-min", "0.5"], ("--score-min", "--detections")),
        (["preprocess", "D", "--out", "S", "--detections", "d.json", "--visib-min", "0.5"], ("--visib-min",)),
        (["demo", "--out", tmp_path / "d", "--quick", "--calibrate"], ("--calibrate", "--quick")),
        (["demo", "--out", tmp_path / "d", "--quick", "--minutes", "5"], ("--minutes", "--quick")),
        (["demo", "--out", tmp_path / "d", "--size", "1x", "--minutes", "5"], ("--minutes", "--size")),
    ):
        line = _one_line(capsys, argv, *names)
        if argv[0] != "demo":
            assert _one_line(capsys, [*argv, "--print-config"], *names) == line
    assert not (tmp_path / "d").exists()
    # the cpu recipe sets a grid head's settings; a regression or hypotheses head typed over it is fine
    for head in ("regress", "hypotheses"):
        assert cli.main(["train", "heads", "--rotation-head", head, "--print-config"]) == 0
        shown = yaml.safe_load(capsys.readouterr().out)
        assert shown["rotation_head"] == head and shown["rotation_cells"] == 4096
    cfg = tmp_path / "all.yaml"
    cfg.write_text(yaml.safe_dump(shown))  # every setting, the grid's ones too, with a hypotheses head
    assert cli.main(["train", "heads", "--config", str(cfg), "--print-config"]) == 0
    capsys.readouterr()
