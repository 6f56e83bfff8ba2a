"""Shared test settings and fixtures: keep torch to the machine's cores and make runs deterministic."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "2")
os.environ.setdefault("MPLBACKEND", "Agg")


import pytest  # noqa: E402  (after the environment above, which torch reads when it loads)


@pytest.fixture
def one_thread():
    """Tiny networks on a shared 2-core CPU: one torch thread avoids OpenMP spinning (much faster).
    Modules of small-network tests use it with ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _devices() -> list[str]:
    import torch

    return ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=_devices())
def device(request):
    """Each device a model test runs on: cpu, and cuda where present."""
    import torch

    return torch.device(request.param)


@pytest.fixture(params=["float32", "bfloat16"])
def dtype(request):
    """The compute dtypes the method trains with (bfloat16: the --bf16 autocast)."""
    import torch

    return getattr(torch, request.param)
