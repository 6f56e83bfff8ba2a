"""``cvampose report RUN``: one Markdown page with the AR and MAE tables (CVAM-Pose vs the LUT baseline), the
box plots, reconstruction grids, pose overlays and the run settings; plus ``summary.json`` with the numbers.

Inputs: ``RUN/config.json``, ``RUN/eval/{cvam,lut}.json`` (``cvampose evaluate ... --out``; where refined, also
``{cvam,lut}-unrefined.json``: the refinement section), the results CSVs
in ``RUN/results/`` (``cvam_*.csv``, ``lut_*.csv``), the run's crop store and the BOP dataset (``--dataset``,
else the test store manifest's source). Each missing piece is stated on the page instead of failing.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from cvampose.bop.dataset import BopDataset
from cvampose.bop.images import read_rgb, write_rgb
from cvampose.bop.results import read_results_csv
from cvampose.checks import check_output_dir
from cvampose.data.store import CropStore
from cvampose.errors import CvamInputError
from cvampose.eval.analyses import (
    centre_error_by_visibility,
    mae_tables,
    mspd_recall_by_visibility,
    per_target_records,
    records_from_eval,
)
from cvampose.eval.plots import plot_centre_error_boxes, plot_mspd_recall_boxes, plot_reconstruction_grid
from cvampose.eval.vis import ObjectCache, render_image
from cvampose.fileio import read_json, write_json, write_text
from cvampose.render.object_view import render_target_view
from cvampose.run.folder import REPORT_PAGE, REPORT_SUMMARY, Run, unrefined_method

__all__ = ["build_report", "render_store_targets", "METHODS"]
log = logging.getLogger(__name__)

METHODS = {"cvam": "CVAM-Pose", "lut": "LUT"}
METRICS = ("AR_VSD", "AR_MSSD", "AR_MSPD", "AR")


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{digits}f}" if isinstance(x, (float, np.floating)) else str(x)


def _read_json(path: Path) -> tuple[dict | None, str | None]:
    """(object, None), or (None, what is wrong) for a missing or malformed file (the report notes it)."""
    if not path.is_file():
        return None, "missing"
    try:
        return read_json(path), None
    except CvamInputError as exc:
        return None, exc.problem


class _Page:
    def __init__(self) -> None:
        self.lines: list[str] = []
        self.missing: list[str] = []

    def add(self, *lines: str) -> None:
        self.lines.extend(lines)

    def miss(self, what: str) -> None:
        self.missing.append(what)
        self.lines.append(f"*Not available: {what}.*")
        self.lines.append("")


def _section(page: _Page, name: str, fn, *args) -> Any:
    """Run one section. A broken input (CvamInputError: a corrupt checkpoint, a malformed dataset) stops the
    report with its one-line error before report.md is written; any other failure is stated on the page and
    as one warning line on stderr, never a traceback."""
    try:
        return fn(*args)
    except CvamInputError:
        raise
    except Exception as exc:  # noqa: BLE001 - the report must still be written
        first = (str(exc).splitlines() or [""])[0][:200]
        log.warning("report section %s failed: %s: %s", name, type(exc).__name__, first)
        log.debug("%s failed", name, exc_info=True)
        page.miss(f"{name} ({type(exc).__name__}: {first})")
        return None


def _ar_table(evals: dict[str, dict]) -> list[str]:
    names = [m for m in METHODS if m in evals]
    head = "| object | " + " | ".join(f"{METHODS[m]} {k}" for m in names for k in METRICS) + " | targets |"
    sep = "|" + "---|" * (2 + len(names) * len(METRICS))
    rows = [head, sep]
    mean = "| **mean** | " + " | ".join(_fmt(evals[m].get(k)) for m in names for k in METRICS)
    rows.append(mean + f" | {evals[names[0]].get('n_targets', '–')} |")
    objs = sorted({int(o) for m in names for o in (evals[m].get("per_object") or {})})
    for o in objs:
        cells = []
        n = "–"
        for m in names:
            po = (evals[m].get("per_object") or {})
            d = po.get(str(o), po.get(o, {})) if isinstance(po, dict) else {}
            cells += [_fmt(d.get(k)) for k in METRICS]
            n = d.get("n_targets", n)
        rows.append(f"| {o} | " + " | ".join(cells) + f" | {n} |")
    return rows


def _find_csv(run: Run, method: str, dataset_name: str | None) -> Path | None:
    res = run.results_dir
    if not res.is_dir():
        return None
    cands = sorted(res.glob(f"{method}_*.csv"))
    if dataset_name:
        pref = [c for c in cands if c.name.startswith(f"{method}_{dataset_name}-")]
        cands = pref or cands
    return cands[0] if cands else None


def _dataset_root(run: Run, cfg: dict | None, dataset: str | Path | None) -> Path | None:
    if dataset is not None:
        return Path(dataset)
    store = (cfg or {}).get("store")
    for split in ("test", "train"):
        if store:
            man, _ = _read_json(run.resolve_store(store) / split / "manifest.json")
            src = ((man or {}).get("source") or {}).get("dataset")
            if src and Path(src).is_dir():
                return Path(src)
    return None


def build_report(
    run_dir: str | Path,
    dataset: str | Path | None = None,
    out_dir: str | Path | None = None,
    split: str = "test",
    dataset_name: str | None = None,
    n_recon: int = 6,
    n_overlays: int = 3,
    progress: bool = True,
) -> Path:
    """Write ``OUT/report.md`` (default OUT = ``RUN/report``), its PNGs and ``OUT/summary.json``; returns the page."""
    run = Run.at(run_dir)
    if not run.folder.is_dir():
        raise CvamInputError(run.folder, None, "run folder not found")
    out = Path(out_dir) if out_dir is not None else run.report_dir
    if dataset is not None and not Path(dataset).is_dir():
        raise CvamInputError(dataset, "DATASET", "no such dataset folder")

    check_output_dir(out, "--out", inputs=(dataset,))
    out.mkdir(parents=True, exist_ok=True)
    (out / REPORT_PAGE).unlink(missing_ok=True)  # an older page must not pass for this one if we stop early
    page = _Page()
    summary: dict[str, Any] = {"run": str(run.folder.resolve()), "figures": []}
    page.add(f"# CVAM-Pose report: `{run.folder.resolve()}`", "")

    cfg, err = run.config_or_problem()
    if cfg is None:
        page.add("## Run")
        page.miss(f"`{run.config_path}` ({err})")
    ds_root = _dataset_root(run, cfg, dataset)
    ds = None
    if ds_root is not None:
        ds = _section(page, f"dataset `{ds_root}`", BopDataset, ds_root, split, dataset_name)
    summary["dataset"] = str(ds_root) if ds_root else None

    _val_section(page, run, summary)
    _section(page, "val score per object", _val_objects, page, summary.get("val_score") or {}, ds, summary)
    evals = _accuracy_section(page, run, summary)
    _refinement_section(page, run, evals, summary)
    records, estimates = _read_records(page, run, ds_root, ds, evals, summary, progress)
    _mae_section(page, records, evals, out, summary)
    page.add("## Reconstructions (input | CVAE output | clean target)", "")
    if cfg is None:
        page.miss("reconstructions (no run config)")
    else:
        _section(page, "reconstructions", _reconstructions, page, run, cfg, ds, out, n_recon, summary)
    page.add("## Pose overlays", "")
    if ds is None or not estimates:
        page.miss("pose overlays (need the dataset and a results CSV)")
    else:
        _section(page, "pose overlays", _overlays, page, ds, estimates, out, n_overlays, summary)

    page.add("## Run settings", "")
    if cfg is not None:
        page.add("```json", json.dumps(cfg, indent=2, default=str), "```", "")
    if page.missing:
        page.add("## Missing pieces", "", *[f"- {m}" for m in page.missing], "")
    summary["missing"] = page.missing
    md = out / REPORT_PAGE
    write_text(md, "\n".join(page.lines) + "\n")
    write_json(out / REPORT_SUMMARY, summary)
    return md


def _val_section(page: _Page, run: Run, summary: dict, heads: str = "heads") -> None:
    """The heads' validation score of the test's kind (AR_MSSD, AR_MSPD on the val crops, heads vs LUT,
    written by ``train heads``) beside the mean errors the heads were selected on."""
    cfg, err = run.heads_config_or_problem(heads)
    page.add("## Validation (val crops, before any test figure)", "")
    if cfg is None:
        page.miss(f"heads config `{run.heads_config_path(heads)}` ({err})")
        return
    score, results = cfg.get("val_score", {}), cfg.get("results", {})
    kind = cfg.get("heads", {}).get("rotation_head", "regress")
    if "cvam" in score:
        page.add("| method | AR_MSSD | AR_MSPD | mean |", "| --- | --- | --- | --- |")
        for m in ("cvam", "lut"):
            r = score[m]
            page.add(f"| {METHODS[m]} | {_fmt(r['AR_MSSD'])} | {_fmt(r['AR_MSPD'])} | {_fmt(r['AR_MSSD_MSPD'])} |")
        decoders = score.get("decoders", {})
        for d in ("head", "rerank"):
            if d in decoders:
                r = decoders[d]
                page.add(f"| CVAM-Pose, rotation decoder `{d}` | {_fmt(r['AR_MSSD'])} | {_fmt(r['AR_MSPD'])} | "
                         f"{_fmt(r['AR_MSSD_MSPD'])} |")
        page.add("", f"{score['cvam'].get('crops', '?')} val crops, one estimate each, BOP19 thresholds; "
                 f"rotation head: `{kind}`, rotation decoder: `{score.get('rotation_decoder', 'head')}`.", "")
    else:
        page.add(score.get("note", "no val score in the heads config (trained before it existed)"), "")
    errs = {k: v for name in ("rotation", "centre", "distance") for k, v in results.get(name, {}).items()
            if k.startswith("val_") and k != "val_loss"}
    if errs:
        page.add("Mean val errors of the heads: " + ", ".join(f"{k[4:]} {_fmt(v, 2)}" for k, v in errs.items()), "")
    summary["val_score"] = score


# An object's val score is low under LOW_FLOOR, or under LOW_SHARE of the score of all objects together.
LOW_FLOOR = 0.1
LOW_SHARE = 0.6


def low_objects(score: dict[str, Any]) -> list[tuple[int, float]]:
    """``[(obj_id, its AR_MSSD_MSPD)]`` of the objects whose val score (the heads', ``score["cvam"]`` of a heads
    config's ``val_score``) is low (:data:`LOW_FLOOR`, :data:`LOW_SHARE`); empty where it has no per-object part."""
    cvam = score.get("cvam") or {}
    overall = cvam.get("AR_MSSD_MSPD")
    per = cvam.get("per_object") or {}
    if overall is None:
        return []
    limit = max(LOW_FLOOR, LOW_SHARE * float(overall))
    return [(int(o), float(r["AR_MSSD_MSPD"])) for o, r in sorted(per.items(), key=lambda kv: int(kv[0]))
            if float(r["AR_MSSD_MSPD"]) < limit]


def _val_objects(page: _Page, score: dict, ds: Any, summary: dict) -> None:
    """The val score per object (heads vs LUT) and, for the objects where it is low, what that usually means,
    with what the dataset says of each (plain colour, declared symmetries)."""
    per = (score.get("cvam") or {}).get("per_object")
    if not per:
        return  # heads trained before the per-object score, or no val score at all
    lut = (score.get("lut") or {}).get("per_object") or {}
    page.add("| object | val crops | CVAM-Pose AR_MSSD | AR_MSPD | LUT AR_MSSD | AR_MSPD |",
             "| --- | --- | --- | --- | --- | --- |")
    for o in sorted(per, key=int):
        r, q = per[o], lut.get(o, {})
        page.add(f"| {o} | {r['crops']} | {_fmt(r['AR_MSSD'])} | {_fmt(r['AR_MSPD'])} | {_fmt(q.get('AR_MSSD'))} | "
                 f"{_fmt(q.get('AR_MSPD'))} |")
    page.add("")
    low = low_objects(score)
    summary["val_low_objects"] = [o for o, _ in low]
    if not low:
        return
    facts = []
    for o, value in low:
        what = [f"{value:.2f}"]
        if ds is not None and o in ds.obj_ids:
            colors = ds.load_model(o).vertex_colors
            what.append("plain colour" if colors is None or len(np.unique(colors, axis=0)) == 1 else "vertex-coloured")
            what.append("symmetries declared" if ds.models_info[o].is_symmetric else "no symmetry declared")
        facts.append(f"object {o} ({', '.join(what)})")
    page.add(f"**Low val score** (the mean of AR_MSSD and AR_MSPD under {LOW_FLOOR:g}, or under {100 * LOW_SHARE:.0f} % "
             f"of all objects' {score['cvam']['AR_MSSD_MSPD']:.2f}): {'; '.join(facts)}. This usually means views "
             "that look alike: a plain colour leaves only the silhouette and the shading to tell the rotation, and a "
             "nearly symmetric shape (or a symmetric one without a declared symmetry) looks the same from several "
             "sides. More training images (a larger demo `--size`), the symmetries declared in `models_info.json`, "
             "or texture help; a LUT as low points to the views themselves rather than the heads.", "")


def _accuracy_section(page: _Page, run: Run, summary: dict) -> dict[str, dict]:
    """The AR table and the protocol notes; returns the readable evaluations per method."""
    evals: dict[str, dict] = {}
    page.add("## Accuracy (BOP19 average recall)", "")
    for m in METHODS:
        ev, err = _read_json(run.eval_path(m))
        if ev is None:
            page.miss(f"{METHODS[m]} evaluation `{run.eval_path(m)}` ({err}; run `cvampose evaluate "
                      f"DATASET RESULTS.csv --out {run.eval_path(m)}`)")
        elif not all(k in ev for k in METRICS):
            page.miss(f"{METHODS[m]} evaluation `{run.eval_path(m)}` (lacks {', '.join(METRICS)})")
        else:
            evals[m] = ev
    if not evals:
        return evals
    page.add(*_ar_table(evals), "")
    summary["ar"] = {m: {k: evals[m].get(k) for k in (*METRICS, "n_targets", "n_estimates")}
                     | {"per_object": evals[m].get("per_object", {})} for m in evals}
    page.add("### Protocol", "")
    for m, ev in evals.items():
        proto = ev.get("protocol", "bop")
        text = ("BOP toolkit (`eval_bop19_pose.py`): targets from `test_targets_bop19.json`, misses count as "
                "wrong, recall pooled over all targets" if proto == "bop" else
                "the paper's published script: targets without any estimate dropped, recall averaged per "
                "object, then over objects")
        page.add(f"- {METHODS[m]}: `{proto}` — {text}; {ev.get('n_targets', '?')} targets, "
                 f"{ev.get('n_estimates', '?')} estimates evaluated.")
    summary["protocol"] = {m: ev.get("protocol", "bop") for m, ev in evals.items()}
    page.add("", "AR = mean of AR_VSD (δ 15 mm, τ 0.05–0.5 d), AR_MSSD (0.05–0.5 d) and AR_MSPD "
             "(5–50 px × w/640); symmetries from models_info (step 0.01).", "")
    return evals


def _refinement_section(page: _Page, run: Run, evals: dict[str, dict], summary: dict) -> None:
    """CVAM-Pose and the LUT with and without the refinement, where the unrefined poses were evaluated too
    (``RUN/eval/cvam-unrefined.json``, ``lut-unrefined.json``: the demo's ``predict --no-refine``)."""
    plain = {}
    for m in evals:
        ev, _ = _read_json(run.eval_path(unrefined_method(m)))
        if ev is not None and all(k in ev for k in METRICS):
            plain[m] = ev
    if not plain:
        return
    page.add("## Refinement (render and compare with the object's model)", "",
             "The poses above are refined: each detection's candidate poses (CVAM-Pose: the heads' pose, the "
             "rotation head's modes and the codebook's nearest training rotations; the LUT: its nearest training "
             "poses) are rendered with the mesh and scored against the image, and the best is refined in rotation "
             "and translation. Unrefined: the same method's poses as the heads (or the LUT) give them "
             "(`predict --no-refine`).", "",
             "| method | " + " | ".join(METRICS) + " |", "|---|" + "---:|" * len(METRICS))
    table = {}
    for m in evals:
        for name, ev in (("refined", evals[m]), ("unrefined", plain.get(m))):
            if ev is None:
                continue
            page.add(f"| {METHODS[m]} {name} | " + " | ".join(_fmt(ev.get(k)) for k in METRICS) + " |")
            table.setdefault(m, {})[name] = {k: ev.get(k) for k in METRICS}
    page.add("")
    summary["refinement"] = table


def _read_records(page: _Page, run: Run, ds_root, ds, evals: dict, summary: dict,
                  progress: bool) -> tuple[dict[str, list[dict]], dict[str, list]]:
    """(per-target records, estimates) per method, from the results CSVs and the evaluations (or the dataset)."""
    records: dict[str, list[dict]] = {}
    csvs: dict[str, Path] = {}
    estimates: dict[str, list] = {}
    for m in METHODS:
        csv = _find_csv(run, m, ds.name if ds is not None else Path(os.path.abspath(ds_root)).name if ds_root else None)
        if csv is None:
            continue
        csvs[m] = csv
        est = _section(page, f"results `{csv}`", read_results_csv, csv)
        if est is None:
            continue
        estimates[m] = est
        recs = None
        if m in evals:
            recs = _section(page, f"{METHODS[m]} per-target records", records_from_eval, evals[m], ds, est)
        if recs is None and ds is not None:
            recs = _section(page, f"{METHODS[m]} per-target matching", per_target_records, ds, est, progress)
        if recs is not None:
            records[m] = recs
    summary["results_csv"] = {m: str(p) for m, p in csvs.items()}
    return records, estimates


def _mae_section(page: _Page, records: dict[str, list[dict]], evals: dict, out: Path, summary: dict) -> None:
    """The regression-vs-LUT table (the paper's supplementary table), per object, and the box plots."""
    page.add("## Regression vs look-up table (paper's supplementary table)", "")
    if not records:
        page.miss("per-target errors (need the results CSVs in `RUN/results/` and the evaluations or the dataset)")
        return

    maes = {m: mae_tables(r) for m, r in records.items()}
    summary["mae"] = maes
    page.add("| method | rotation AR_MSPD | centre MAE (px, ‖Δc‖₂) | centre MAE x / y (px) | distance MAE (mm, \\|ΔT_z\\|) | matched / targets |",
             "|---|---|---|---|---|---|")
    for m, t in maes.items():
        o = t["overall"]
        ar = evals.get(m, {}).get("AR_MSPD")
        page.add(f"| {METHODS[m]} | {_fmt(ar)} | {_fmt(o['centre_px'], 2)} | {_fmt(o['centre_x_px'], 2)} / "
                 f"{_fmt(o['centre_y_px'], 2)} | {_fmt(o['distance_mm'], 1)} | {o['n_matched']} / {o['n_targets']} |")
    page.add("", "MAE over targets with an attached estimate (greedy by score, lowest MSPD, no threshold); "
             "centre = projection of t through K.", "")
    objs = sorted({o for t in maes.values() for o in t["per_object"]})
    page.add("| object | " + " | ".join(f"{METHODS[m]} centre px | {METHODS[m]} distance mm" for m in maes) + " |",
             "|" + "---|" * (1 + 2 * len(maes)))
    for o in objs:
        cells = []
        for m, t in maes.items():
            d = t["per_object"].get(o, {})
            cells += [_fmt(d.get("centre_px"), 2), _fmt(d.get("distance_mm"), 1)]
        page.add(f"| {o} | " + " | ".join(cells) + " |")
    page.add("")
    _section(page, "box plots", _box_plots, page, records, out, summary)


def _box_plots(page: _Page, records: dict[str, list[dict]], out: Path, summary: dict) -> None:
    rec = {METHODS[m]: mspd_recall_by_visibility(r) for m, r in records.items()}
    cen = {METHODS[m]: centre_error_by_visibility(r) for m, r in records.items()}
    plot_mspd_recall_boxes(rec, out / "mspd_recall_vs_visibility.png")
    plot_centre_error_boxes(cen, out / "centre_error_vs_visibility.png")
    summary["figures"] += ["mspd_recall_vs_visibility.png", "centre_error_vs_visibility.png"]
    summary["mspd_recall_by_visibility"] = {
        name: {d["label"]: {"n": d["n"], "median_recall": float(np.median(d["recalls"]))} for d in v.values()}
        for name, v in rec.items()}
    summary["centre_error_by_visibility"] = {
        name: {d["label"]: {"n": d["n"], "median_px": float(np.median(d["errors"]))} for d in v.values()}
        for name, v in cen.items()}
    page.add("MSPD recall per 10 % visibility bin (each box: the recalls at thresholds 1..50 px):", "",
             "![MSPD recall vs visibility](mspd_recall_vs_visibility.png)", "",
             "Projected-centre error per visibility bin (matched targets):", "",
             "![centre error vs visibility](centre_error_vs_visibility.png)", "")


def _reconstructions(page: _Page, run: Run, cfg: dict, ds: Any, out: Path, n: int, summary: dict) -> None:
    # local: torch, which only this section of the report needs
    from cvampose.inference.predict import Predictor

    store = cfg.get("store", "")
    store_root = run.resolve_store(store) if store else Path(store)
    pred = Predictor(run.load_cvae(device="cpu"), None, None, cfg["objects"], cfg["crop_size"],
                     cfg.get("border", "pad"), device="cpu")
    made = _val_grid(page, pred, store_root / "val", out, n, summary)
    if ds is not None:
        made = _test_grid(page, pred, store_root, ds, out, n, summary) or made
    if not made:
        page.miss(f"reconstructions (no val/test crop store under `{store_root}`)")


def _spread(idx: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` entries of ``idx``, evenly spread."""
    return idx[np.unique(np.linspace(0, len(idx) - 1, min(n, len(idx))).astype(int))]


def _val_grid(page: _Page, pred: Any, val_dir: Path, out: Path, n: int, summary: dict) -> bool:
    """Input | reconstruction | stored target of ``n`` validation crops; False if there is no val store."""
    if not (val_dir / "manifest.json").is_file():
        return False
    st = CropStore(val_dir)
    if not len(st) or st.targets is None:
        return False
    idx = _spread(np.arange(len(st)), n)
    inputs = np.asarray(st.inputs[idx])
    rec = pred.reconstruct(inputs, st.meta["label"][idx])
    plot_reconstruction_grid(inputs, rec, np.asarray(st.targets[idx]), out / "reconstructions_val.png",
                             [f"obj {int(o)}" for o in st.meta["obj_id"][idx]])
    page.add("Validation crops (targets from the store):", "", "![val reconstructions](reconstructions_val.png)", "")
    summary["figures"].append("reconstructions_val.png")
    return True


def _target_view(store_root: Path) -> tuple[str, int, str]:
    """(target view, supersample, where it came from) of the run's training targets (train manifest)."""
    man, err = _read_json(store_root / "train" / "manifest.json")
    view = (man or {}).get("target_view")
    if not view:
        return "camera", 2, f"`camera` (no target view in `{store_root / 'train' / 'manifest.json'}`: {err or 'absent'})"
    return str(view), int(man.get("target_supersample") or 2), f"`{view}`, the run's `--target-view`"


def render_store_targets(store: Any, idx: np.ndarray, objects: Any, view: str, size: int,
                         supersample: int = 2) -> np.ndarray:
    """Clean targets (len(idx), size, size, 3) uint8 of crops ``idx`` of a CropStore, rendered at each row's
    GT pose (meta ``R``, ``t``, ``K``, ``bbox``) as ``preprocess --target-view view`` renders them.
    ``objects``: a :class:`cvampose.eval.vis.ObjectCache` of the dataset."""
    m = store.meta
    return np.stack([render_target_view(objects.render_model(int(m["obj_id"][i])), view, m["R"][i], m["t"][i],
                                        m["K"][i], m["bbox"][i], size, supersample=supersample) for i in idx])


def _test_grid(page: _Page, pred: Any, store_root: Path, ds: Any, out: Path, n: int, summary: dict) -> bool:
    """Input | reconstruction | clean target rendered as the run's ``--target-view`` of ``n`` test crops with
    a GT pose; False if there is no test store or no crop with GT."""
    test_dir = store_root / "test"
    if not (test_dir / "manifest.json").is_file():
        return False
    st = CropStore(test_dir)
    has_gt = np.nonzero(np.isfinite(st.meta["R"]).all(axis=(1, 2)))[0] if len(st) else np.zeros(0, int)
    if not len(has_gt):
        return False
    view, ss, said = _target_view(store_root)
    idx = _spread(has_gt, n)
    inputs = np.asarray(st.inputs[idx])
    rec = pred.reconstruct(inputs, st.meta["label"][idx])
    targets = render_store_targets(st, idx, ObjectCache(ds), view, pred.crop_size, ss)
    m = st.meta
    plot_reconstruction_grid(inputs, rec, targets, out / "reconstructions_test.png",
                             [f"obj {int(m['obj_id'][i])} vis {m['visib_fract'][i]:.2f}" for i in idx])
    page.add(f"Test crops (clean targets rendered at the GT pose as target view {said}):", "",
             "![test reconstructions](reconstructions_test.png)", "")
    summary["figures"].append("reconstructions_test.png")
    summary["test_target_view"] = view
    return True


def _overlays(page: _Page, ds: Any, estimates: dict[str, list], out: Path, n: int, summary: dict) -> None:
    """The ``n`` images with the most estimates, drawn per method by :func:`cvampose.eval.vis.render_image`."""
    first = estimates.get("cvam") or next(iter(estimates.values()))
    counts: dict[tuple[int, int], int] = {}
    for e in first:
        counts[(e.scene_id, e.im_id)] = counts.get((e.scene_id, e.im_id), 0) + 1
    images = sorted(counts, key=lambda k: (-counts[k], k))[:n]
    objects = ObjectCache(ds)
    page.add("Green: the model outline at the estimated pose (per object the top estimates, as many as it has GT "
             "instances); magenta: its ground truth; errors in the panel (MSSD, MSPD up to symmetry).", "")
    for key in sorted(images):
        ann = ds.annotations(*key)
        rgb = read_rgb(ds.rgb_path(*key))
        for m, ests in estimates.items():
            rows = [e for e in ests if (e.scene_id, e.im_id) == key]
            img, _ = render_image(objects, rgb, ann, rows, f"{METHODS.get(m, m)}: scene {key[0]} image {key[1]}")
            name = f"overlay_{m}_{key[0]:06d}_{key[1]:06d}.png"
            write_rgb(out / name, img)
            page.add(f"![{METHODS.get(m, m)} scene {key[0]} image {key[1]}]({name})")
            summary["figures"].append(name)
        page.add("")
