"""The one reading of a compute device: ``--device`` of every command and ``device=`` of the Python API.

``cpu``, ``cuda`` (the current CUDA device) or ``cuda:N``; None is automatic (cuda if available, else cpu).
Anything else (another string, a number, a CUDA device this machine does not have) is a
:class:`~cvampose.errors.CvamInputError`: one line, exit code 2 on the command line. torch is imported
inside the functions, so a command module can add the flag without slowing ``--help``.
"""

from __future__ import annotations

import argparse
import re
from typing import Any

from cvampose.errors import CvamInputError

DEVICE_HELP = "compute device: cpu, cuda or cuda:N (default: cuda if available, else cpu)"
_DEVICE = re.compile(r"cpu|cuda(?::(\d+))?")


def add_device_argument(parser: argparse.ArgumentParser | Any, help: str = DEVICE_HELP) -> None:
    """``--device DEV`` (default None = automatic), resolved later by :func:`resolve_device`."""
    parser.add_argument("--device", default=None, metavar="DEV", help=help)


def resolve_device(spec: Any = None, flag: str = "--device"):
    """The :class:`torch.device` of ``spec`` (a string, a ``torch.device`` or None), checked against this
    machine; a CvamInputError naming ``flag`` for anything that is not cpu, cuda or cuda:N that exists."""
    import torch  # local: every command's parser imports this module (--device), torch only resolves it

    if spec is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if isinstance(spec, torch.device):
        spec = str(spec)
    if not isinstance(spec, str) or _DEVICE.fullmatch(spec) is None:
        raise CvamInputError(None, flag, f"must be cpu, cuda or cuda:N, got {spec!r}")
    if spec == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise CvamInputError(None, flag, f"{spec} requested but CUDA is not available on this machine")
    index = _DEVICE.fullmatch(spec).group(1)
    if index is None:
        return torch.device("cuda")
    count = torch.cuda.device_count()
    if int(index) >= count:
        raise CvamInputError(None, flag, f"{spec} requested but this machine has {count} CUDA device"
                             f"{'s' if count != 1 else ''} (cuda:0..cuda:{count - 1})")
    return torch.device("cuda", int(index))
