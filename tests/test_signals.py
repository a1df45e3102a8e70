"""Signal recording: block storage, segments and their file layout, read back by `read_signals`."""

import msgspec
import numpy as np
import pytest

import common.signals as signals
from common.signals import (
    BLOCK_ROWS,
    IOV_MAX,
    SignalLog,
    read_signals,
    segment_pieces,
    write_segment,
    write_segment_bytes,
    write_signals,
)


def _fill(log: SignalLog, n: int, start: int = 0) -> None:
    for k in range(start, start + n):
        log.record("pos", 1000 * k, np.array([k, 2.0 * k, -k], dtype=np.float32))  # converted to float64
        log.record("scalar", 1000 * k, 0.5 * k)
        if k % 7 == 0:
            log.record("sparse", 1000 * k, [k, k + 1])


def test_blocks_hold_every_sample_across_block_boundaries() -> None:
    log = SignalLog("s")
    n = 2 * BLOCK_ROWS + 37
    _fill(log, n)
    t, v = log.signals["pos"].rows()
    assert t.tolist() == [1000 * k for k in range(n)] and v.dtype == np.float64
    assert np.array_equal(v, np.column_stack([np.arange(n), 2.0 * np.arange(n), -np.arange(n)]))
    assert log.signals["scalar"].values[:, 0].tolist() == [0.5 * k for k in range(n)]
    assert log.signals["sparse"].values.shape == (len(range(0, n, 7)), 2)
    t2, v2 = log.signals["pos"].rows(BLOCK_ROWS - 3, BLOCK_ROWS + 5)  # a slice over a block boundary
    assert t2.tolist() == [1000 * k for k in range(BLOCK_ROWS - 3, BLOCK_ROWS + 5)]
    assert np.array_equal(v2, v[BLOCK_ROWS - 3 : BLOCK_ROWS + 5])


def test_a_sample_of_another_length_is_an_error() -> None:
    log = SignalLog("s")
    log.record("x", 0, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="1 values in a signal of 3"):
        log.record("x", 1, 4.0)  # would otherwise broadcast silently into the block


def test_segments_are_the_same_json_and_read_back_whole(tmp_path) -> None:
    """Segments taken at uneven cuts concatenate to everything recorded. Each file is the JSON the
    whole-body encoding gives, and `read_signals` rebuilds the run from the segments alone."""
    log = SignalLog("slave", meta={"role": "slave"})
    cuts = [0, 5, BLOCK_ROWS, BLOCK_ROWS + 1, 2500]
    for i, (a, b) in enumerate(zip(cuts, cuts[1:], strict=False)):
        _fill(log, b - a, start=a)
        log.reject("stale")
        seg = log.take_segment()
        path = write_segment(seg, tmp_path, i)
        arrays = {k: rows.arrays() for k, rows in seg["signals"].items()}
        body = {
            "meta": seg["meta"],
            "signals": {k: {"t_ns": t.tolist(), "values": v.tolist()} for k, (t, v) in arrays.items()},
            "rejected": seg["rejected"],
        }
        assert path.read_bytes() == msgspec.json.encode(body)
        assert b"".join(segment_pieces(seg, rows_per_piece=3)) == msgspec.json.encode(body)
    assert log.take_segment()["signals"] == {}  # nothing new
    got = read_signals(tmp_path)["slave"]
    assert got.meta["recovered_from_segments"] == len(cuts) - 1 and got.rejected == {"stale": len(cuts) - 1}
    for name, sig in log.signals.items():
        t, v = got.get(name)
        assert np.array_equal(t, sig.t_ns) and np.array_equal(v, sig.values)
    write_signals(log, tmp_path)  # the complete file, once written, is what is read
    whole = read_signals(tmp_path)["slave"]
    assert "recovered_from_segments" not in whole.meta
    assert np.array_equal(whole.get("pos")[1], log.signals["pos"].values)


def test_a_segment_of_many_pieces_is_written_whole_despite_short_writes(tmp_path, monkeypatch) -> None:
    """More pieces than one `writev` takes, and a `writev` that writes only part of what it was given: the
    file is still every piece, in order."""
    pieces = [bytes([65 + k % 26]) * (1 + k % 5) for k in range(2 * IOV_MAX + 7)]
    real_writev, calls = signals.os.writev, []

    def short_writev(fd, buffers):
        calls.append(len(buffers))
        return real_writev(fd, buffers[: len(buffers) // 2]) if len(calls) == 2 else real_writev(fd, buffers)

    monkeypatch.setattr(signals.os, "writev", short_writev)
    path = write_segment_bytes(pieces, tmp_path, "slave", 3)
    assert path.name == "000003.json" and path.read_bytes() == b"".join(pieces)
    assert calls == [IOV_MAX, IOV_MAX, 7]
