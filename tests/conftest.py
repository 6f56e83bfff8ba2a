"""Shared test settings and fixtures: keep torch to the machine's cores and make runs deterministic."""

import os

# pytest-xdist runs one worker per core (pyproject addopts): one torch thread each fills the cores without
# oversubscribing them; a serial run (-n 0) keeps two. Waiting threads sleep, as the CLI's do (threads.py).
os.environ.setdefault("OMP_NUM_THREADS", "1" if os.environ.get("PYTEST_XDIST_WORKER") else "2")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("MPLBACKEND", "Agg")


import pytest  # noqa: E402  (after the environment above, which torch reads when it loads)


def pytest_collection_modifyitems(config, items):
    """For pytest-xdist's ``--dist loadgroup`` (pyproject addopts): each module runs on one worker, so its
    module fixtures are built once; the modules that share the session's quick demo run together; modules
    with slow tests go first, so no long test starts last and leaves the other core idle."""
    for item in items:
        group = "quick_demo" if "quick_demo" in getattr(item, "fixturenames", ()) else item.module.__name__
        item.add_marker(pytest.mark.xdist_group(group))
    slow_modules = {item.module.__name__ for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.module.__name__ not in slow_modules)  # stable: order within a module kept


def within(seconds: int, why: str = "a number that must be bounded was accepted"):
    """A context manager that fails (TimeoutError, by SIGALRM in this process) where a command would run on
    instead of refusing a number it must bound, or a pool would hang: the test fails rather than working for
    hours; ``why`` says what running on means."""
    import contextlib
    import signal

    @contextlib.contextmanager
    def guard():
        def on_alarm(signum, frame):
            raise TimeoutError(f"still running after {seconds} s: {why}")

        old = signal.signal(signal.SIGALRM, on_alarm)
        signal.alarm(seconds)
        try:
            yield
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, old)

    return guard()


def load_benchmark(name: str):
    """A script of ``benchmarks/`` (not a package) imported as a module, so tests can call its functions."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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


# ---------------------------------------------------------------------------------------------------------
# BOP datasets of other shapes (T-LESS, YCB-V, ITODD), made by renaming and padding a tiny synthetic dataset.

import json as _json  # noqa: E402
import shutil as _shutil  # noqa: E402
from pathlib import Path as _Path  # noqa: E402

import pytest as _pytest  # noqa: E402


def _pad_image(src: _Path, dst: _Path, size_wh: tuple[int, int], grey: bool = False) -> None:
    """Copy an image to ``dst`` (suffix decides the format), zero-padded right and bottom to ``size_wh``
    (K stays valid); ``grey``: one channel, as ITODD's gray/*.tif."""
    import cv2
    import numpy as np

    img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
    if grey and img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    w, h = size_wh
    pad = [(0, h - img.shape[0]), (0, w - img.shape[1])] + ([(0, 0)] if img.ndim == 3 else [])
    dst.parent.mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_TIFF_COMPRESSION, 1] if dst.suffix == ".tif" else []  # uncompressed, as ITODD's
    assert cv2.imwrite(str(dst), np.pad(img, pad), params)


def _remap_scenes(path: _Path, scene_of: dict, key: str = "scene_id") -> None:
    """Rewrite the scene ids of a targets or detections JSON list (``scene_of[(scene, im)] -> new scene``)."""
    im_key = "im_id" if "targets" in path.name else "image_id"
    items = _json.loads(path.read_text())
    for e in items:
        e[key] = scene_of[(e[key], e[im_key])]
    path.write_text(_json.dumps(items))


