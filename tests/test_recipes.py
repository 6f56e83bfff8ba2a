"""Recipes and one definition per setting: the paper recipe is the published method, the cpu recipe is
exactly what the demo ran before recipes existed, and flags / --config / help all come from one field."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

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
    from cvampose.demo import DemoSettings, demo_stages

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
