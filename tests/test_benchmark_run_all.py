"""benchmarks/run_all.py's summary of repeated rounds: each headline is the median, with its spread; and the
steal share the benchmarks record (cvampose.hardware)."""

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


def test_steal_share_reads_the_eighth_column(tmp_path):
    from cvampose.hardware import cpu_ticks, steal_share

    before, after = [0] * 10, [10, 0, 10, 60, 0, 0, 0, 20, 0, 0]
    assert steal_share(before, after) == pytest.approx(0.2)
    assert steal_share(before, before) is None
    stat = tmp_path / "stat"
    stat.write_text("cpu  10 0 10 60 0 0 0 20 0 0\ncpu0 5 0 5 30 0 0 0 10 0 0\n")
    assert cpu_ticks(stat) == after  # the machine line, not a core's
    assert cpu_ticks(tmp_path / "missing") == [0] * 8