def shape_dataset(src: _Path, dst_parent: _Path, kind: str) -> _Path:
    """A copy of the synthetic test split of ``src`` laid out as ``kind`` (``tless``, ``ycbv``, ``itodd``):
    ``DST_PARENT/KIND`` with the dataset's camera file, split folder, scene ids, image files and size."""
    spec = {
        "tless": dict(camera="camera_primesense.json", split="test_primesense", size=(720, 540), scenes={0: 1},
                      image=("rgb", ".png"), depth=".png"),
        "ycbv": dict(camera="camera_uw.json", split="test", size=(640, 480), scenes={0: 48, 3: 49},
                     image=("rgb", ".png"), depth=".png"),
        "itodd": dict(camera="camera.json", split="test", size=(1280, 960), scenes={0: 1},
                      image=("gray", ".tif"), depth=".tif"),
    }[kind]
    dst = dst_parent / kind
    _shutil.copytree(src / "models_eval", dst / "models_eval")
    _shutil.copytree(src / "models", dst / "models")
    cam = _json.loads((src / "camera.json").read_text())
    cam["width"], cam["height"] = spec["size"]
    (dst / spec["camera"]).write_text(_json.dumps(cam))
    scene_src = src / "test" / "000002"
    files = {n: _json.loads((scene_src / n).read_text())
             for n in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")}
    starts = sorted(spec["scenes"])
    scene_of = {}
    for im in sorted(int(k) for k in files["scene_camera.json"]):
        scene_of[(2, im)] = spec["scenes"][max(s for s in starts if s <= im)]
    for (_, im), scene in scene_of.items():
        out = dst / spec["split"] / f"{scene:06d}"
        modality, ext = spec["image"]
        _pad_image(scene_src / "rgb" / f"{im:06d}.jpg", out / modality / f"{im:06d}{ext}", spec["size"],
                   grey=modality == "gray")
        _pad_image(scene_src / "depth" / f"{im:06d}.png", out / "depth" / f"{im:06d}{spec['depth']}", spec["size"])
        for sub in ("mask", "mask_visib"):
            for m in sorted((scene_src / sub).glob(f"{im:06d}_*.png")):
                _pad_image(m, out / sub / m.name, spec["size"])
        for name, content in files.items():
            path = out / name
            have = _json.loads(path.read_text()) if path.exists() else {}
            have[str(im)] = content[str(im)]
            path.write_text(_json.dumps(have))
    for name in ("test_targets_bop19.json",):
        _shutil.copy(src / name, dst / name)
        _remap_scenes(dst / name, scene_of)
    (dst / "detections").mkdir()
    det = dst / "detections" / "synth-detector_test.json"
    _shutil.copy(src / "detections" / "synth-detector_test.json", det)
    _remap_scenes(det, scene_of)
    return dst


@_pytest.fixture(scope="session")
def shaped_datasets(tmp_path_factory):
    """``{"tless": root, "ycbv": root, "itodd": root}``: one tiny synthetic test split (6 images, 8 objects)
    laid out as each dataset."""
    import dataclasses

    from cvampose.synth.generate import SynthConfig, generate_dataset

    base = tmp_path_factory.mktemp("shaped")
    cfg = dataclasses.replace(SynthConfig.preset_config("tiny"), train_images=1)
    generate_dataset(base / "synlmo", cfg, workers=1, progress=False)
    return {kind: shape_dataset(base / "synlmo", base, kind) for kind in ("tless", "ycbv", "itodd")}


def perturbed_estimates(dataset, seed: int = 0) -> list:
    """A results list for every GT instance of ``dataset`` (a BopDataset split): the GT pose turned by up to
    ~25° and moved by up to ~40 mm, random scores; every 8th instance missed, every 5th given a second,
    worse estimate. Deterministic for a seed: a fixed input to compare evaluations on."""
    import numpy as np

    from cvampose.bop.records import PoseEstimate

    rng = np.random.default_rng(seed)
    out, n = [], 0
    for scene_id, im_id in dataset.images():
        for gt in dataset.annotations(scene_id, im_id).gts:
            n += 1
            draws = rng.normal(size=(2, 3)), rng.uniform(0.0, 0.45), rng.uniform(0.0, 40.0), rng.uniform(0.1, 1.0)
            if n % 8 == 0:
                continue
            for k in range(2 if n % 5 == 0 else 1):
                axis, angle, shift, score = draws
                R = _axis_angle(axis[0], angle * (1 + 3 * k)) @ np.asarray(gt.R_m2c, float)
                t = np.asarray(gt.t_m2c, float).reshape(3) + shift * (1 + 2 * k) * axis[1] / np.linalg.norm(axis[1])
                out.append(PoseEstimate(scene_id, im_id, gt.obj_id, score / (1 + k), R, t, time=0.25))
    return out


def _axis_angle(axis, angle: float):
    import numpy as np

    a = np.asarray(axis, float) / np.linalg.norm(axis)
    S = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * S + (1 - np.cos(angle)) * S @ S


@_pytest.fixture(scope="session")
def quick_demo(tmp_path_factory):
    """``(DEMO_DIR, stdout)`` of one ``cvampose demo --quick`` run, shared by the end-to-end and ablation tests
    (the ablation reuses a finished demo's stages, as a user's does). Tests add to the folder, never change it."""
    import contextlib
    import io

    from cvampose import cli

    out = tmp_path_factory.mktemp("quick") / "demo"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert cli.main(["demo", "--out", str(out), "--quick"]) == 0
    return out, printed.getvalue()
