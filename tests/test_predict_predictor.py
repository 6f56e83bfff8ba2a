"""Predictor: known head outputs give the pinhole translation; bad detections are skipped with warnings."""

import warnings

import numpy as np
import pytest
import torch

from cvampose.errors import CvamInputError
from cvampose.inference.predict import Predictor, pinhole_translation
from cvampose.models.coding import HeadCoding
from cvampose.models.cvae import build_cvae
from cvampose.models.heads import HeadsConfig, PoseHeads

K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
OBJECTS = [1, 5]


class FixedHeads(torch.nn.Module):
    """Heads with known outputs: identity rotation, centre (300, 200) px, distance 1000 mm ('paper' coding,
    not fitted = raw pixels / mm). A box of width 13 px gives NaN (to test the NaN guard)."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))

    def predict(self, mu, feat, y, dfeat):
        b = mu.shape[0]
        r6 = torch.tensor([1.0, 0, 0, 0, 1.0, 0]).repeat(b, 1)  # columns e_x, e_y
        centre = torch.tensor([[300.0, 200.0]]).repeat(b, 1)
        dist = torch.full((b, 1), 1000.0)
        dist[feat[:, 2] == 13] = float("nan")  # paper coding: feat = raw [x, y, w, h]
        return {"r6": r6 + 0 * self.w, "centre": centre, "dist": dist}


def _predictor(heads=None, coding=None):
    torch.manual_seed(0)
    cvae = build_cvae("smoke", len(OBJECTS))
    return Predictor(cvae, heads or FixedHeads(), coding or HeadCoding(mode="paper"), OBJECTS, crop_size=16,
                     border="pad", device="cpu")


def _image():
    return np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)


def test_known_outputs_give_pinhole_translation():
    pred = _predictor()
    out = pred.predict(_image(), [{"obj_id": 5, "bbox": [10, 20, 30, 40], "score": 0.7},
                                  {"obj_id": 1, "bbox": [50, 20, 20, 20], "score": 0.9}], K)
    assert [o["obj_id"] for o in out] == [5, 1]
    for o in out:
        assert np.allclose(o["R"], np.eye(3))
        tz = 1000.0
        assert o["t"] == pytest.approx([(300 - K[0, 2]) * tz / K[0, 0], (200 - K[1, 2]) * tz / K[1, 1], tz])
        assert o["R"].dtype == np.float64 and o["t"].shape == (3,)
    assert out[0]["score"] == 0.7 and list(out[0]["bbox"]) == [10, 20, 30, 40]


def test_bad_detections_warn_and_are_skipped_never_nan():
    pred = _predictor()
    dets = [
        {"obj_id": 9, "bbox": [10, 10, 20, 20], "score": 1.0},  # unknown object
        {"obj_id": 1, "bbox": [10, 10, 0, 20], "score": 1.0},  # zero width
        {"obj_id": 1, "bbox": [10, 10, -5, 20], "score": 1.0},  # negative
        {"obj_id": 1, "bbox": [np.nan, 10, 5, 20], "score": 1.0},  # non-finite
        {"obj_id": 1, "bbox": [1000, 1000, 5, 5], "score": 1.0},  # outside the image
        {"obj_id": 5, "bbox": [10, 10, 20, 20], "score": 0.5},  # fine
    ]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = pred.predict(_image(), dets, K)
    assert len(caught) == 5
    assert len(out) == 1 and out[0]["obj_id"] == 5
    assert all(np.isfinite(o["R"]).all() and np.isfinite(o["t"]).all() for o in out)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert pred.predict(_image(), [], K) == []
    assert not caught


def test_non_finite_network_output_is_refused_not_skipped():
    pred = _predictor()
    with pytest.raises(CvamInputError, match=r"detections\[1\].*non-finite pose"):
        pred.predict(_image(), [{"obj_id": 5, "bbox": [10, 10, 20, 20]}, {"obj_id": 1, "bbox": [10, 10, 13, 20]}], K)


def test_real_heads_normalized_coding_consistent():
    # A real PoseHeads with a fitted normalized coding: every pose is finite, R is a rotation, and t obeys
    # the pinhole relation with the decoded centre.
    torch.manual_seed(0)
    heads = PoseHeads(HeadsConfig(latent_dim=8, num_labels=2))
    rng = np.random.default_rng(1)
    boxes = np.c_[rng.uniform(0, 100, (50, 2)), rng.uniform(10, 50, (50, 2))]
    centres = boxes[:, :2] + boxes[:, 2:] / 2 + rng.normal(0, 2, (50, 2))
    t = np.c_[rng.normal(0, 50, (50, 2)), rng.uniform(500, 1500, 50)]
    coding = HeadCoding().fit(boxes, K, centres, t)
    pred = _predictor(heads, coding)
    dets = [{"obj_id": 1, "bbox": b, "score": 1.0} for b in boxes[:5]]
    out = pred.predict(_image(), dets, K)
    assert len(out) == 5
    for o in out:
        assert np.allclose(o["R"] @ o["R"].T, np.eye(3), atol=1e-9) and np.linalg.det(o["R"]) == pytest.approx(1)
        c = (K @ o["t"])[:2] / o["t"][2]  # the estimate projects to the centre it was decoded from
        assert np.allclose(pinhole_translation(c[None], [o["t"][2]], K)[0], o["t"])
        assert o["t"][2] > 0


def test_batch_is_one_forward_and_matches_single():
    coding = HeadCoding().fit(np.array([[0, 0, 20, 20], [5, 5, 30, 10.0]]), K, np.array([[10, 10], [20, 10.0]]),
                              np.array([[0, 0, 800], [0, 0, 900.0]]))
    torch.manual_seed(0)
    pred = _predictor(PoseHeads(HeadsConfig(latent_dim=8, num_labels=2)), coding)
    calls = []
    orig = pred.cvae.encode
    pred.cvae.encode = lambda x, y: (calls.append(x.shape[0]), orig(x, y))[1]
    img = _image()
    dets = [{"obj_id": 1, "bbox": [10, 10, 20, 30], "score": 1.0}, {"obj_id": 5, "bbox": [60, 30, 40, 20], "score": 1.0}]
    both = pred.predict(img, dets, K)
    assert calls == [2]
    single = [pred.predict(img, [d], K)[0] for d in dets]
    for a, b in zip(both, single):
        assert np.allclose(a["t"], b["t"], atol=1e-4) and np.allclose(a["R"], b["R"], atol=1e-5)


def test_encode_and_reconstruct_shapes():
    pred = _predictor()
    crops = np.random.default_rng(0).integers(0, 255, (3, 16, 16, 3), dtype=np.uint8)
    mu = pred.encode_crops(crops, [0, 1, 0])
    assert mu.shape == (3, 8) and mu.dtype == np.float32
    rec = pred.reconstruct(crops, [0, 1, 0])
    assert rec.shape == (3, 16, 16, 3) and rec.dtype == np.uint8


def test_an_image_with_many_detections_goes_through_the_networks_a_chunk_at_a_time(monkeypatch):
    """Memory bounded by the chunk (issue 22, class 7): the encoder never sees more than PREDICT_CHUNK crops
    at once, and the poses are the ones a single batch gives, in input order, skipped boxes included."""
    import cvampose.inference.predict as predict_module

    torch.manual_seed(0)
    heads = PoseHeads(HeadsConfig(latent_dim=8, num_labels=2, rotation_hidden=(16,), translation_hidden=(8,)))
    cvae = build_cvae("smoke", 2)
    pred = Predictor(cvae, heads, HeadCoding(mode="paper"), [1, 5], crop_size=16, border="pad", device="cpu")
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    dets = [{"obj_id": [1, 5][i % 2], "bbox": [float(rng.integers(0, 100)), float(rng.integers(0, 60)), 20.0, 25.0],
             "score": 0.5} for i in range(23)]
    dets[7]["bbox"] = [500.0, 500.0, 10.0, 10.0]  # outside the image: skipped with a warning
    with pytest.warns(UserWarning, match="detection 7"):
        whole = pred.predict(rgb, dets, K)
    sizes: list[int] = []
    encode = cvae.encode
    monkeypatch.setattr(cvae, "encode", lambda x, y: (sizes.append(len(x)), encode(x, y))[1])
    monkeypatch.setattr(predict_module, "PREDICT_CHUNK", 5)
    with pytest.warns(UserWarning, match="detection 7"):
        chunked = pred.predict(rgb, dets, K)
    assert max(sizes) <= 5 and sum(sizes) == 22
    assert len(chunked) == len(whole) == 22
    for a, b in zip(whole, chunked):
        assert np.allclose(a["R"], b["R"], atol=1e-5) and np.allclose(a["t"], b["t"], atol=1e-3)
        assert np.array_equal(a["bbox"], b["bbox"])
