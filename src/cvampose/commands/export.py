"""``cvampose export``: a run's CVAE encoder + pose heads as one ONNX graph, plus the JSON that decodes it."""

from __future__ import annotations

import argparse
from pathlib import Path

from cvampose.devices import add_device_argument, resolve_device
from cvampose.threads import add_threads_argument, configure_threads


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="export the encoder + the three heads as one ONNX graph (FILE.onnx + FILE.json)",
        description=(
            "Write FILE.onnx: inputs crops (B,3,S,S) float32 = RGB uint8 / 255, labels (B,L) one-hot in the "
            "run's object order and box_features (B,4) (HeadCoding.encode_inputs); outputs rot6d (B,6), centre "
            "(B,2) and distance (B,1), the heads' codes. FILE.json says how to feed and decode them: the head "
            "coding and its statistics, the rotation frame, the objects in label order, the crop size, border and "
            "normalisation, and the SHA-256 of the run files it was made from. The decoder is not exported. With "
            "ONNX Runtime installed (pip install 'cvampose[onnx]') the export is checked against PyTorch on random "
            "crops and the largest difference is printed."
        ),
        epilog="Example: cvampose export demo_out/run --out demo_out/cvam.onnx\n"
               "         cvampose export RUN --out RUN_nolabels.onnx --heads heads-nolabels",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run", metavar="RUN", help="run folder (config.json, cvae/, heads/)")
    p.add_argument("--out", required=True, help="the .onnx file to write (the .json goes next to it)")
    p.add_argument("--heads", default="heads", metavar="NAME",
                   help="the heads folder inside RUN, as `train heads --heads` wrote it (default: heads)")
    add_device_argument(p, help="device the graph is traced and checked on: cpu, cuda or cuda:N (default: cpu; "
                        "ONNX Runtime runs the graph on the CPU)")
    add_threads_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # local: torch and numpy load when the command runs, not when the CLI builds its parser
    from cvampose.inference.export import export_onnx, parity_check
    from cvampose.run.folder import heads_name

    heads_name(args.heads)
    device = resolve_device(args.device if args.device is not None else "cpu")
    configure_threads(args.threads)
    out = Path(args.out)
    desc = export_onnx(args.run, out, heads=args.heads, device=device)
    diff = parity_check(args.run, out, heads=args.heads, device=device)
    check = "ONNX Runtime not installed: not checked" if diff is None else f"max |ONNX - torch| = {diff:.2e}"
    print(f"{out} ({out.stat().st_size / 1e6:.1f} MB, {len(desc['objects'])} objects, input "
          f"{desc['input_size']} px, rotation {desc['rotation_frame']}; {check}) + {out.with_suffix('.json')}")
    return 0
