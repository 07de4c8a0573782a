"""The benchmark suite runs (smoke cases only: CI never checks timings)."""

import pytest

from benchmarks.run import main


@pytest.mark.long
def test_benchmark_smoke(tmp_path):
    assert main(["--smoke", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "bench_smoke.md").read_text()
    assert "| target | measured | target | met |" in text
    assert "## Cold start on the hard families" in text and "tight, storage, 20 EVs" in text
    assert (tmp_path / "bench_smoke.csv").read_text().count("\n") >= 4


def test_a_runs_peak_memory_is_its_own_not_the_benchmarks():
    """A 400 MB benchmark process measuring `python -c pass`: the child's own peak (about 10 MB),
    not the benchmark's, which a child forked from it would report."""
    import sys

    import numpy as np

    from benchmarks.run import measured
    held = np.ones(50_000_000)  # 400 MB, written: resident in this process
    wall, peak_mb = measured([sys.executable, "-c", "pass"])
    assert held[-1] == 1.0 and 0 < wall < 60 and peak_mb < 100
