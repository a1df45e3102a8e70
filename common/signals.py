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

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np


@dataclass
class Signal:
    """One named signal: sample times (ns, shared clock) and a fixed-length vector per sample."""

    t_ns: list[int] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)

    def array(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.t_ns, dtype=np.int64), np.asarray(self.values, dtype=np.float64)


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
        sig.t_ns.append(int(t_ns))
        # Keep a float64 copy as it is; converting to lists happens once, when the file is written. The
        # common case, an array, takes a fast path (a 1 kHz station records ~10 signals a tick).
        if type(values) is np.ndarray:
            sig.values.append(values.ravel().astype(np.float64))  # astype copies
        else:
            sig.values.append(np.array(values, dtype=np.float64).reshape(-1))

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def take_segment(self) -> dict:
        """The samples recorded since the last call (cheap: list slices; encode elsewhere)."""
        out = {}
        for k, sig in self.signals.items():
            start = self._written.get(k, 0)
            n = len(sig.t_ns)
            if n > start:
                out[k] = (sig.t_ns[start:n], sig.values[start:n])
                self._written[k] = n
        return {
            "meta": {"station": self.station, **self.meta},
            "signals": out,
            "rejected": dict(self.rejected),
        }

    def to_builtins(self) -> dict:
        return {
            "meta": {"station": self.station, **self.meta},
            "signals": {
                k: {"t_ns": s.t_ns, "values": np.asarray(s.values, dtype=np.float64).tolist()}
                for k, s in self.signals.items()
            },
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


def write_segment(segment: dict, run_dir: str | Path, index: int) -> Path:
    """Write one segment from `SignalLog.take_segment` as `signals/<station>.parts/<index>.json`."""
    station = segment["meta"]["station"]
    folder = Path(run_dir) / "signals" / f"{station}.parts"
    folder.mkdir(parents=True, exist_ok=True)
    body = {
        "meta": segment["meta"],
        "signals": {
            k: {"t_ns": t, "values": np.asarray(v, dtype=np.float64).tolist()}
            for k, (t, v) in segment["signals"].items()
        },
        "rejected": segment["rejected"],
    }
    out = folder / f"{index:06d}.json"
    tmp = out.with_suffix(".tmp")
    tmp.write_bytes(msgspec.json.encode(body))
    tmp.replace(out)
    return out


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
