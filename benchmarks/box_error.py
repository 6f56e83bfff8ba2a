"""How far a detector's boxes are from the true visible boxes, in the terms of ``train cvae --jitter-shift``
and ``--jitter-scale``: each detection is matched to the GT instance of its object with the highest IoU
(≥ 0.5) of ``bbox_visib``; prints JSON with the std (and robust std) of the centre offset over the box side and
of log(side ratio).

    python benchmarks/box_error.py DATASET DETECTIONS.json [--split test]

Example: python benchmarks/box_error.py demo_out/synlmo demo_out/synlmo/detections/synth-detector_test.json
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def matched_boxes(dataset_root: str, split: str, det_path: str, min_iou: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(detected boxes (M, 4), matched GT visible boxes (M, 4)) of the detections that match a GT instance."""
    from cvampose.bop.dataset import BopDataset
    from cvampose.bop.detections import group_by_image, read_detections
    from cvampose.data.preprocess import box_iou

    ds = BopDataset(dataset_root, split=split)
    dets, gts = [], []
    for (scene, im), image_dets in group_by_image(read_detections(det_path)).items():
        ann = ds.annotations(scene, im)
        for d in image_dets:
            cands = [(box_iou(d.bbox_xywh, inf.bbox_visib), inf.bbox_visib) for g, inf in zip(ann.gts, ann.gt_infos)
                     if g.obj_id == d.obj_id]
            if cands:
                iou, box = max(cands, key=lambda c: c[0])
                if iou >= min_iou:
                    dets.append(np.asarray(d.bbox_xywh, float))
                    gts.append(np.asarray(box, float))
    return np.array(dets).reshape(-1, 4), np.array(gts).reshape(-1, 4)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__.splitlines()[-1])
    ap.add_argument("dataset")
    ap.add_argument("detections")
    ap.add_argument("--split", default="test")
    ap.add_argument("--min-iou", type=float, default=0.5)
    args = ap.parse_args(argv)
    from cvampose.data.jitter import box_error_stats

    det, gt = matched_boxes(args.dataset, args.split, args.detections, args.min_iou)
    print(json.dumps({"dataset": args.dataset, "detections": args.detections, **box_error_stats(det, gt)}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
