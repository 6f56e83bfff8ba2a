"""``cvampose vis``: a results CSV's poses drawn over the test images, estimate vs GT, with their errors.

Per image: for each object with estimates, the ``k`` highest-scoring ones (k = the number of GT instances of
the object in the image, at least 1), each paired greedily (by score) with the not yet paired GT instance
of its object with the lowest MSSD. Each estimate's outline is drawn in green, its GT's in magenta, the
object id written above the estimate; the panel below the image holds the legend and, per estimate, the
object id, score and errors: MSSD (mm) and MSPD (px), both up to the object's symmetries as BOP19 computes
them, the rotation error (degrees, the smallest over the symmetries) and ‖t_e − t_g‖ (mm).
"""

from __future__ import annotations

import html
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from cvampose.bop.images import read_rgb, write_rgb
from cvampose.bop.symmetries import symmetry_transforms
from cvampose.errors import CvamInputError
from cvampose.eval.overlay import annotate_overlay, draw_pose_overlay
from cvampose.eval.pose_error import mspd, mssd
from cvampose.fileio import write_text
from cvampose.inference.hypotheses import estimate_key
from cvampose.render import RenderModel

__all__ = ["ObjectCache", "pose_errors", "pair_estimates", "select_images", "render_image", "write_vis"]


def pose_errors(est: Any, gt: Any, K: np.ndarray, pts: np.ndarray, syms: tuple[np.ndarray, np.ndarray]) -> dict:
    """Errors of one estimate against one GT pose: ``mssd_mm``, ``mspd_px``, ``re_deg``, ``te_mm``.

    ``pts`` (N,3) mm model points, ``syms`` = (R_syms (S,3,3), t_syms (S,3) mm) as
    :func:`cvampose.bop.symmetries.symmetry_transforms`. The rotation error is the smallest angle of
    R_e^T R_g R_s over the symmetries s.
    """
    R_syms, t_syms = syms
    R_gs = np.einsum("ij,sjk->sik", np.asarray(gt.R_m2c, np.float64), R_syms)
    cos = (np.einsum("ji,sji->s", np.asarray(est.R_m2c, np.float64), R_gs) - 1.0) / 2.0
    return {
        "mssd_mm": float(mssd(est.R_m2c, est.t_m2c, gt.R_m2c, gt.t_m2c, pts, R_syms, t_syms)),
        "mspd_px": float(mspd(est.R_m2c, est.t_m2c, gt.R_m2c, gt.t_m2c, K, pts, R_syms, t_syms)),
        "re_deg": float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)).min())),
        "te_mm": float(np.linalg.norm(np.asarray(est.t_m2c) - np.asarray(gt.t_m2c))),
    }


class ObjectCache:
    """Per-object caches over a BopDataset: RenderModel, eval-model points, symmetry transforms."""

    def __init__(self, dataset: Any) -> None:
        self.dataset = dataset
        self._render: dict[int, Any] = {}
        self._pts: dict[int, np.ndarray] = {}
        self._syms: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def render_model(self, obj_id: int) -> Any:
        if obj_id not in self._render:
            self._render[obj_id] = RenderModel(self.dataset.load_model(obj_id))
        return self._render[obj_id]

    def points(self, obj_id: int) -> np.ndarray:
        if obj_id not in self._pts:
            self._pts[obj_id] = self.dataset.load_model(obj_id, eval=True).vertices
        return self._pts[obj_id]

    def syms(self, obj_id: int) -> tuple[np.ndarray, np.ndarray]:
        if obj_id not in self._syms:
            if obj_id not in self.dataset.models_info:
                raise CvamInputError(self.dataset.root / "models" / "models_info.json", str(obj_id),
                                     "object of a results row is not in models_info")
            self._syms[obj_id] = symmetry_transforms(self.dataset.models_info[obj_id])
        return self._syms[obj_id]


