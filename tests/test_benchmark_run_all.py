"""benchmarks/run_all.py's summary of repeated rounds: each headline is the median, with its spread."""

import pytest

from conftest import load_benchmark


def _run_all():
    return load_benchmark("run_all")


def test_headlines_are_medians_with_their_spread():
    run_all = _run_all()
    rounds = [{"loader": 4.1, "name": "a", "n": 3}, {"loader": 6.1, "name": "b", "n": 3}, {"loader": 5.0, "n": 3}]
    medians, spreads = run_all.summarise(rounds)
    assert medians["loader"] == pytest.approx(5.0) and spreads["loader"] == pytest.approx((6.1 - 4.1) / 5.0, abs=1e-3)
    assert medians["n"] == 3 and spreads["n"] == 0.0
    assert medians["name"] == "a" and "name" not in spreads  # not a number: the first round's value


def test_a_key_missing_in_one_round_is_the_median_of_the_others():
    medians, spreads = _run_all().summarise([{"x": 1.0}, {}, {"x": 3.0}])
    assert medians["x"] == pytest.approx(2.0) and spreads["x"] == pytest.approx(1.0)


def test_steal_share_reads_the_eighth_column():
    run_all = _run_all()
    before, after = [0] * 10, [10, 0, 10, 60, 0, 0, 0, 20, 0, 0]
    assert run_all._steal_share(before, after) == pytest.approx(0.2)
    assert run_all._steal_share(before, before) is None
