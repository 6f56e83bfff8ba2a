"""The CLI dispatcher: help for every command, info, and one-line errors with exit code 2."""

import subprocess
import sys

from cvampose import cli


def test_info_json_reports_versions(capsys):
    assert cli.main(["info", "--json"]) == 0
    out = capsys.readouterr().out
    assert '"torch"' in out and '"device"' in out


def test_every_command_has_help_with_example():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert "info" in sub.choices
    for name, p in sub.choices.items():
        assert "Example" in (p.epilog or ""), f"cvampose {name} --help lacks an example"


def test_unknown_command_exits_2():
    r = subprocess.run([sys.executable, "-m", "cvampose", "no-such-command"], capture_output=True, text=True)
    assert r.returncode == 2


def test_the_shared_parser_keeps_nothing_between_commands():
    """cli.main reuses one parser per process: a flag given to one command must not reach the next."""
    parser = cli._shared_parser()
    assert parser is cli._shared_parser()
    first = parser.parse_args(["inspect", "D", "--detections", "a.json", "--detections", "b.json"])
    assert first.detections == ["a.json", "b.json"]
    again = parser.parse_args(["inspect", "D", "--detections", "c.json"])
    assert again.detections == ["c.json"] and first.detections == ["a.json", "b.json"]
    assert parser.parse_args(["inspect", "D"]).detections is None
    lr = parser.parse_args(["train", "cvae", "S", "--out", "R", "--lr", "0.5"]).lr
    assert lr == 0.5 and parser.parse_args(["train", "cvae", "S", "--out", "R"]).lr != 0.5