def pair_estimates(objects: ObjectCache, ann: Any, estimates: Sequence[Any]) -> list[dict]:
    """The drawn estimates of one image, each ``{"est", "gt" (GtPose or None), "errors" (dict or None)}``.

    ``ann``: the image's ImageAnnotations; ``estimates``: its PoseEstimate rows (any objects, any order).
    Sorted by object id, then by decreasing score.
    """
    K = ann.camera.K
    by_obj: dict[int, list[Any]] = {}
    for e in estimates:
        by_obj.setdefault(int(e.obj_id), []).append(e)
    pairs: list[dict] = []
    for obj in sorted(by_obj):
        gts = [g for g in ann.gts if int(g.obj_id) == obj]
        ests = sorted(by_obj[obj], key=lambda e: -float(e.score))[: max(1, len(gts))]
        free = list(range(len(gts)))
        for e in ests:
            if not free:
                pairs.append({"est": e, "gt": None, "errors": None})
                continue
            errs = [pose_errors(e, gts[g], K, objects.points(obj), objects.syms(obj)) for g in free]
            best = int(np.argmin([d["mssd_mm"] for d in errs]))
            pairs.append({"est": e, "gt": gts[free[best]], "errors": errs[best]})
            free.pop(best)
    return pairs


def select_images(keys: Sequence[tuple[int, int]], n: int, scene: int | None = None,
                  image: int | None = None) -> list[tuple[int, int]]:
    """Which (scene, image) pairs to draw: ``n`` spread evenly over the sorted ``keys`` (the images with
    estimates), only scene ``scene`` if given, only image ``image`` of it if given."""
    keys = sorted(set(keys))
    if scene is not None:
        keys = [k for k in keys if k[0] == scene]
    if image is not None:
        keys = [k for k in keys if k[1] == image]
    if n <= 0 or len(keys) <= n:
        return keys
    return [keys[i] for i in np.unique(np.linspace(0, len(keys) - 1, n).round().astype(int))]


def _line(p: dict) -> str:
    e, d = p["est"], p["errors"]
    head = f"obj {int(e.obj_id)}  score {float(e.score):.2f}"
    if d is None:
        return head + "  (no GT instance left in this image)"
    return (head + f"  MSSD {d['mssd_mm']:.1f} mm  MSPD {d['mspd_px']:.1f} px  "
            f"dR {d['re_deg']:.1f} deg  dt {d['te_mm']:.1f} mm")


def render_image(objects: ObjectCache, rgb: np.ndarray, ann: Any, estimates: Sequence[Any],
                 title: str = "", hypotheses: dict | None = None) -> tuple[np.ndarray, list[dict]]:
    """The annotated overlay (uint8, image at the top left, panel below) of one image and its pairs; with
    ``hypotheses`` (:func:`cvampose.inference.hypotheses.read_hypotheses`) each drawn estimate's other hypotheses too, and their
    probabilities on its panel line."""
    K = ann.camera.K
    pairs = pair_estimates(objects, ann, estimates)
    model = objects.render_model
    est = [(model(int(p["est"].obj_id)), p["est"].R_m2c, p["est"].t_m2c) for p in pairs]
    gts = [(model(int(p["gt"].obj_id)), p["gt"].R_m2c, p["gt"].t_m2c) for p in pairs if p["gt"] is not None]
    hyps = []
    for p in pairs:
        found = hypotheses.get(estimate_key(p["est"]), []) if hypotheses else []
        hyps += [(model(int(p["est"].obj_id)), h["R"], h["t"]) for h in found[1:]]
        p["line"] = _line(p) + ("  p " + " ".join(f"{h['probability']:.2f}" for h in found) if found else "")
    overlay = draw_pose_overlay(rgb, K, est, gts, hypotheses=hyps)
    tags = [(m, R, t, str(int(p["est"].obj_id))) for (m, R, t), p in zip(est, pairs)]
    return annotate_overlay(overlay, K, tags, [p["line"] for p in pairs], title), pairs


