"""The demo's stages: the thread count (and the device) pin the stages that compute with torch, training and
prediction (so a summary can be reproduced to the bit), and the summary records the count each training stage
ran with."""

import json
from pathlib import Path

from cvampose import cli
from cvampose.demo.demo import DemoSettings, _threads_used, demo_stages


def _argv(stages, name):
    return next(s.argv for s in stages if s.name == name)


TORCH_STAGES = ("train-cvae", "train-heads", "predict-cvam", "predict-lut", "predict-cvam-unrefined",
                "predict-lut-unrefined")


def test_threads_and_device_pin_only_the_torch_stages(tmp_path):
    free = demo_stages(tmp_path, DemoSettings())
    pinned = demo_stages(tmp_path, DemoSettings(threads=1, device="cpu"))
    for name in TORCH_STAGES:
        assert "--threads" not in _argv(free, name) and "--device" not in _argv(free, name)
        assert _argv(pinned, name)[-4:] == ["--threads", "1", "--device", "cpu"]
    for a, b in zip(free, pinned):
        if a.name not in TORCH_STAGES:
            assert a.argv == b.argv


def test_threads_used_are_read_from_the_run_configs(tmp_path):
    run = tmp_path / "run"
    (run / "heads").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"train": {"threads": 2}}))
    assert _threads_used(run) == {"train-cvae": 2, "train-heads": None}  # heads not trained yet
    (run / "heads" / "config.json").write_text(json.dumps({"train": {"threads": 1}}))
    assert _threads_used(Path(run)) == {"train-cvae": 2, "train-heads": 1}


def test_a_bad_thread_count_is_one_line(tmp_path, capsys):
    assert cli.main(["demo", "--out", str(tmp_path / "d"), "--threads", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--threads" in err
    assert not (tmp_path / "d" / "summary.json").exists()
    assert cli.main(["demo", "--out", str(tmp_path / "d"), "--device", "tpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--device" in err and "tpu" in err
    assert not (tmp_path / "d" / "summary.json").exists()

