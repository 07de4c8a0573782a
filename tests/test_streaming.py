"""ev_slots streamed to the run directory in row groups as the run goes (`evsim.streaming`)."""

from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evsim.app import run
from evsim.results import load
from evsim.streaming import ParquetStream, parts_dir, read_frame
from tests.conftest import TINY, interrupt_clearing_at


def _frame(rng, n, start):
    return pd.DataFrame({"slot": np.arange(start, start + n, dtype=np.int64),
                         "ev_id": rng.integers(0, 50, n).astype(np.int64), "p_kw": rng.random(n)})


@settings(max_examples=25, deadline=None)
@given(chunks=st.lists(st.integers(0, 30), min_size=1, max_size=12),
       checkpoints=st.lists(st.booleans(), min_size=12, max_size=12),
       rows_per_group=st.integers(1, 17))
def test_a_streamed_frame_is_its_rows_in_full_groups_however_it_was_checkpointed(tmp_path_factory, chunks,
                                                                               checkpoints, rows_per_group):
    """Chunks of rows, with checkpoints (closed parts) between some of them: the closed parts read
    back as every row written up to the last checkpoint, and the final file holds every row in
    order, in groups of ``rows_per_group`` but the last, byte for byte the file of the same rows
    streamed without a checkpoint."""
    rng = np.random.default_rng(len(chunks) * 31 + rows_per_group)
    frames, start = [], 0
    for n in chunks:
        frames.append(_frame(rng, n, start))
        start += n
    every = pd.concat(frames, ignore_index=True)
    d = tmp_path_factory.mktemp("stream")
    checked = ParquetStream(d / "a" / "ev_slots.parquet", rows_per_group)
    (d / "a").mkdir()
    written = 0
    for frame, checkpoint in zip(frames, checkpoints, strict=False):
        checked.write(frame)
        written += len(frame)
        if checkpoint:
            checked.close_part()
            kept = read_frame(checked.path)
            assert len(kept) == written
            if written:
                pd.testing.assert_frame_equal(kept, every.iloc[:written].reset_index(drop=True))
    path = checked.finish()
    assert not parts_dir(path).exists()
    pd.testing.assert_frame_equal(pd.read_parquet(path), every)
    meta = pq.ParquetFile(path).metadata
    sizes = [meta.row_group(i).num_rows for i in range(meta.num_row_groups)]
    assert sum(sizes) == len(every) and all(n == rows_per_group for n in sizes[:-1])
    assert sizes[-1] <= rows_per_group and (sizes[-1] > 0 or len(every) == 0)  # (no row: one empty group)
    plain = ParquetStream(d / "b" / "ev_slots.parquet", rows_per_group)
    (d / "b").mkdir()
    for frame in frames:
        plain.write(frame)
    assert plain.finish().read_bytes() == path.read_bytes()


def test_a_stream_without_rows_writes_the_frames_columns(tmp_path):
    stream = ParquetStream(tmp_path / "ev_slots.parquet")
    stream.write(pd.DataFrame({"slot": pd.Series([], dtype=np.int64), "p_kw": pd.Series([], dtype=float)}))
    back = pd.read_parquet(stream.finish())
    assert list(back.columns) == ["slot", "p_kw"] and len(back) == 0 and back["slot"].dtype == np.int64
    assert stream.finish() == stream.path  # finishing twice changes nothing
    with pytest.raises(RuntimeError, match="finished"):
        stream.write(back)
    with pytest.raises(ValueError, match="rows_per_group=0 is invalid"):
        ParquetStream(tmp_path / "x.parquet", 0)


@pytest.fixture
def small_groups(monkeypatch):
    """Row groups of 97 rows: a short run streams several of them, in several parts."""
    import evsim.streaming
    monkeypatch.setattr(evsim.streaming, "ROWS_PER_GROUP", 97)


def test_a_streamed_run_writes_the_ev_slots_it_keeps_in_memory(compose, tmp_path, small_groups):
    """A run into a directory streams its ev_slots (row groups of 97 rows); the file holds the
    same rows as the frame a run kept in memory (``write=False``) and, checkpointed after every
    slot, the same bytes as without checkpoints."""
    cfg = compose("scenario.n_sessions=40", "output.figures=false", "output.progress=never")
    in_memory = run(cfg, tmp_path / "unused", write=False)
    assert not (tmp_path / "unused").exists()
    streamed = run(cfg, tmp_path / "a")
    assert len(in_memory.ev_slots) > 3 * 97
    pd.testing.assert_frame_equal(load(tmp_path / "a").ev_slots, in_memory.ev_slots)
    pd.testing.assert_frame_equal(streamed.ev_slots, in_memory.ev_slots)
    meta = pq.ParquetFile(tmp_path / "a" / "ev_slots.parquet").metadata
    assert meta.num_row_groups == -(-len(in_memory.ev_slots) // 97)
    checkpointed = compose("scenario.n_sessions=40", "output.figures=false", "output.progress=never",
                           "output.checkpoint_s=1e-9")
    run(checkpointed, tmp_path / "b")
    assert (tmp_path / "b" / "ev_slots.parquet").read_bytes() == (tmp_path / "a" / "ev_slots.parquet").read_bytes()
    assert not parts_dir(tmp_path / "b" / "ev_slots.parquet").exists()


def test_an_interrupted_run_keeps_its_streamed_rows(compose, tmp_path, monkeypatch, small_groups):
    """Ctrl-C at slot 30: ev_slots.parquet holds the rows of slots 0-29 (those of the same run
    finished), and no part is left behind."""
    from evsim.errors import RunInterrupted
    cfg = compose("scenario.n_sessions=40", "output.figures=false", "output.progress=never")
    whole = run(cfg, tmp_path / "whole", write=False).ev_slots
    interrupt_clearing_at(monkeypatch, 30)
    with pytest.raises(RunInterrupted, match="interrupted at slot 30 of"):
        run(cfg, tmp_path / "cut")
    kept = load(tmp_path / "cut", allow_incomplete=True).ev_slots
    assert len(kept) > 97
    pd.testing.assert_frame_equal(kept, whole[whole["slot"] < 30].reset_index(drop=True))
    assert not parts_dir(tmp_path / "cut" / "ev_slots.parquet").exists()
    assert not list((tmp_path / "cut").rglob("*.open"))


def test_results_read_the_ev_slots_when_asked_for(compose, tmp_path, monkeypatch):
    """`load` leaves ev_slots on disk until it is asked for (it reads the other frames' files alone);
    its repr counts the rows without reading them."""
    run(compose(*TINY), tmp_path / "r")
    read, read_parquet = [], pd.read_parquet

    def reading(path, *args, **kwargs):
        read.append(Path(path).name)
        return read_parquet(path, *args, **kwargs)

    monkeypatch.setattr(pd, "read_parquet", reading)
    res = load(tmp_path / "r")
    assert "ev_slots.parquet" not in read and "slots.parquet" in read
    assert "_ev_slots" in vars(res) and not isinstance(vars(res)["_ev_slots"], pd.DataFrame)
    rows = pq.ParquetFile(tmp_path / "r" / "ev_slots.parquet").metadata.num_rows
    assert f"ev_slots {rows}" in repr(res) and not isinstance(vars(res)["_ev_slots"], pd.DataFrame)
    assert len(res.ev_slots) == rows and isinstance(vars(res)["_ev_slots"], pd.DataFrame)