def _index_html(csv_name: str, rows: list[tuple[str, tuple[int, int], list[dict]]]) -> str:
    parts = ["<!DOCTYPE html>", "<html><head><meta charset='utf-8'>",
             f"<title>cvampose vis: {html.escape(csv_name)}</title></head><body>",
             f"<h1>{html.escape(csv_name)}</h1>",
             "<p>Green: estimated pose (model outline); magenta: ground truth; amber (thin): the estimate's other "
             "pose hypotheses, p their probabilities. MSSD / MSPD up to symmetry "
             "(BOP19), dR the smallest rotation error over the symmetries, dt = |t_e - t_g|.</p>"]
    for png, (scene, im), pairs in rows:
        parts.append(f"<h2>scene {scene} image {im}</h2><img src='{html.escape(png)}' alt='scene {scene} "
                     f"image {im}'><ul>")
        parts += [f"<li>{html.escape(p['line'])}</li>" for p in pairs]
        parts.append("</ul>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def _group_by_image(estimates: Sequence[Any]) -> dict[tuple[int, int], list[Any]]:
    per: dict[tuple[int, int], list[Any]] = {}
    for e in estimates:
        per.setdefault((int(e.scene_id), int(e.im_id)), []).append(e)
    return per


def _retire_previous_vis(out: Path, prefix: str) -> None:
    """Before drawing into ``out``: remove an earlier run's ``index.html`` and its drawings (the files named
    ``PREFIX_SCENE_IMAGE.png`` exactly, as only this function writes them), so the folder never shows an index
    or images mixing two runs, not even after a crash (no index then, rather than one that looks complete).
    Other files are left alone."""
    if not out.is_dir():
        return
    (out / "index.html").unlink(missing_ok=True)
    pattern = re.compile(rf"{re.escape(prefix)}_\d{{6}}_\d{{6}}\.png")
    for path in out.iterdir():
        if pattern.fullmatch(path.name) and path.is_file() and not path.is_symlink():
            path.unlink()


def write_vis(dataset: Any, estimates: Sequence[Any], out_dir: str | Path, n: int = 10,
              scene: int | None = None, image: int | None = None, csv_name: str = "results",
              prefix: str = "vis", progress: bool = True, hypotheses: dict | None = None) -> dict:
    """Draw the selected images (:func:`select_images`) into ``OUT/PREFIX_SCENE_IMAGE.png`` and write
    ``OUT/index.html``; returns ``{"images": [...], "index": path, "pngs": [...]}``."""
    per = _group_by_image(estimates)
    known = set(dataset.images())
    unknown = sorted(set(per) - known)
    if unknown:
        raise CvamInputError(csv_name, "scene_id/im_id", f"scene {unknown[0][0]} image {unknown[0][1]} is not in "
                             f"the {dataset.split} split of {dataset.root}")
    foreign = sorted({int(e.obj_id) for e in estimates} - set(dataset.obj_ids))
    if foreign:
        raise CvamInputError(csv_name, "obj_id", f"object {foreign[0]} is not one of the dataset's objects "
                             f"{dataset.obj_ids}")
    keys = select_images(list(per), n, scene, image)
    if not keys:
        field = "--image" if image is not None else "--scene" if scene is not None else "rows"
        raise CvamInputError(csv_name, field, "no estimates for the requested image(s)")
    out = Path(out_dir)
    _retire_previous_vis(out, prefix)
    objects = ObjectCache(dataset)
    rows, pngs = [], []
    for key in tqdm(keys, desc="vis", unit="img", disable=not progress):
        ann = dataset.annotations(*key)
        img, pairs = render_image(objects, read_rgb(dataset.rgb_path(*key)), ann, per[key],
                                  f"{csv_name}: scene {key[0]} image {key[1]}", hypotheses)
        name = f"{prefix}_{key[0]:06d}_{key[1]:06d}.png"
        write_rgb(out / name, img)
        rows.append((name, key, pairs))
        pngs.append(out / name)
    index = out / "index.html"
    write_text(index, _index_html(csv_name, rows))
    return {"images": keys, "index": index, "pngs": pngs}
