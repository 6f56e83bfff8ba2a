"""One grammar for the command line (issue 21): every `--help` example parses with the real parser, RUN /
DATASET / STORE are positional everywhere, `--heads NAME` names the heads folder in the writer and the
readers, one `--device` reading for the CLI and the Python API, `--threads` on every command that computes,
no switch that restates a default, no run-time option in a recipe, strict settings files (issue 22 item 4)."""

from __future__ import annotations

import argparse
import json
import re
import shlex

import pytest
import yaml

from cvampose import cli
from cvampose.errors import CvamInputError

RUN_TIME = {"store", "out", "run", "out_name", "heads", "resume", "quiet", "threads", "device", "workers",
            "loader_workers"}


def _parsers() -> dict[str, argparse.ArgumentParser]:
    """Every (sub)command's parser by its command line, e.g. ``train cvae``, ``recipes show``."""
    found: dict[str, argparse.ArgumentParser] = {}

    def walk(prefix: str, parser: argparse.ArgumentParser) -> None:
        found[prefix] = parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(f"{prefix} {name}".strip(), sub)

    walk("", cli.build_parser())
    return found


PARSERS = _parsers()


def _examples(text: str) -> list[list[str]]:
    """The ``cvampose ...`` command lines of an epilog: each from ``cvampose`` up to a shell operator, a
    parenthesis, a run of 3 spaces (the start of a comment) or the end of the line; ``...`` dropped."""
    found = []
    for line in text.splitlines():
        for match in re.finditer(r"(?<![\w/.-])cvampose\s+", line):
            command = re.split(r"&&|\||>|\(|\)| {3,}", line[match.end():])[0]
            argv = [a for a in shlex.split(command) if a != "..."]
            if argv:
                found.append(argv)
    return found


def _help_examples() -> list[tuple[str, list[str]]]:
    return [(name or "cvampose", argv) for name, p in PARSERS.items() for argv in _examples(p.epilog or "")]


def test_every_command_has_an_example():
    for name, parser in PARSERS.items():
        if name:
            assert _examples(parser.epilog or ""), f"cvampose {name} --help shows no command example"


@pytest.mark.parametrize("where, argv", _help_examples(), ids=lambda v: " ".join(v) if isinstance(v, list) else v)
def test_every_help_example_parses(where, argv):
    try:
        cli.build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse's refusal
        pytest.fail(f"`cvampose {' '.join(argv)}` (from `{where} --help`) does not parse (exit {exc.code})")


def _parse(argv: list[str]) -> argparse.Namespace:
    return cli.build_parser().parse_args(argv)


def test_runs_datasets_and_stores_are_positional_everywhere():
    a = _parse(["predict", "RUN", "DATA", "--detections", "D.json", "--out", "o.csv", "--heads", "h2"])
    assert (a.run, a.dataset, a.heads) == ("RUN", "DATA", "h2")
    a = _parse(["train", "cvae", "STORE", "--out", "RUN"])
    assert (a.store, a.out) == ("STORE", "RUN")
    a = _parse(["train", "heads", "RUN", "--heads", "h2"])
    assert (a.run, a.heads) == ("RUN", "h2")
    assert _parse(["report", "RUN", "DATA"]).dataset == "DATA" and _parse(["report", "RUN"]).dataset is None
    assert _parse(["export", "RUN", "--out", "m.onnx", "--heads", "h2"]).heads == "h2"
    for gone in (["predict", "--run", "R", "--dataset", "D", "--detections", "x", "--out", "o"],
                 ["train", "cvae", "--store", "S", "--out", "R"], ["train", "heads", "--run", "R"],
                 ["train", "heads", "R", "--out-name", "h2"], ["report", "R", "--dataset", "D"],
                 ["preprocess", "D", "--out", "S", "--targets"], ["train", "cvae", "S", "--out", "R", "--workers", "2"]):
        with pytest.raises(SystemExit):
            _parse(gone)


@pytest.mark.parametrize("argv", [
    ["train", "cvae", "S", "--out", "R", "--no-resume"], ["train", "cvae", "S", "--out", "R", "--no-quiet"],
    ["train", "cvae", "S", "--out", "R", "--no-augment"], ["train", "heads", "R", "--labels"],
    ["train", "heads", "R", "--no-quiet"], ["preprocess", "D", "--out", "S", "--clean-targets"],
    ["preprocess", "D", "--out", "S", "--no-skip-broken"], ["synth", "D", "--no-quiet"],
])
def test_no_switch_restates_a_default(argv, capsys):
    with pytest.raises(SystemExit) as info:
        _parse(argv)
    assert info.value.code == 2 and "unrecognized arguments" in capsys.readouterr().err


