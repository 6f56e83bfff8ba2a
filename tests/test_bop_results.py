"""BOP19 results CSV: bit-exact round trip, the file name rule, and malformed rows with line numbers."""

import numpy as np
import pytest

from cvampose.bop.records import PoseEstimate
from cvampose.bop.results import HEADER, parse_results_filename, read_results_csv, results_filename, write_results_csv
from cvampose.errors import CvamInputError

ROW = "2,3,1,0.9,1 0 0 0 1 0 0 0 1,10.5 -20 800,0.25"


def _random_rotation(rng):
    """A random proper rotation (QR of a Gaussian matrix), full float64 digits."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_round_trip_bit_for_bit(tmp_path):
    rng = np.random.default_rng(0)
    ests = []
    for i in range(50):
        ests.append(PoseEstimate(2, i // 3, 1 + i % 4, float(rng.random()), _random_rotation(rng),
                                 rng.normal(size=3) * 1e3, float(rng.random() * 1e-3)))
    ests.append(PoseEstimate(0, 0, 1, 1e-300, np.array([[1, -0.0, 5e-324], [0, 1, 1e-300], [-5e-324, 0, 1.0]]), np.array([1e20, -0.0, 5e-324]), -1.0))
    p = tmp_path / "r.csv"
    write_results_csv(p, ests)
    assert p.read_text().splitlines()[0] == HEADER
    back = read_results_csv(p)
    assert len(back) == len(ests)
    for a, b in zip(ests, back):
        assert (a.scene_id, a.im_id, a.obj_id) == (b.scene_id, b.im_id, b.obj_id)
        assert a.score == b.score and a.time == b.time
        assert a.R_m2c.tobytes() == b.R_m2c.tobytes() and a.t_m2c.tobytes() == b.t_m2c.tobytes()
    q = tmp_path / "r2.csv"
    write_results_csv(q, back)
    assert q.read_bytes() == p.read_bytes()


def test_reads_hand_written_file(tmp_path):
    p = tmp_path / "m_lmo-test.csv"
    p.write_text(HEADER + "\n" + ROW + "\n\n")
    (e,) = read_results_csv(p)
    assert (e.scene_id, e.im_id, e.obj_id, e.score, e.time) == (2, 3, 1, 0.9, 0.25)
    np.testing.assert_array_equal(e.R_m2c, np.eye(3))
    np.testing.assert_array_equal(e.t_m2c, [10.5, -20, 800])


def test_filename_rule():
    assert results_filename("cvam_pose", "lmo", "test") == "cvam-pose_lmo-test.csv"
    assert parse_results_filename("cvam-pose_lmo-test.csv") == ("cvam-pose", "lmo", "test")
    assert parse_results_filename(results_filename("a_b_c", "tless", "test_primesense")) == ("a-b-c", "tless", "test_primesense")


@pytest.mark.parametrize(
    "row, field, problem",
    [
        ("2,3,1,0.9,1 0 0 0 1 0 0 0 1,10.5 -20 800", "line 3", "expected 7 columns"),
        ("2,3,1,0.9,1 0 0 0 1 0 0 0,10.5 -20 800,0.25", "line 3: R", "expected 9 numbers"),
        ("2,3,1,0.9,1 0 0 0 1 0 0 0 1,10.5 -20,0.25", "line 3: t", "expected 3 numbers"),
        ("2,x,1,0.9,1 0 0 0 1 0 0 0 1,10.5 -20 800,0.25", "line 3: im_id", "expected an integer"),
        ("2,3,1,high,1 0 0 0 1 0 0 0 1,10.5 -20 800,0.25", "line 3: score", "expected a number"),
        ("2,3,1,0.9,1 0 0 0 1 0 0 0 nan,10.5 -20 800,0.25", "line 3: R", "finite"),
    ],
)
def test_malformed_rows_name_the_line(tmp_path, row, field, problem):
    p = tmp_path / "r.csv"
    p.write_text(HEADER + "\n" + ROW + "\n" + row + "\n")
    with pytest.raises(CvamInputError) as exc:
        read_results_csv(p)
    msg = str(exc.value)
    assert str(p) in msg and field in msg and problem in msg


def test_header_and_missing_file(tmp_path):
    p = tmp_path / "r.csv"
    p.write_text(ROW + "\n")
    with pytest.raises(CvamInputError, match="line 1: header"):
        read_results_csv(p)
    with pytest.raises(CvamInputError, match="file not found"):
        read_results_csv(tmp_path / "none.csv")


def test_writer_refuses_nan(tmp_path):
    with pytest.raises(CvamInputError, match="estimate 0"):
        write_results_csv(tmp_path / "r.csv", [PoseEstimate(1, 1, 1, float("nan"), np.eye(3), np.zeros(3))])
