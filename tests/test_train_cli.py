"""`cvampose train cvae|heads` from the command line: config precedence, errors, latents, loading."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from cvampose import cli
from cvampose.data.loader import CropDataset
from cvampose.run.folder import Run
from test_train_store import make_store

pytestmark = pytest.mark.usefixtures("one_thread")  # conftest.py


def test_config_file_and_explicit_flags(tmp_path, capsys):
    store = make_store(tmp_path / "store")
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"preset": "smoke", "epochs": 2, "lr": 0.5, "latent-dim": 4, "batch_size": 8,
                               "augment": False}))
    run = tmp_path / "run"
    rc = cli.main(["train", "cvae", str(store), "--config", str(cfg), "--out", str(run), "--lr", "0.001", "--quiet"])
    assert rc == 0
    saved = json.loads((run / "config.json").read_text())
    assert saved["train"]["lr"] == 0.001  # the flag beats the file
    assert saved["train"]["epochs"] == 2 and saved["train"]["batch_size"] == 8  # from the file
    assert saved["cvae"]["latent_dim"] == 4 and saved["crop_size"] == 16 and saved["objects"] == [1, 2]
    # no --recipe typed: the run records the default recipe it was resolved under, with its version
    from cvampose.recipes import DEFAULT_RECIPE, load_recipe

    assert saved["recipe"] == {"name": DEFAULT_RECIPE, "version": load_recipe(DEFAULT_RECIPE).version}

    # latents of every split: (N, n) mu/logvar in store order, equal to the saved model's encoder in eval mode
    model = Run(run).load_cvae(device="cpu")
    for split, n in (("train", 24), ("val", 8), ("test", 5)):
        lat = load_file(str(run / "latents" / f"{split}.safetensors"))
        assert lat["mu"].shape == (n, 4) and lat["logvar"].shape == (n, 4)
        assert torch.equal(lat["index"], torch.arange(n))
        batch = CropDataset(store / split)[list(range(n))]
        with torch.no_grad():
            mu, _ = model.encode(batch["image"], batch["label"])
        np.testing.assert_allclose(lat["mu"].numpy(), mu.numpy(), rtol=1e-5, atol=1e-5)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "cvampose", *args], capture_output=True, text=True, timeout=120)


def test_bad_store_is_one_line_exit_2(tmp_path):
    r = _cli("train", "cvae", str(tmp_path / "nope"), "--out", str(tmp_path / "run"), "--preset", "smoke")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "nope" in lines[0] and "Traceback" not in r.stderr


def test_user_mistakes_raise_clear_errors(tmp_path, capsys):
    store = make_store(tmp_path / "store", size=24, counts=(("train", 4), ("val", 2)))
    assert cli.main(["train", "cvae", str(store), "--out", str(tmp_path / "r"), "--preset", "smoke"]) == 2
    err = capsys.readouterr().err
    assert "24 px" in err and "16 px" in err and len(err.strip().splitlines()) == 1

    cfg = tmp_path / "bad.json"
    cfg.write_text(json.dumps({"epoch": 3}))
    assert cli.main(["train", "cvae", str(store), "--config", str(cfg), "--out", str(tmp_path / "r")]) == 2
    assert "epoch" in capsys.readouterr().err
    cfg.write_text(json.dumps({"epochs": "three"}))
    assert cli.main(["train", "cvae", str(store), "--config", str(cfg), "--out", str(tmp_path / "r")]) == 2
    assert "integer" in capsys.readouterr().err
    assert cli.main(["train", "cvae", str(store)]) == 2  # no --out
    assert cli.main(["train", "cvae", "--out", str(tmp_path / "r")]) == 2  # no STORE (and nothing to resume)
    assert cli.main(["train", "heads", str(tmp_path / "no-run")]) == 2


def test_train_subcommands_have_examples():
    parser = cli.build_parser()
    train = next(a for a in parser._actions if a.dest == "command").choices["train"]
    sub = next(a for a in train._actions if a.dest == "what")
    for name in ("cvae", "heads"):
        assert "Example:" in (sub.choices[name].epilog or "")