def test_the_switches_that_change_a_default_are_there():
    assert _parse(["train", "cvae", "S", "--out", "R", "--resume", "--augment", "--quiet"]).resume
    assert _parse(["train", "heads", "R", "--no-labels"]).labels is False
    assert _parse(["preprocess", "D", "--out", "S", "--no-clean-targets"]).clean_targets is False
    assert _parse(["preprocess", "D", "--out", "S", "--skip-broken"]).skip_broken is True
    # the recipes disagree on bf16 (paper off, cpu: where native): both forms stay
    assert _parse(["train", "cvae", "S", "--out", "R", "--bf16"]).bf16 is True
    assert _parse(["train", "cvae", "S", "--out", "R", "--no-bf16"]).bf16 is False


def _options(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings}


COMPUTING = ("synth", "preprocess", "train cvae", "train heads", "predict", "evaluate", "report", "vis", "export",
             "demo", "ablate")
TORCH = ("train cvae", "train heads", "predict", "export", "demo", "ablate")


def test_threads_device_print_config_and_heads_where_they_belong():
    for name in COMPUTING:
        assert "--threads" in _options(PARSERS[name]), name
    for name in TORCH:
        assert "--device" in _options(PARSERS[name]), name
    for name in ("preprocess", "train cvae", "train heads"):
        assert "--print-config" in _options(PARSERS[name]), name
    for name in ("train heads", "predict", "export"):
        assert "--heads" in _options(PARSERS[name]), name
    for name in ("synth", "preprocess", "evaluate"):
        assert "--workers" in _options(PARSERS[name]), name  # processes, everywhere
    assert "--loader-workers" in _options(PARSERS["train cvae"]) and "--workers" not in _options(PARSERS["train cvae"])


def test_experimental_options_that_lost_are_grouped_with_their_figure():
    from cvampose.settings import EXPERIMENTAL_HEADING

    text = PARSERS["train cvae"].format_help()
    assert EXPERIMENTAL_HEADING + ":" in text
    group = " ".join(text.split(EXPERIMENTAL_HEADING + ":")[1].split("\n\n")[0].split())
    for flag, figure in (("--augment", "56.5° vs 56.8°"), ("--lr-schedule", "495 vs 486")):
        assert flag in group and figure in group, flag


def test_recipes_show_no_run_time_option(capsys):
    for name in ("cpu", "paper", "quick"):
        assert cli.main(["recipes", "show", name]) == 0
        shown = yaml.safe_load(capsys.readouterr().out)
        for section in ("preprocess", "train_cvae", "train_heads"):
            assert not RUN_TIME & set(shown[section]), (name, section, RUN_TIME & set(shown[section]))
        assert "store: ''" not in json.dumps(shown)


# ------------------------------------------------------------------------------------------------ devices


def test_device_resolution():
    import torch

    from cvampose.devices import resolve_device

    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    assert resolve_device(None).type == ("cuda" if torch.cuda.is_available() else "cpu")
    for junk in ("tpu", "CPU", "cuda:", "cuda:x", "cuda:-1", "cuda0", "", 3, 1.5, True, ["cpu"]):
        with pytest.raises(CvamInputError) as info:
            resolve_device(junk)
        assert "\n" not in str(info.value) and "--device" in str(info.value) and "cpu, cuda or cuda:N" in str(info.value)
    missing = ["cuda:99"] if torch.cuda.is_available() else ["cuda", "cuda:0", "cuda:1"]
    for spec in missing:
        with pytest.raises(CvamInputError, match="CUDA") as info:
            resolve_device(spec)
        assert "\n" not in str(info.value) and spec in str(info.value)


def test_one_device_resolver_left():
    from pathlib import Path

    src = Path(__file__).resolve().parents[1] / "src" / "cvampose"
    for path in src.rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        if path.name != "devices.py":
            assert "def resolve_device" not in text and "def device_name" not in text, path
            assert "torch.cuda.is_available() else \"cpu\"" not in text, path


def test_the_python_api_gives_the_clis_device_error(tmp_path):
    import torch

    from cvampose.inference.predict import Predictor
    from test_predict_cli import make_run

    run = make_run(tmp_path / "run", tmp_path / "store")
    assert Predictor.from_run(run, device="cpu").device == torch.device("cpu")
    bad = ["tpu", 3] + ([] if torch.cuda.is_available() else ["cuda", "cuda:1"])
    for device in bad:
        with pytest.raises(CvamInputError) as info:
            Predictor.from_run(run, device=device)
        assert "\n" not in str(info.value) and "--device" in str(info.value)


