"""A trained run folder, opened and checked in one place: :class:`Run`.

``train cvae`` makes a run folder and ``train heads`` adds heads to it; both trainers, and every reader (the
Predictor, the export, the LUT, the report, the demo and the ablations), take the paths of the folder's files
and their checked contents from a :class:`Run`, so the layout is written down here and nowhere else::

    RUN/config.json                the run's record (:class:`RunConfig`): objects in label order, crop size,
                                   border, the crop store, the CVAE config, the training settings
    RUN/cvae/                      the CVAE's training folder (:class:`FitFiles`) and summary.json
    RUN/latents/SPLIT.safetensors  mu, logvar and the store row of every crop of a store split
    RUN/NAME/                      a heads folder (``--heads NAME``, default ``heads``): model.safetensors,
                                   config.json, metrics.csv, and one training folder per head
    RUN/export/NAME.onnx           the ONNX export of the heads NAME (+ .json)
    RUN/results/, eval/, report/, vis/   what the commands write (never an input of a later command)

``Run(folder)`` names paths and reads nothing. :attr:`Run.config` reads ``config.json`` on first use and keeps
it (``Run.open(folder)`` reads it at once); each value is checked where it is first asked for, once (a missing
key or a bad value is a CvamInputError naming the file and the key). A relative store path is relative to the
run folder, for the heads, the LUT, the latents and the report alike. The weights load with torch
(:meth:`Run.load_cvae`, :meth:`Run.load_heads`, :meth:`Run.load_latents`); opening a run does not load it.
Heads and latents record the SHA-1 of the CVAE they came from, and the run the SHA-1 of the store's
manifests, so stale ones are refused where they are loaded.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cvampose.checks import check_finite_tensors, store_inputs
from cvampose.data.store import manifest_fingerprints
from cvampose.errors import CvamInputError
from cvampose.fileio import read_json, write_json

__all__ = ["BORDERS", "OUTPUT_FOLDERS", "REPORT_PAGE", "REPORT_SUMMARY", "FitFiles", "Run", "RunConfig", "check_made_from", "check_run_values",
           "file_sha1", "heads_name", "run_config_value", "store_path"]

BORDERS = ("pad", "clip")
OUTPUT_FOLDERS = ("results", "eval", "report", "vis")
"""Folders of a run that commands write their outputs into (never inputs of a later command)."""
RESERVED_NAMES = ("cvae", "latents", "export", "results", "eval", "report")
"""Folders of a run that no heads folder may be called."""
REPORT_PAGE, REPORT_SUMMARY = "report.md", "summary.json"
"""The files of a report folder (``RUN/report/`` or ``cvampose report --out DIR``)."""


UNREFINED_SUFFIX = "-unrefined"  # a method's poses before the refinement (cvam-unrefined, lut-unrefined)


def unrefined_method(method: str) -> str:
    """The name of ``method``'s unrefined poses in the results and eval files (``cvam`` → ``cvam-unrefined``)."""
    return method + UNREFINED_SUFFIX


