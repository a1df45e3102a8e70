"""Signal recording: each station keeps time-stamped signals and writes them to the run folder.

`teleop metrics RUN_DIR` reads these files back, so every run (offline, `teleop up`, docker compose) is
measured by the same code. The file is JSON (`signals/<station>.json`):

    {"meta": {...}, "signals": {name: {"t_ns": [int...], "values": [[float...]...]}}, "rejected": {reason: n}}

While a station runs it also writes append-only segments, `signals/<station>.parts/<n>.json`, each holding
the samples recorded since the previous one (same layout; `meta` and `rejected` are cumulative snapshots),
so a station killed mid-run leaves everything up to its last segment readable. At a clean exit the
complete file is written and the segments removed; `read_signals` reads either form.

`SignalLog` itself does no I/O; `write_signals`, `write_segment` and `read_signals` do.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import msgspec
import numpy as np

IOV_MAX = 1024
"""Buffers per `os.writev` call (Linux's limit)."""

BLOCK_ROWS = 1024
"""Samples per storage block of a signal: appending never moves what is stored, and a segment or the
final file reads each block once."""


class Signal:
    """One named signal: sample times (ns, shared clock) and a fixed-length float64 vector per sample,
    stored in contiguous blocks of BLOCK_ROWS samples.

    Contiguous storage is for the 1 kHz loops. The one-second segment is a few block slices, and encoding it
    needs no per-sample conversion. With a list of small arrays, building a segment held the GIL for 7-8 ms a
    second; the station's loop thread waited for that, and at 1 kHz those waits were most of the stalls
    longer than 5 ms."""

    def __init__(self) -> None:
        self.n = 0  # samples recorded
        self.dim: int | None = None  # values per sample, fixed by the first one
        self._t: list[np.ndarray] = []  # int64 (BLOCK_ROWS,)
        self._v: list[np.ndarray] = []  # float64 (BLOCK_ROWS, dim)
        self._tb = self._vb = None  # the block being filled, and the next row in it
        self._i = BLOCK_ROWS

    def append(self, t_ns: int, row: np.ndarray) -> None:
        """Add one sample; `row` is a 1-D array of `dim` values (converted to float64)."""
        if row.size != self.dim:
            if self.dim is not None:
                raise ValueError(f"a sample of {row.size} values in a signal of {self.dim}")
            self.dim = row.size
        i = self._i
        if i == BLOCK_ROWS:
            self._tb = np.empty(BLOCK_ROWS, dtype=np.int64)
            self._vb = np.empty((BLOCK_ROWS, self.dim), dtype=np.float64)
            self._t.append(self._tb)
            self._v.append(self._vb)
            i = 0
        self._tb[i] = t_ns
        self._vb[i] = row
        self._i = i + 1
        self.n += 1

    def rows(self, start: int = 0, stop: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Copies of samples [start, stop): times (n,) int64 and values (n, dim) float64."""
        return self._gather(self._t, start, stop), self._gather(self._v, start, stop)

    def _gather(self, blocks: list[np.ndarray], start: int, stop: int | None) -> np.ndarray:
        """Rows [start, stop) of one of the two block lists, as one copy."""
        stop = self.n if stop is None else min(stop, self.n)
        if stop <= start:
            return np.zeros(0, dtype=np.int64) if blocks is self._t else np.zeros((0, self.dim or 0))
        first, last = start // BLOCK_ROWS, (stop - 1) // BLOCK_ROWS
        parts = []
        for b in range(first, last + 1):
            lo = start - b * BLOCK_ROWS if b == first else 0
            hi = stop - b * BLOCK_ROWS if b == last else BLOCK_ROWS
            parts.append(blocks[b][lo:hi])
        return np.concatenate(parts)

    @property
    def t_ns(self) -> np.ndarray:
        """All sample times (a copy)."""
        return self._gather(self._t, 0, None)

    @property
    def values(self) -> np.ndarray:
        """All samples, one row each (a copy)."""
        return self._gather(self._v, 0, None)

    def array(self) -> tuple[np.ndarray, np.ndarray]:
        return self.rows()


class SegmentRows(NamedTuple):
    """Samples [start, stop) of one signal, read when needed (`times`/`values`, or `arrays` for all)."""

    signal: Signal
    start: int
    stop: int

    def times(self, a: int, b: int) -> np.ndarray:
        """Copy of the times of samples [start + a, start + b) of the segment."""
        return self.signal._gather(self.signal._t, self.start + a, min(self.start + b, self.stop))

    def values(self, a: int, b: int) -> np.ndarray:
        """Copy of the values of samples [start + a, start + b) of the segment."""
        return self.signal._gather(self.signal._v, self.start + a, min(self.start + b, self.stop))

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return self.signal.rows(self.start, self.stop)

    def __len__(self) -> int:
        return self.stop - self.start


class SignalLog:
    """In-memory signals of one station, plus its rejected-message counts."""

    def __init__(self, station: str, meta: dict | None = None) -> None:
        self.station = station
        self.meta: dict = dict(meta or {})
        self.signals: dict[str, Signal] = {}
        self.rejected: Counter[str] = Counter()
        self._written: dict[str, int] = {}  # samples per signal already handed out as segments

    def record(self, name: str, t_ns: int, values) -> None:
        sig = self.signals.get(name)
        if sig is None:
            sig = self.signals[name] = Signal()
        # An array (the common case: a 1 kHz station records ~10 signals a tick) is copied into the block
        # as it is; anything else (floats, lists) is converted first.
        if type(values) is not np.ndarray:
            values = np.asarray(values, dtype=np.float64)
        sig.append(t_ns, values if values.ndim == 1 else values.reshape(-1))

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def take_segment(self) -> dict:
        """The samples recorded since the last call, as `SegmentRows` bounds (nothing is copied: stored
        blocks never move, so `segment_pieces` reads them later, piece by piece)."""
        out = {}
        for k, sig in self.signals.items():
            start = self._written.get(k, 0)
            n = sig.n
            if n > start:
                out[k] = SegmentRows(sig, start, n)
                self._written[k] = n
        return {
            "meta": {"station": self.station, **self.meta},
            "signals": out,
            "rejected": dict(self.rejected),
        }

    def to_builtins(self) -> dict:
        signals = {}
        for k, sig in self.signals.items():
            t, v = sig.rows()
            signals[k] = {"t_ns": t.tolist(), "values": v.tolist()}
        return {
            "meta": {"station": self.station, **self.meta},
            "signals": signals,
            "rejected": dict(self.rejected),
        }


def write_signals(log: SignalLog, run_dir: str | Path) -> Path:
    """Write `run_dir/signals/<station>.json` atomically (write then rename)."""
    out = Path(run_dir) / "signals" / f"{log.station}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_bytes(msgspec.json.encode(log.to_builtins()))
    tmp.replace(out)
    return out


SEGMENT_PIECE_ROWS = 64
"""Samples of one signal per piece of `segment_pieces` (~5 µs to encode, at most ~50 µs)."""


def segment_pieces(segment: dict, rows_per_piece: int = SEGMENT_PIECE_ROWS) -> Iterator[bytes]:
    """The JSON of a segment from `SignalLog.take_segment`, in pieces: at most `rows_per_piece` samples of
    one signal's times or values each. Joined, they are exactly `msgspec.json.encode` of the segment's
    layout (module docstring); each signal's rows are read (`SegmentRows.times`, `.values`) piece by
    piece.

    A station's loop encodes pieces in its own thread, for a bounded time after each step
    (`common.runtime`). On a writer thread the encoding held the GIL for 7-8 ms a second, and the loop
    thread waited: at 1 kHz that gave the slave about 30 gaps of more than 5 ms between steps in a 20 s
    run, against about 2 without the segments."""
    enc = msgspec.json.encode
    yield b'{"meta":' + enc(segment["meta"]) + b',"signals":{'
    sep = b""
    for name, rows in segment["signals"].items():
        n = len(rows)
        yield sep + enc(name) + b':{"t_ns":['
        sep = b","
        for a in range(0, n, rows_per_piece):
            yield (b"," if a else b"") + enc(rows.times(a, a + rows_per_piece).tolist())[1:-1]
        yield b'],"values":['
        for a in range(0, n, rows_per_piece):
            yield (b"," if a else b"") + enc(rows.values(a, a + rows_per_piece).tolist())[1:-1]
        yield b"]}"
    yield b'},"rejected":' + enc(segment["rejected"]) + b"}"


def write_segment_bytes(pieces: list[bytes], run_dir: str | Path, station: str, index: int) -> Path:
    """Write one encoded segment, its pieces in order, as `signals/<station>.parts/<index>.json` (write,
    then rename).

    The pieces go out with `os.writev`, a few system calls that each release the GIL for the whole write. A
    buffered `writelines` flushed every 8 KB and took the GIL back after each flush: beside a 1 kHz loop that
    holds the GIL most of each tick, a 1.6 MB segment waited for ~200 hand-overs (2.5 s on a busy CI run)."""
    folder = Path(run_dir) / "signals" / f"{station}.parts"
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / f"{index:06d}.json"
    tmp = out.with_suffix(".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        for start in range(0, len(pieces), IOV_MAX):
            chunk = pieces[start : start + IOV_MAX]
            written = os.writev(fd, chunk)
            if written < sum(map(len, chunk)):  # a short write (rare on a regular file): the rest at once
                rest = memoryview(b"".join(chunk))[written:]
                while rest:
                    rest = rest[os.write(fd, rest) :]
    finally:
        os.close(fd)
    tmp.replace(out)
    return out


def write_segment(segment: dict, run_dir: str | Path, index: int) -> Path:
    """Encode and write one segment from `SignalLog.take_segment` at once."""
    return write_segment_bytes(list(segment_pieces(segment)), run_dir, segment["meta"]["station"], index)


def remove_segments(run_dir: str | Path, station: str) -> None:
    folder = Path(run_dir) / "signals" / f"{station}.parts"
    if folder.is_dir():
        for f in folder.iterdir():
            f.unlink()
        folder.rmdir()


@dataclass
class StationSignals:
    """Signals of one station as read back from its file."""

    station: str
    meta: dict
    signals: dict[str, tuple[np.ndarray, np.ndarray]]
    rejected: dict[str, int]

    def get(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        if name not in self.signals:
            raise KeyError(f"station {self.station!r} recorded no signal {name!r}")
        return self.signals[name]


def _decode(raw: dict) -> tuple[dict, dict]:
    sigs = {}
    for name, s in raw["signals"].items():
        t = np.asarray(s["t_ns"], dtype=np.int64)
        v = np.asarray(s["values"], dtype=np.float64)
        sigs[name] = (t, v.reshape(len(t), -1))
    return raw["meta"], sigs


def read_signals(run_dir: str | Path) -> dict[str, StationSignals]:
    """All stations' signals in a run folder, keyed by station id (complete files, else segments)."""
    folder = Path(run_dir) / "signals"
    out: dict[str, StationSignals] = {}
    for f in sorted(folder.glob("*.json")):
        raw = msgspec.json.decode(f.read_bytes())
        meta, sigs = _decode(raw)
        out[meta["station"]] = StationSignals(meta["station"], meta, sigs, raw.get("rejected", {}))
    for parts in sorted(folder.glob("*.parts")):
        station = parts.name.removesuffix(".parts")
        if station in out:  # the complete file wins
            continue
        files = sorted(parts.glob("*.json"))
        if not files:
            continue
        chunks: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        meta, rejected = {}, {}
        for f in files:
            raw = msgspec.json.decode(f.read_bytes())
            meta, sigs = _decode(raw)
            rejected = raw.get("rejected", {})
            for name, tv in sigs.items():
                chunks.setdefault(name, []).append(tv)
        merged = {
            name: (np.concatenate([t for t, _ in c]), np.concatenate([v for _, v in c]))
            for name, c in chunks.items()
        }
        meta = dict(meta, recovered_from_segments=len(files))
        out[station] = StationSignals(station, meta, merged, rejected)
    if not out:
        raise FileNotFoundError(f"no station signals in {folder}")
    return out