@pytest.mark.parametrize("argv", [
    ["train", "cvae", "{tmp}/store", "--out", "{tmp}/run", "--device", "tpu"],
    ["train", "heads", "{tmp}/run", "--device", "cuda:x"],
    ["predict", "{tmp}/run", "{tmp}/ds", "--detections", "{tmp}/d.json", "--out", "{tmp}/o.csv", "--device", "3"],
    ["export", "{tmp}/run", "--out", "{tmp}/m.onnx", "--device", "gpu"],
    ["demo", "--out", "{tmp}/demo", "--device", "cuda:"],
    ["ablate", "alpha", "--demo-dir", "{tmp}/demo", "--device", "metal"],
])
def test_a_bad_device_is_one_line_and_exit_2_on_every_command(tmp_path, capsys, argv):
    (tmp_path / "store").mkdir()
    (tmp_path / "run").mkdir()
    (tmp_path / "ds").mkdir()
    assert cli.main([a.format(tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--device" in err


def test_required_positionals_are_one_line_errors(tmp_path, capsys):
    for argv, name in ((["train", "cvae", "--out", str(tmp_path / "r")], "STORE"),
                       (["train", "cvae", str(tmp_path)], "--out"), (["train", "heads"], "RUN"),
                       (["preprocess", "--out", str(tmp_path / "s")], "DATASET")):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and name in err, argv
    assert not (tmp_path / "r").exists()


def test_a_bad_heads_name_is_refused_by_the_writer_and_the_readers(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    for argv in (["train", "heads", str(tmp_path / "run"), "--heads", "../x"],
                 ["export", str(tmp_path / "run"), "--out", str(tmp_path / "m.onnx"), "--heads", "cvae"]):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "--heads" in err
    assert not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------------- strict settings files


def _config_error(tmp_path, capsys, name: str, text: str, command=("train", "cvae")) -> str:
    cfg = tmp_path / name
    cfg.write_text(text)
    assert cli.main([*command, "--config", str(cfg), "--print-config"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(cfg) in err and "Traceback" not in err
    return err


def test_an_unknown_section_is_refused_with_the_known_ones(tmp_path, capsys):
    err = _config_error(tmp_path, capsys, "typo.yaml", "train_cvae:\n  lr: 0.01\ntrain_cvea:\n  epochs: 9\n")
    assert "train_cvea" in err and "unknown section" in err
    for known in ("preprocess", "train_cvae", "train_heads"):
        assert known in err


def test_an_unknown_key_is_refused_in_every_section(tmp_path, capsys):
    err = _config_error(tmp_path, capsys, "key.yaml", "train_cvae:\n  lr: 0.01\ntrain_heads:\n  epoch: 9\n")
    assert "train_heads.epoch" in err and "unknown setting" in err and "epochs" in err
    err = _config_error(tmp_path, capsys, "flat.json", json.dumps({"lr": 0.01, "store": "S"}))
    assert "store" in err and "unknown setting" in err  # a run-time option is no setting


def test_a_base_key_is_refused(tmp_path, capsys):
    err = _config_error(tmp_path, capsys, "base.yaml", "base: paper\ntrain_cvae:\n  lr: 0.01\n")
    assert "base" in err and "--recipe" in err


@pytest.mark.parametrize("name, text", [
    ("deep.yaml", "lr: " + "[" * 20000 + "]" * 20000 + "\n"),
    ("deep_block.yaml", "lr:\n" + "".join(" " * (i + 1) + "-\n" for i in range(3000))),
    ("deep.json", '{"lr": ' + "[" * 20000 + "]" * 20000 + "}"),
    ("nested.yaml", "train_cvae:\n  lr:\n    a:\n      b: 1\n"),
    ("alias.yaml", "train_cvae: &a\n  lr: 0.01\ntrain_heads: *a\n"),
])
def test_nesting_beyond_a_settings_file_is_one_line(tmp_path, capsys, name, text):
    err = _config_error(tmp_path, capsys, name, text)
    assert "RecursionError" not in err


def test_a_shown_recipe_still_reads_back_as_a_config(tmp_path, capsys):
    assert cli.main(["recipes", "show", "quick"]) == 0
    (tmp_path / "quick.yaml").write_text(capsys.readouterr().out)
    assert cli.main(["train", "cvae", "--recipe", "paper", "--config", str(tmp_path / "quick.yaml"),
                     "--print-config"]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["preset"] == "smoke"
