"""The report's figures (matplotlib, Agg backend, written atomically as PNG)."""

from __future__ import annotations

import contextlib
import functools
import logging
import warnings
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import numpy as np

from cvampose.fileio import atomic_path

__all__ = ["plot_mspd_recall_boxes", "plot_centre_error_boxes", "plot_reconstruction_grid", "reconstruction_mosaic"]

_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red")

log = logging.getLogger(__name__)


@contextlib.contextmanager
def library_warnings_as_notes(what: str) -> Iterator[None]:
    """Warnings raised by libraries (matplotlib, numpy) while drawing become one logged line of ours each
    (the CLI prints them as notes once the command has succeeded), never a library's multi-line warning on
    stderr with its source path."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    seen = set()
    for w in caught:
        msg = str(w.message).splitlines()[0] if str(w.message) else type(w.message).__name__
        if msg not in seen:
            seen.add(msg)
            log.warning("%s: %s", what, msg)


def _quiet(fn):
    """A figure function whose library warnings are :func:`library_warnings_as_notes`."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with library_warnings_as_notes(f"figure {fn.__name__}"):
            return fn(*args, **kwargs)
    return wrapper


def _plt():
    import matplotlib  # local: matplotlib is slow to import; it loads when the first figure is drawn

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt  # after use("Agg"): pyplot must not pick an interactive backend

    return plt


def _save(fig, path: str | Path, dpi: int = 110) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
    _plt().close(fig)
    return path


def _grouped_boxes(per_method: Mapping[str, Mapping[int, dict]], key: str, ylabel: str, title: str,
                   path: str | Path, ylim: tuple[float, float] | None = None) -> Path:
    plt = _plt()
    bins = sorted({b for d in per_method.values() for b in d})
    methods = list(per_method)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(bins) * max(1, len(methods))), 4.0))
    width = 0.8 / max(1, len(methods))
    drawn: list[str] = []
    for m, name in enumerate(methods):
        data = [per_method[name][b][key] if b in per_method[name] else [] for b in bins]
        pos = [i + (m - (len(methods) - 1) / 2) * width for i in range(len(bins))]
        keep = [(p, d) for p, d in zip(pos, data) if len(d)]
        if not keep:
            continue
        bp = ax.boxplot([d for _, d in keep], positions=[p for p, _ in keep], widths=width * 0.9,
                        patch_artist=True, manage_ticks=False, flierprops={"markersize": 3})
        for patch in bp["boxes"]:
            patch.set_facecolor(_COLORS[m % len(_COLORS)])
            patch.set_alpha(0.6)
        ax.plot([], [], color=_COLORS[m % len(_COLORS)], lw=8, alpha=0.6, label=name)
        drawn.append(name)
    labels = []
    for b in bins:
        n = max((per_method[nm][b]["n"] for nm in methods if b in per_method[nm]), default=0)
        labels.append(f"{10 * b}-{10 * (b + 1)}%\n(n={n})")
    ax.set_xticks(range(len(bins)))
    ax.set_xticklabels(labels, fontsize=8)
    ax.set_xlabel("visible fraction of the object")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if ylim:
        ax.set_ylim(*ylim)
    ax.grid(axis="y", alpha=0.3)
    if drawn:  # a method without data has no box and so no legend entry (an empty legend is not drawn)
        ax.legend(loc="best")
    else:
        ax.text(0.5, 0.5, "no data (no GT-matched estimates)", ha="center", va="center", transform=ax.transAxes)
    return _save(fig, path)


@_quiet
def plot_mspd_recall_boxes(per_method: Mapping[str, Mapping[int, dict]], path: str | Path) -> Path:
    """Box plot of MSPD recall (over thresholds 1..50 px) per 10 % visibility bin, methods side by side.

    ``per_method``: name → :func:`cvampose.eval.analyses.mspd_recall_by_visibility` output.
    """
    return _grouped_boxes(per_method, "recalls", "MSPD recall (thresholds 1..50 px)",
                          "MSPD recall vs visibility", path, ylim=(-0.02, 1.02))


@_quiet
def plot_centre_error_boxes(per_method: Mapping[str, Mapping[int, dict]], path: str | Path) -> Path:
    """Box plot of the projected-centre error (px, Euclidean) per 10 % visibility bin, methods side by side.

    ``per_method``: name → :func:`cvampose.eval.analyses.centre_error_by_visibility` output.
    """
    return _grouped_boxes(per_method, "errors", "centre error |Δc| (px)", "Projected-centre error vs visibility",
                          path)


def reconstruction_mosaic(columns: Sequence[np.ndarray], gap: int = 2) -> np.ndarray:
    """(N, S, S, 3) uint8 image sets side by side as one uint8 picture: row i holds sample i of each set,
    tiles ``gap`` white pixels apart (one image for matplotlib to draw instead of N × columns axes)."""
    sets = [np.asarray(c, np.uint8) for c in columns]
    n, S = len(sets[0]), sets[0].shape[1]
    step = S + gap
    mosaic = np.full((n * step - gap, len(sets) * step - gap, 3), 255, np.uint8)
    for j, images in enumerate(sets):
        for i in range(n):
            mosaic[i * step:i * step + S, j * step:j * step + S] = images[i]
    return mosaic


@_quiet
def plot_reconstruction_grid(
    inputs: np.ndarray,
    outputs: np.ndarray,
    targets: np.ndarray | None,
    path: str | Path,
    row_titles: Sequence[str] | None = None,
) -> Path:
    """One row per sample: input crop | CVAE output | clean target (N, S, S, 3) uint8; targets may be None."""
    plt = _plt()
    columns = [inputs, outputs] + ([targets] if targets is not None else [])
    names = ["input", "output", "clean target"][:len(columns)]
    n, S = len(inputs), np.asarray(inputs).shape[1]
    mosaic = reconstruction_mosaic(columns)
    fig, ax = plt.subplots(figsize=(2.0 * len(columns), 2.0 * n))
    ax.imshow(mosaic, interpolation="nearest")
    ax.set_axis_off()
    step = mosaic.shape[1] / len(columns)
    for j, name in enumerate(names):
        ax.text((j + 0.5) * step, -S * 0.06, name, ha="center", va="bottom", fontsize=9)
    for i, title in enumerate(row_titles or []):
        ax.text(-S * 0.06, (i + 0.5) * mosaic.shape[0] / n, title, ha="right", va="center", rotation=90,
                fontsize=8)
    return _save(fig, path)
