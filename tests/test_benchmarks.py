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
