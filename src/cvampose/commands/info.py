"""``cvampose info``: version, torch build, compute device and thread count."""

from __future__ import annotations

import argparse
import json
import os

from cvampose.version import __version__


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "info",
        help="print versions, device and thread count",
        description="Print the cvampose and torch versions, the compute device and the thread count.",
        epilog="Example: cvampose info --json",
    )
    p.add_argument("--json", action="store_true", help="print the same as JSON")
    p.set_defaults(func=run)


def collect() -> dict:
    """What `cvampose info` reports, as a dict."""
    import torch  # local: `cvampose info` itself needs torch, the parser that lists the commands does not

    cuda = torch.cuda.is_available()
    return {
        "cvampose": __version__,
        "torch": torch.__version__,
        "device": "cuda" if cuda else "cpu",
        "cuda_devices": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())] if cuda else [],
        "bf16_supported": bool(cuda and torch.cuda.is_bf16_supported()),
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
    }


def run(args: argparse.Namespace) -> int:
    info = collect()
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        for key, value in info.items():
            print(f"{key:>15}: {value}")
    return 0
