"""The demo's 30-second measurement of this machine: :func:`calibrate` (the figures the time model of
:mod:`cvampose.demo.time_model` scales).

Calibration runs the real code on a handful of images in a temporary folder (removed after): the generator at
the demo's preset, the crop store at the recipe's preprocess settings (clean targets), a few CVAE training
steps, validation batches and encoder batches at the recipe's preset, batch size and dtype (bf16 where
native), and a few steps of each pose head built from the recipe's ``train_heads`` section (widths, rotation
head, batch size), all at the thread count and on the device the stages will use. It keeps the global random
state (torch, numpy, random) and the thread settings as it found them, and records how many cores other
processes kept busy meanwhile (``others_busy_cores``): a prediction is as good as the calibration's moment is
typical of the run.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import random
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Iterable, Iterator

from cvampose.devices import resolve_device
from cvampose.hardware import cpu_ticks
from cvampose.recipes import load_recipe
from cvampose.threads import available_cores, configure_threads


def _seconds_between(stamps: list[float]) -> list[float]:
    return [b - a for a, b in zip(stamps[:-1], stamps[1:])]


class _Timed:
    """An iterable of batches that notes the time each batch is asked for and when the last one is done, so
    the consumer's work on batch i is ``stamps[i + 1] - stamps[i]``. With a ``deadline``
    (``time.perf_counter()`` seconds) it ends early once past it, after ``at_least`` batches."""

    def __init__(self, batches: Iterable[Any], deadline: float = math.inf, at_least: int = 0):
        self.batches, self.deadline, self.at_least = batches, deadline, at_least
        self.stamps: list[float] = []

    def __iter__(self) -> Iterator[Any]:
        for i, batch in enumerate(self.batches):
            now = time.perf_counter()
            if i >= self.at_least and now > self.deadline:
                break
            self.stamps.append(now)
            yield batch
        self.stamps.append(time.perf_counter())

    def seconds(self, skip: int = 0) -> list[float]:
        """The work on each batch after the first ``skip`` ones."""
        return _seconds_between(self.stamps)[skip:]


class _Cycled:
    """``n`` crops of a CropDataset, repeating its rows (a batch of 128 from a store of a few dozen crops)."""

    def __init__(self, dataset, n: int):
        self.dataset, self.n = dataset, int(n)

    def __len__(self) -> int:
        return self.n

    def __getitems__(self, indices):
        return self.dataset.__getitems__([int(i) % len(self.dataset) for i in indices])


class _KeptState:
    """Saves and restores what calibration must leave as it found it: torch's, numpy's and random's global
    generators (CUDA's too where initialised), torch's and OpenCV's thread counts."""

    def __enter__(self) -> "_KeptState":
        # local: numpy and torch load when calibrating, not when `cvampose demo` builds its parser (sizes table)
        import numpy as np
        import torch

        self.py = random.getstate()
        self.np = np.random.get_state()
        self.torch = torch.random.get_rng_state()
        self.cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_available() and torch.cuda.is_initialized() else None
        self.threads = torch.get_num_threads()
        try:
            import cv2  # local: OpenCV is slow to import; loads only when calibrating, and may be missing

            self.cv2 = cv2.getNumThreads()
        except ImportError:  # pragma: no cover - a dependency
            self.cv2 = None
        return self

    def __exit__(self, *exc) -> None:
        # local: numpy and torch load when calibrating (__enter__ loaded them), not when the parser is built
        import numpy as np
        import torch

        random.setstate(self.py)
        np.random.set_state(self.np)
        torch.random.set_rng_state(self.torch)
        if self.cuda is not None:
            torch.cuda.set_rng_state_all(self.cuda)
        torch.set_num_threads(self.threads)
        if self.cv2 is not None:
            import cv2  # local: OpenCV, loaded by __enter__ already; slow to import at the module's top

            cv2.setNumThreads(self.cv2)


def _others_busy_cores(ticks0: list[int], ticks1: list[int], own_cpu_s: float, wall_s: float) -> float | None:
    """How many cores other processes kept busy meanwhile: the machine's non-idle CPU seconds
    (``/proc/stat``) less this process's own, per wall second (None without ``/proc/stat``)."""
    if not any(ticks1) or wall_s <= 0:
        return None
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    idle = lambda t: t[3] + (t[4] if len(t) > 4 else 0)  # noqa: E731  (idle + iowait)
    busy = ((sum(ticks1) - idle(ticks1)) - (sum(ticks0) - idle(ticks0))) / hz
    return round(max(0.0, (busy - own_cpu_s) / wall_s), 2)


def _cpu_seconds() -> float:
    import resource  # local: Unix only, so that the module (and the CLI parser) imports everywhere

    return sum(getattr(resource.getrusage(w), f) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
               for f in ("ru_utime", "ru_stime"))


def _synth_figures(tmp: Path, preset: str, images: int, models_dir: str | None = None) -> dict[str, float]:
    """Seconds per image and fixed seconds of the generator (one process), from two datasets of 2 and
    ``images`` images (the first images of the same seed: the second holds the first's and ``images - 2``
    more), after a 1-image run that loads every module it needs; of the user's meshes with ``models_dir``."""
    # local: numpy and the generator load when calibrating, not when the CLI builds its parser
    from cvampose.synth.generate import SynthConfig, generate_dataset

    def run(folder: str, n: int) -> float:
        cfg = replace(SynthConfig.preset_config(preset), train_images=n, test_images=0, images_per_scene=n)
        start = time.perf_counter()
        generate_dataset(tmp / folder / "synlmo", cfg, models_dir=models_dir, workers=1, progress=False)
        return time.perf_counter() - start

    run("warm", 1)
    small, big = run("small", 2), run("big", images)
    per_image = max(1e-4, (big - small) / (images - 2))
    return {"synth_s_per_image": per_image, "synth_fixed_s": max(0.0, small - 2 * per_image),
            "synth_images": images}


def _crop_figures(tmp: Path, preprocess) -> tuple[dict[str, float], Path]:
    """Seconds per crop (train/val crops with their clean targets, one process) and fixed seconds of
    ``preprocess`` on the small and big calibration datasets; returns them and the big store's folder."""
    # local: numpy and the cropping load when calibrating, not when the CLI builds its parser
    from cvampose.data.preprocess import preprocess_gt
    from cvampose.data.store import read_manifest

    def run(folder: str, overwrite: bool = False) -> tuple[float, int]:
        start = time.perf_counter()
        m = preprocess_gt(tmp / folder / "synlmo", "train_pbr", tmp / folder / "store", config=preprocess,
                          workers=1, progress=False, overwrite=overwrite)
        return time.perf_counter() - start, int(m["train"]["count"]) + int(m["val"]["count"])

    run("small")  # loads the modules
    (small, n_small), (big, n_big) = run("small", overwrite=True), run("big")
    per_crop = max(1e-5, (big - small) / max(1, n_big - n_small))
    store = tmp / "big" / "store"
    if read_manifest(store / "val") is None:  # pragma: no cover - the generator always gives val crops
        raise RuntimeError("calibration: no val crops")
    return {"crop_s_per_crop": per_crop, "crop_fixed_s": max(0.0, small - n_small * per_crop),
            "calibration_crops": n_big}, store


def _median(xs: list[float]) -> float:
    xs = sorted(xs)
    return xs[len(xs) // 2] if len(xs) % 2 else 0.5 * (xs[len(xs) // 2 - 1] + xs[len(xs) // 2])


def _cvae_figures(store: Path, cvae_settings, device, steps: int, warmup: int, tmp: Path,
                  deadline: float) -> tuple[dict, int]:
    """Crops/s of a CVAE training step, of a validation batch and of the latents' encoder, a fresh network
    as ``train cvae`` builds it, through :func:`cvampose.train.fit.fit` (one epoch of ``warmup`` + up to
    ``steps`` batches, fewer once past ``deadline``, at least 1); returns the figures and the latent size."""
    # local: torch and the training code load when calibrating, not when the CLI builds its parser
    import torch

    from cvampose.data.loader import CropDataset
    from cvampose.data.store import CropStore
    from cvampose.models.cvae import Cvae
    from cvampose.train.cvae import cvae_config_for, cvae_loss, pose_setup, with_pose_targets
    from cvampose.train.fit import FitConfig, fit, seed_everything
    from cvampose.train.latents import encode_split

    train = CropDataset(CropStore(store / "train"))
    val = CropDataset(CropStore(store / "val"))
    cfg = cvae_config_for(cvae_settings, len(train.store.objects))
    bf16 = cvae_settings.resolved_bf16(device.type)
    batch = int(cvae_settings.batch_size)
    val_batch = max(batch, 64)  # as train cvae's validation loader
    seed_everything(cvae_settings.seed)
    model = Cvae(cfg).to(device)
    weight = float(cvae_settings.pose_weight)
    pose = pose_setup(cvae_settings, store, train.store, model, len(train.store.objects)) if weight > 0 else None
    if pose is not None:  # the pose-aware code: its heads and targets cost what they cost in train cvae
        model = pose["model"].to(device)
    alpha, bootstrap = float(cvae_settings.alpha), float(cvae_settings.bootstrap)
    val_alpha = alpha if cvae_settings.val_criterion == "elbo" else 0.0

    def loss(a, b):
        return cvae_loss(a, b, pose, weight)

    def batches(dataset, size: int, count: int):
        cycled = _Cycled(dataset, size * count)
        return with_pose_targets((cycled.__getitems__(list(range(i, i + size)))
                                  for i in range(0, len(cycled), size)), pose)

    timed_train = _Timed(batches(train, batch, warmup + steps), deadline, at_least=warmup + 1)
    timed_val = _Timed(batches(val, val_batch, 3))
    fit_cfg = FitConfig(lr=cvae_settings.lr, max_epochs=1, seed=cvae_settings.seed, bf16=bf16,
                        grad_clip=cvae_settings.grad_clip)
    torch.optim.AdamW([torch.zeros(1, requires_grad=True)])  # loads the optimiser's modules before the clock
    start = time.perf_counter()
    fit(model, lambda e: timed_train, lambda e: timed_val, loss(alpha, bootstrap), loss(val_alpha, None),
        fit_cfg, tmp, device=device, progress=False, tensorboard=False)
    fit_s = time.perf_counter() - start
    step_s = _median(timed_train.seconds(skip=warmup))
    val_s = _median(timed_val.seconds(skip=1))
    encode_split(model, _Cycled(train, 256), device, batch_size=256, progress=False)  # warm-up
    enc_n = 256 * 2  # train cvae's latent batches: 256 crops
    start = time.perf_counter()
    encode_split(model, _Cycled(train, enc_n), device, batch_size=256, progress=False)
    enc_s = time.perf_counter() - start
    overhead = fit_s - sum(_seconds_between(timed_train.stamps)) - sum(_seconds_between(timed_val.stamps))
    return {
        "cvae_preset": cvae_settings.preset, "cvae_batch_size": batch, "bf16": bool(bf16),
        "cvae_train_crops_per_s": batch / step_s, "cvae_val_crops_per_s": val_batch / val_s,
        "cvae_encode_crops_per_s": enc_n / enc_s, "cvae_epoch_overhead_s": max(0.0, overhead),
        "cvae_timed_steps": len(timed_train.seconds(skip=warmup)),
    }, int(cfg.latent_dim)


def heads_config_for(heads_settings, latent_dim: int, num_labels: int):
    """The :class:`~cvampose.models.heads.HeadsConfig` of a ``train_heads`` settings object: every field the
    two share (widths parsed from ``W,W,...``), whatever fields they are, so that calibration trains the
    heads the recipe asks for."""
    # local: torch (the heads' modules), not when the CLI builds its parser
    from cvampose.models.heads import HeadsConfig
    from cvampose.train.heads import parse_widths

    values: dict[str, Any] = {"latent_dim": latent_dim, "num_labels": num_labels,
                              "use_labels": bool(getattr(heads_settings, "labels", True))}
    for f in dataclasses.fields(HeadsConfig):
        if f.name in values or not hasattr(heads_settings, f.name):
            continue
        value = getattr(heads_settings, f.name)
        if isinstance(value, str) and isinstance(f.default, tuple):
            value = parse_widths(value, f.name.replace("_", "-"))
        values[f.name] = value
    return HeadsConfig(**values)


def _heads_figures(store: Path, heads_settings, latent_dim: int, device, steps: int, warmup: int, tmp: Path,
                   deadline: float) -> dict[str, Any]:
    """Seconds per training row (a step of the recipe's batch size), per validation row and per row of an
    epoch's posterior draw and shuffle, of the rotation head and of the centre head (the distance head has
    the centre head's widths), each trained with its loss through :func:`cvampose.train.fit.fit` (``warmup``
    + up to ``steps`` steps, fewer once past ``deadline``, at least 1)."""
    # local: torch and the training code load when calibrating, not when the CLI builds its parser
    import torch

    from cvampose.data.store import CropStore
    from cvampose.models.heads import PoseHeads
    from cvampose.train.common import rotation_symmetries
    from cvampose.train.fit import FitConfig, fit, seed_everything
    from cvampose.train.heads import add_grid_targets, minibatches, posterior_sample, rotation_loss_fn

    train_store = CropStore(store / "train")
    meta, objects = train_store.meta, list(train_store.objects)
    cfg = heads_config_for(heads_settings, latent_dim, len(objects))
    rows = int(heads_settings.batch_size) if int(heads_settings.batch_size) > 0 else 4096
    val_rows = 2048
    seed_everything(int(heads_settings.seed))
    heads = PoseHeads(cfg).to(device)
    syms, _ = rotation_symmetries(store, objects)
    syms = [s.to(device) for s in syms]
    g = torch.Generator().manual_seed(0)

    def batch(n: int) -> dict[str, torch.Tensor]:
        pick = torch.arange(n) % len(meta["label"])
        label = torch.as_tensor(meta["label"].astype("int64"))[pick]
        out = {"mu": torch.randn(n, latent_dim, generator=g), "sigma": torch.rand(n, latent_dim, generator=g),
               "y": torch.nn.functional.one_hot(label, len(objects)).float(),
               "R": torch.as_tensor(meta["R"], dtype=torch.float32)[pick],
               "feat": torch.randn(n, cfg.centre_in, generator=g), "dfeat": torch.randn(n, cfg.distance_in, generator=g),
               "centre_t": torch.randn(n, 2, generator=g), "dist_t": torch.randn(n, 1, generator=g)}
        return {k: v.to(device) for k, v in out.items()}

    train_b, val_b = batch(rows), batch(val_rows)
    sigma = float(heads_settings.grid_sigma)
    if cfg.rotation_head == "grid":  # as train heads: the soft labels are computed once per row, not per step
        for b in (train_b, val_b):
            add_grid_targets(b, heads.rotation, syms, sigma)
    rotation_loss = rotation_loss_fn(heads.rotation, syms, heads_settings.rotation_loss == "symmetric", sigma)

    def centre_loss(m, b):
        return {"loss": (m(b["mu"], b["feat"], b["y"]).float() - b["centre_t"]).abs().mean()}

    bf16 = heads_settings.resolved_bf16(device.type)
    fit_cfg = FitConfig(lr=heads_settings.lr, max_epochs=1, seed=int(heads_settings.seed), bf16=bf16)
    figures: dict[str, Any] = {"heads_batch_size": int(heads_settings.batch_size), "heads_bf16": bool(bf16),
                               "rotation_head": cfg.rotation_head,
                               "rotation_hidden": list(cfg.rotation_hidden),
                               "translation_hidden": list(cfg.translation_hidden)}
    denormal = torch.set_flush_denormal(True)  # as train heads
    try:
        halfway = time.perf_counter() + 0.5 * (deadline - time.perf_counter())
        for name, loss, until in (("rotation", rotation_loss, halfway), ("centre", centre_loss, deadline)):
            timed_train = _Timed([train_b] * (warmup + steps), until, at_least=warmup + 1)
            timed_val = _Timed([val_b] * 3)
            fit(getattr(heads, name), lambda e: timed_train, lambda e: timed_val, loss, loss, fit_cfg, tmp / name,
                device=device, progress=False, tensorboard=False)
            figures[f"heads_{name}_s_per_row"] = _median(timed_train.seconds(skip=warmup)) / rows
            figures[f"heads_{name}_val_s_per_row"] = _median(timed_val.seconds(skip=1)) / val_rows
        big = batch(4 * rows)
        start = time.perf_counter()
        for epoch in range(2):
            minibatches(posterior_sample(big, epoch, 0), rows, epoch, 0)
        figures["heads_draw_s_per_row"] = (time.perf_counter() - start) / (2 * 4 * rows)
    finally:
        if denormal:
            torch.set_flush_denormal(False)
    figures.update(_val_score_figures(store))
    return figures


def _val_score_figures(store: Path, rows: int = 32) -> dict[str, Any]:
    """Seconds per val crop of the heads' val score (AR_MSSD/AR_MSPD of one pose per crop, run twice by
    ``train heads``: the heads' poses and the LUT's) and of loading the objects' geometry, on the
    calibration's val crops; None where the val score's code cannot run here (then the model leaves it out)."""
    import numpy as np  # local: numpy loads when calibrating, not when the CLI builds its parser

    try:
        # local: torch, when calibrating; inside the try, so a val score that cannot import counts as absent
        from cvampose.data.store import CropStore
        from cvampose.eval.val_score import load_geometry, pose_ar

        val = CropStore(store / "val")
        meta, objects = val.meta, np.asarray(list(val.objects), np.int64)
        pick = np.arange(rows) % len(meta["label"])
        obj_ids = objects[np.asarray(meta["label"], np.int64)[pick]]
        R, t, K = (np.asarray(meta[k], np.float64)[pick] for k in ("R", "t", "K"))
        source = Path(val.manifest["source"]["dataset"])
        start = time.perf_counter()
        geometry, width = load_geometry(source, sorted(set(obj_ids.tolist())))
        loaded = time.perf_counter()
        pose_ar(R, t + 5.0, R, t, K, obj_ids, geometry, width)
        done = time.perf_counter()
    except Exception:  # noqa: BLE001 - the val score is the heads' business; its absence costs no prediction
        return {"heads_val_score_s_per_crop": None, "heads_geometry_s": None}
    return {"heads_val_score_s_per_crop": (done - loaded) / rows, "heads_geometry_s": loaded - start}


def calibrate(recipe: str = "cpu", synth_preset: str = "demo", threads: int | None = None,
              device: str | None = None, budget_s: float = 30.0, quick: bool = False,
              models_dir: str | None = None) -> dict[str, Any]:
    """Measure this machine with the demo's own code (see the module docstring); returns JSON-ready figures
    (seconds per image and crop of one process, crops/s of the CVAE steps, seconds per head row, the
    processes the synthesis and cropping stages use, the calibration's own seconds and how many cores other
    processes kept busy meanwhile). The training steps stop early where the whole would pass ``budget_s``.
    ``quick``: the fewest images and steps (a test of the code path; rough figures). ``models_dir``: the images
    and crops of the user's meshes (``demo --models``), whose rendering costs what their triangles cost."""
    images, cvae_steps, heads_steps = (4, 2, 2) if quick else (14, 6, 10)
    start, cpu0, ticks0 = time.perf_counter(), _cpu_seconds(), cpu_ticks()
    r = load_recipe(recipe)
    dev = resolve_device(device)
    figures: dict[str, Any] = {"recipe": r.identity(), "synth_preset": synth_preset, "device": dev.type,
                               "synth_workers": max(1, os.cpu_count() or 1), "crop_workers": available_cores()}
    tmp = Path(tempfile.mkdtemp(prefix="cvampose-calibrate-"))
    quiet = logging.getLogger("cvampose")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # the dataset-name note of the temporary dataset is not the user's concern
    try:
        with _KeptState():
            figures["threads"] = configure_threads(threads, opencv=False)
            figures.update(_synth_figures(tmp, synth_preset, images, models_dir))
            crops, store = _crop_figures(tmp, r.resolved("preprocess"))
            figures.update(crops)
            cvae, latent_dim = _cvae_figures(store, r.resolved("train_cvae"), dev, cvae_steps, 2, tmp / "fit",
                                             deadline=start + 0.6 * budget_s)
            figures.update(cvae)
            figures.update(_heads_figures(store, r.resolved("train_heads"), latent_dim, dev, heads_steps, 3,
                                          tmp / "fit-heads", deadline=start + 0.9 * budget_s))
    finally:
        quiet.setLevel(level)
        shutil.rmtree(tmp, ignore_errors=True)
    wall = time.perf_counter() - start
    figures["seconds"] = round(wall, 2)
    figures["others_busy_cores"] = _others_busy_cores(ticks0, cpu_ticks(), _cpu_seconds() - cpu0, wall)
    return {k: (float(f"{v:.4g}") if isinstance(v, float) else v) for k, v in figures.items()}