def heads_name(value: Any, flag: str = "--heads") -> str:
    """The name of a heads folder inside a run (``--heads NAME`` of the writer and of every reader): a plain
    folder name, not one of the run's own folders; else a CvamInputError naming ``flag``."""
    if not isinstance(value, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", value) \
            or value in RESERVED_NAMES:
        raise CvamInputError(None, flag, f"must be a plain folder name other than {', '.join(RESERVED_NAMES[:-1])} "
                             f"and {RESERVED_NAMES[-1]}, got {value!r}")
    return value


def run_config_value(cfg: dict, key: str, path: Any = None, default: Any = ...) -> Any:
    """``cfg[key]`` of a run config (``RUN/config.json``, as ``train cvae`` writes it); else ``default``,
    or a CvamInputError where none is given."""
    if key not in cfg:
        if default is not ...:
            return default
        raise CvamInputError(path, key, "missing key in run config")
    return cfg[key]


def _check_objects(objects: Any, path: Path) -> list[int]:
    if (not isinstance(objects, list) or not objects or len(set(map(repr, objects))) != len(objects)
            or not all(isinstance(o, int) and not isinstance(o, bool) and o >= 0 for o in objects)):
        raise CvamInputError(path, "objects", f"expected a non-empty list of distinct obj ids, got {objects!r:.60}")
    return list(objects)


def _check_crop_size(crop_size: Any, path: Path) -> int:
    if isinstance(crop_size, bool) or not isinstance(crop_size, int) or not 1 <= crop_size <= 4096:
        raise CvamInputError(path, "crop_size", f"expected an integer in 1..4096, got {crop_size!r:.40}")
    return int(crop_size)


def _check_border(border: Any, path: Path) -> str:
    if border not in BORDERS:
        raise CvamInputError(path, "border", f"must be one of {', '.join(BORDERS)}, got {border!r:.40}")
    return str(border)


def check_run_values(objects: Any, crop_size: Any, border: Any, path: Path) -> tuple[list[int], int, str]:
    """A run config's object ids (distinct ints), crop size (int 1..4096) and border (pad | clip), checked."""
    return _check_objects(objects, path), _check_crop_size(crop_size, path), _check_border(border, path)


def store_path(run_dir: str | os.PathLike, store: str | os.PathLike) -> Path:
    """The crop store a run config names: an absolute path as it is, a relative one under the run folder."""
    store = Path(store)
    return store if store.is_absolute() else (Path(run_dir) / store).resolve()


def file_sha1(path: str | os.PathLike) -> str | None:
    """SHA-1 of a file's bytes (None if it does not exist): what a later artifact records it was made from."""
    path = Path(path)
    if not path.is_file():
        return None
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def check_made_from(recorded: Any, source: str | os.PathLike, path: Path, field: str, remedy: str) -> None:
    """Refuse an artifact whose recorded SHA-1 of ``source`` differs from the file now there (stale)."""
    if not recorded:
        return  # made before fingerprints were recorded
    now = file_sha1(source)
    if now is not None and now != recorded:
        raise CvamInputError(path, field, f"made from another {Path(source).name} than the one now in the run "
                             f"(it was retrained since); {remedy}")


@dataclass(frozen=True)
class FitFiles:
    """What :func:`cvampose.train.fit.fit` writes into its folder (``RUN/cvae``, ``RUN/NAME/rotation``, ...)."""

    folder: Path

    @property
    def best(self) -> Path:
        """The weights of the best epoch by validation loss (what the readers load)."""
        return self.folder / "model.safetensors"

    @property
    def last(self) -> Path:
        """The weights of the last checkpointed epoch."""
        return self.folder / "last.safetensors"

    @property
    def state(self) -> Path:
        """Weights, optimiser, scheduler and random state of the last checkpoint: ``--resume``'s commit point."""
        return self.folder / "state.safetensors"

    @property
    def state_json(self) -> Path:
        """The state's JSON part, readable without safetensors."""
        return self.folder / "state.json"

    @property
    def metrics(self) -> Path:
        """One CSV row per epoch."""
        return self.folder / "metrics.csv"

    @property
    def tensorboard(self) -> Path:
        """TensorBoard events, where TensorBoard is installed."""
        return self.folder / "tb"

    def restart_order(self) -> tuple[Path, ...]:
        """Every checkpoint file, in the order a fresh start removes them (the commit point first)."""
        return self.state, self.state_json, self.last, self.best, self.metrics


class RunConfig:
    """``RUN/config.json`` of one run folder; each value is checked when it is first asked for."""

    def __init__(self, folder: str | os.PathLike, values: dict) -> None:
        self.folder = Path(folder)
        self.values = values
        """The file's JSON object as read."""

    @property
    def path(self) -> Path:
        return Run(self.folder).config_path

    def value(self, key: str, default: Any = ...) -> Any:
        """``config.json[key]``; else ``default``, or a CvamInputError ("missing key in run config")."""
        return run_config_value(self.values, key, self.path, default)

    @functools.cached_property
    def objects(self) -> list[int]:
        """The obj ids in label order (a non-empty list of distinct ints)."""
        return _check_objects(self.value("objects"), self.path)

    @functools.cached_property
    def crop_size(self) -> int:
        """The side of the square crops the CVAE was trained on (px, 1..4096)."""
        return _check_crop_size(self.value("crop_size"), self.path)

    @functools.cached_property
    def border(self) -> str:
        """How crops past the image edge were filled (``pad`` | ``clip``; ``pad`` where not recorded)."""
        return _check_border(self.value("border", default="pad"), self.path)

    def crop_values(self) -> tuple[list[int], int, str]:
        """(objects, crop_size, border), every one checked: what a Predictor or an export needs."""
        objects, crop_size = self.value("objects"), self.value("crop_size")
        border = self.value("border", default="pad")
        return check_run_values(objects, crop_size, border, self.path)

    def check_recorded(self) -> None:
        """Check the objects and, where recorded, the crop size and the border (what the heads need)."""
        self.objects  # noqa: B018 - checks
        if "crop_size" in self.values:
            self.crop_size  # noqa: B018 - checks
        self.border  # noqa: B018 - checks

    @functools.cached_property
    def latent_dim(self) -> int:
        """The CVAE's latent size (``cvae.latent_dim``)."""
        try:
            return int(self.value("cvae")["latent_dim"])
        except (KeyError, TypeError, ValueError):
            raise CvamInputError(self.path, "cvae.latent_dim", "missing or not an integer") from None

    def store_root(self) -> Path:
        """The crop store the run was trained on (``store``), a relative path resolved under the run folder."""
        store = self.value("store")
        if not isinstance(store, str) or not store:
            raise CvamInputError(self.path, "store", f"expected the store folder as a string, got {store!r:.40}")
        return store_path(self.folder, store)


class Run:
    """One run folder: the paths of its files (nothing read) and, asked for, its checked contents (module
    docstring). Paths keep the folder as it was given, so messages name it as the user typed it."""

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        self._heads_configs: dict[str, dict] = {}

    @classmethod
    def at(cls, run: "Run | str | os.PathLike") -> "Run":
        """``run`` itself if it is a Run, else the Run of that folder (nothing read yet)."""
        return run if isinstance(run, Run) else cls(run)

    @classmethod
    def open(cls, run: "Run | str | os.PathLike") -> "Run":
        """:meth:`at`, with ``config.json`` read now: no folder or no ``config.json`` is a CvamInputError."""
        run = cls.at(run)
        run.config  # noqa: B018 - reads and keeps it
        return run

    def __repr__(self) -> str:
        return f"Run({str(self.folder)!r})"

    # ------------------------------------------------------------------ config.json
    @property
    def config_path(self) -> Path:
        return self.folder / "config.json"

    @functools.cached_property
    def config(self) -> RunConfig:
        """``RUN/config.json``, read once; no folder or no file is a CvamInputError."""
        if not self.folder.is_dir():
            raise CvamInputError(self.folder, None, "no such run folder (train the CVAE first)")
        if not self.config_path.is_file():
            raise CvamInputError(self.config_path, None, "missing: not a run folder (train the CVAE first)")
        return RunConfig(self.folder, read_json(self.config_path))

    def config_or_problem(self) -> tuple[dict | None, str | None]:
        """``(config.json's object, None)``, or ``(None, what is wrong)`` (``missing``, or the reader's problem)
        for a reader that states a missing piece instead of failing (the report)."""
        if not self.config_path.is_file():
            return None, "missing"
        try:
            return self.config.values, None
        except CvamInputError as exc:
            return None, exc.problem

    def write_config(self, values: dict) -> None:
        """Write ``RUN/config.json`` (atomically; ``train cvae``); the next :attr:`config` reads it again."""
        write_json(self.config_path, values)
        self.__dict__.pop("config", None)

    def store_root(self) -> Path:
        """The crop store the run was trained on (:meth:`RunConfig.store_root`)."""
        return self.config.store_root()

    def resolve_store(self, store: str | os.PathLike) -> Path:
        """A store path as a run config names it, resolved as :meth:`store_root` resolves the run's own."""
        return store_path(self.folder, store)

    # ------------------------------------------------------------------ the CVAE and its latents
    @property
    def cvae_dir(self) -> Path:
        return self.folder / "cvae"

    @property
    def cvae_files(self) -> FitFiles:
        """The CVAE's training folder (``--resume`` continues from its state)."""
        return FitFiles(self.cvae_dir)

    @property
    def cvae_weights_path(self) -> Path:
        """The best CVAE (``RUN/cvae/model.safetensors``)."""
        return self.cvae_files.best

    @property
    def cvae_summary_path(self) -> Path:
        return self.cvae_dir / "summary.json"

    def cvae_sha1(self) -> str | None:
        """SHA-1 of the best CVAE's file (None if there is none): what heads and latents record."""
        return file_sha1(self.cvae_weights_path)

    @property
    def latents_dir(self) -> Path:
        return self.folder / "latents"

    def latents_path(self, split: str) -> Path:
        """``RUN/latents/<split>.safetensors``."""
        return self.latents_dir / f"{split}.safetensors"

    # ------------------------------------------------------------------ heads folders
    def heads_dir(self, name: str = "heads") -> Path:
        """``RUN/<name>/``, a heads folder (``--heads NAME``)."""
        return self.folder / name

    def heads_weights_path(self, name: str = "heads") -> Path:
        return self.heads_dir(name) / "model.safetensors"

    def heads_config_path(self, name: str = "heads") -> Path:
        return self.heads_dir(name) / "config.json"

    def heads_metrics_path(self, name: str = "heads") -> Path:
        return self.heads_dir(name) / "metrics.csv"

    def head_dir(self, name: str, head: str) -> Path:
        """The training folder of one head (``rotation``, ``centre``, ``distance``) of the heads ``name``."""
        return self.heads_dir(name) / head

    def heads_config(self, name: str = "heads") -> dict:
        """``RUN/<name>/config.json`` as read (once per Run)."""
        if name not in self._heads_configs:
            self._heads_configs[name] = read_json(self.heads_config_path(name))
        return self._heads_configs[name]

    def heads_config_or_problem(self, name: str = "heads") -> tuple[dict | None, str | None]:
        """As :meth:`config_or_problem`, for ``RUN/<name>/config.json``."""
        if not self.heads_config_path(name).is_file():
            return None, "missing"
        try:
            return self.heads_config(name), None
        except CvamInputError as exc:
            return None, exc.problem

    def write_heads_config(self, name: str, values: dict) -> None:
        """Write ``RUN/<name>/config.json`` (atomically; ``train heads``)."""
        write_json(self.heads_config_path(name), values)
        self._heads_configs.pop(name, None)

    def rotation_decoder(self, heads: str = "heads") -> str:
        """The rotation decoder ``train heads`` chose for ``RUN/<heads>/`` (:mod:`cvampose.inference.rerank`):
        ``head`` or ``rerank`` (``head`` where the config predates the choice or is missing: loading the heads
        says so)."""
        path = self.heads_config_path(heads)
        if not path.is_file():
            return "head"
        decoder = self.heads_config(heads).get("rotation_decoder", "head")
        if decoder not in ("head", "rerank"):
            raise CvamInputError(path, "rotation_decoder", f"must be 'head' or 'rerank', got {decoder!r}")
        return decoder

    # ------------------------------------------------------------------ the commands' outputs
    @property
    def export_dir(self) -> Path:
        return self.folder / "export"

    def export_path(self, heads: str = "heads") -> Path:
        """Where ``predict --backend onnx`` keeps the export of the heads ``heads``: ``RUN/export/<heads>.onnx``."""
        return self.export_dir / f"{heads}.onnx"

    def export_sources(self, heads: str = "heads") -> dict[str, Path]:
        """The run's files an export of ``heads`` is made from, by their path inside the run folder."""
        files = (self.config_path, self.cvae_weights_path, self.heads_weights_path(heads),
                 self.heads_config_path(heads))
        return {p.relative_to(self.folder).as_posix(): p for p in files}

    @property
    def results_dir(self) -> Path:
        return self.folder / "results"

    def results_path(self, file_name: str) -> Path:
        """A results CSV in ``RUN/results/`` (named as the BOP toolkit reads it: ``METHOD_DATASET-SPLIT.csv``)."""
        return self.results_dir / file_name

    @property
    def eval_dir(self) -> Path:
        return self.folder / "eval"

    def eval_path(self, method: str) -> Path:
        """The evaluation of a method's results in ``RUN/eval/`` (``RUN/eval/<method>.json``)."""
        return self.eval_dir / f"{method}.json"

    @property
    def report_dir(self) -> Path:
        return self.folder / "report"

    @property
    def report_path(self) -> Path:
        """The report's page (``RUN/report/report.md``)."""
        return self.report_dir / REPORT_PAGE

    @property
    def report_summary_path(self) -> Path:
        return self.report_dir / REPORT_SUMMARY

    def inputs(self, with_export: bool = True) -> list[Path]:
        """What the run folder holds as inputs of the commands that read it, for the output guard: its
        ``config.json``, ``cvae/``, ``latents/``, every heads folder (a folder with a ``config.json`` or
        ``model.safetensors``), ``export/`` (unless ``with_export`` is False: ``cvampose export`` writes there),
        the crop store its ``config.json`` names and the dataset folders that store was cut from. Not the
        output folders (:data:`OUTPUT_FOLDERS`). Unreadable parts are skipped (their reader reports them)."""
        out = [self.config_path, self.cvae_dir, self.latents_dir]
        if with_export:
            out.append(self.export_dir)
        with contextlib.suppress(OSError):
            out += [d for d in self.folder.iterdir() if d.is_dir() and d.name not in OUTPUT_FOLDERS + ("export",)
                    and (self.heads_config_path(d.name).is_file() or self.heads_weights_path(d.name).is_file())]
        try:
            store = self.config.values.get("store")
        except (CvamInputError, OSError):
            store = None
        if isinstance(store, str) and store:
            out += store_inputs(store)
        return out

    # ------------------------------------------------------------------ weights (torch)
    def load_cvae(self, device: Any = None):
        """The best CVAE of the run (``RUN/cvae/model.safetensors``), rebuilt from ``RUN/config.json``, on
        ``device`` (:func:`cvampose.devices.resolve_device`); eval mode. A pose-aware run's file also holds
        the pose heads' ``pose.*`` tensors: only its ``cvae.*`` part is loaded."""
        # local: torch and the networks load with the weights, not when a run folder is opened for its paths
        from cvampose.devices import resolve_device
        from cvampose.models.cvae import Cvae
        from cvampose.models.presets import CvaeConfig
        from cvampose.run.checkpoint import dataclass_from_dict, load_module_weights

        cfg = self.config.values
        if "cvae" not in cfg:
            raise CvamInputError(self.config_path, "cvae", "missing: not a cvampose run folder")
        model = Cvae(dataclass_from_dict(CvaeConfig, cfg["cvae"], self.config_path, "cvae"))
        model.to(resolve_device(device))
        load_module_weights(self.cvae_weights_path, model, prefix="cvae." if "pose_heads" in cfg else "")
        return model.eval()

    def load_heads(self, name: str = "heads", device: Any = None):
        """``(PoseHeads, HeadCoding)`` of ``RUN/<name>/``, eval mode, rebuilt from JSON + safetensors; no
        trained heads there, or heads of another CVAE than the run's, is a CvamInputError."""
        # local: torch and the networks load with the weights, not when a run folder is opened for its paths
        from cvampose.devices import resolve_device
        from cvampose.models.heads import HeadsConfig, PoseHeads
        from cvampose.run.checkpoint import coding_from_dict, dataclass_from_dict, load_module_weights

        weights = self.heads_weights_path(name)
        if not weights.is_file():
            raise CvamInputError(weights, None, "missing: train the heads first")
        cfg_path, cfg = self.heads_config_path(name), self.heads_config(name)
        for key in ("heads", "coding"):
            if key not in cfg:
                raise CvamInputError(cfg_path, key, "missing: not a heads config written by `cvampose train heads`")
        check_made_from(cfg.get("cvae_sha1"), self.cvae_weights_path, cfg_path, "cvae_sha1",
                        f"rerun `cvampose train heads {self.folder} --heads {name}`")
        heads = PoseHeads(dataclass_from_dict(HeadsConfig, cfg["heads"], cfg_path, "heads"))
        heads.to(resolve_device(device))
        load_module_weights(weights, heads)
        try:
            coding = coding_from_dict(cfg["coding"])
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            raise CvamInputError(cfg_path, "coding", f"cannot rebuild the head coding ({exc})") from None
        return heads.eval(), coding

    def check_store_unchanged(self, split: str) -> None:
        """Refuse a run whose crop store split was rebuilt since the CVAE was trained on it: ``RUN/config.json``
        records the SHA-1 of each split's manifest (``store_manifests``); the latents of a rebuilt split describe
        other crops (even with the same counts). Runs without the record, or whose store cannot be found, pass
        (their readers report what is missing)."""
        try:
            cfg = self.config.values
        except CvamInputError:
            return
        recorded, store = cfg.get("store_manifests"), cfg.get("store")
        if not isinstance(recorded, dict) or split not in recorded or not isinstance(store, str) or not store:
            return
        store = self.resolve_store(store)
        now = manifest_fingerprints(store).get(split)
        if now is not None and now != recorded[split]:
            raise CvamInputError(store / split / "manifest.json", None,
                                 f"the store was rebuilt since the run {self.folder} was trained on it (config.json "
                                 f"store_manifests.{split} differs): the run's latents describe other crops; train "
                                 "the CVAE again on this store, or use the store it was trained on")

    def load_latents(self, split: str) -> dict:
        """``RUN/latents/<split>.safetensors`` as a dict of tensors (mu (N, n), logvar (N, n), index (N,)),
        checked: made from the run's CVAE, of the store split as it was, finite, of matching shapes; a missing
        file is a CvamInputError."""
        # local: torch and safetensors load with the latents, not when a run folder is opened for its paths
        from cvampose.run.checkpoint import load_tensors

        path = self.latents_path(split)
        if not path.is_file():
            raise CvamInputError(path, None, "missing: train the CVAE first (`cvampose train cvae`), which extracts latents")
        tensors, metadata = load_tensors(path)
        check_made_from(metadata.get("cvae_sha1"), self.cvae_weights_path, path, "cvae_sha1",
                        f"rerun `cvampose train cvae --out {self.folder} --resume` to extract them again")
        self.check_store_unchanged(split)
        for key in ("mu", "logvar", "index"):
            if key not in tensors:
                raise CvamInputError(path, key, "missing tensor")
        check_finite_tensors(tensors, path)
        mu, logvar, index = tensors["mu"], tensors["logvar"], tensors["index"]
        if mu.ndim != 2 or logvar.shape != mu.shape:
            raise CvamInputError(path, "mu", f"expected (N, n) mu and logvar, got {tuple(mu.shape)} and {tuple(logvar.shape)}")
        if index.ndim != 1 or len(index) != len(mu) or index.is_floating_point() or (len(index) and int(index.min()) < 0):
            raise CvamInputError(path, "index", f"expected {len(mu)} non-negative integer row numbers")
        return tensors
