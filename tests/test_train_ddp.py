"""Two CPU processes (torch.multiprocessing spawn + gloo) train the smoke CVAE: identical weights."""

from __future__ import annotations

import os
import socket

import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file

from cvampose.models import build_cvae
from test_train_store import make_store

pytestmark = pytest.mark.usefixtures("one_thread")  # conftest.py


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, store: str, out: str, dump: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    from cvampose.run.checkpoint import save_module
    from cvampose.train.config import CvaeTrainSettings
    from cvampose.train.cvae import train_cvae

    s = CvaeTrainSettings(preset="smoke", epochs=2, batch_size=8, lr=2e-3, augment=False)
    summary = train_cvae(s, store, out, device="cpu", progress=False)
    save_module(os.path.join(dump, f"rank{rank}.safetensors"), summary["model"])


@pytest.mark.slow
def test_two_process_ddp_ranks_end_identical(tmp_path):
    store = make_store(tmp_path / "store")
    out, dump = tmp_path / "run", tmp_path / "dump"
    dump.mkdir()
    mp.spawn(_worker, args=(2, _free_port(), str(store), str(out), str(dump)), nprocs=2, join=True)
    a, b = load_file(str(dump / "rank0.safetensors")), load_file(str(dump / "rank1.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k  # parameters and BatchNorm buffers
    torch.manual_seed(0)
    init = build_cvae("smoke", 2).state_dict()
    changed = [k for k in a if a[k].is_floating_point() and not torch.equal(a[k], init[k])]
    assert len(changed) > len(a) // 2
    # only rank 0 wrote the run folder; the run records the world size
    assert (out / "cvae" / "model.safetensors").is_file() and (out / "latents" / "train.safetensors").is_file()
    assert '"world_size": 2' in (out / "config.json").read_text()
