"""Signal recording: each station keeps time-stamped signals and writes them to the run folder.

`teleop metrics RUN_DIR` reads these files back, so every run (offline, `teleop up`, docker compose) is
measured by the same code. The file is JSON (`signals/<station>.json`):

    {"meta": {...}, "signals": {name: {"t_ns": [int...], "values": [[float...]...]}}, "rejected": {reason: n}}

`SignalLog` itself does no I/O; `write_signals` / `read_signals` do.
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

    def record(self, name: str, t_ns: int, values) -> None:
        sig = self.signals.get(name)
        if sig is None:
            sig = self.signals[name] = Signal()
        sig.t_ns.append(int(t_ns))
        # Keep a float64 copy as it is; converting to lists happens once, when the file is written.
        sig.values.append(np.array(values, dtype=np.float64).reshape(-1))

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1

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


def read_signals(run_dir: str | Path) -> dict[str, StationSignals]:
    """All stations' signals in a run folder, keyed by station id."""
    folder = Path(run_dir) / "signals"
    files = sorted(folder.glob("*.json"))
    if not files:
        raise FileNotFoundError(f"no station signals in {folder}")
    out: dict[str, StationSignals] = {}
    for f in files:
        raw = msgspec.json.decode(f.read_bytes())
        sigs = {}
        for name, s in raw["signals"].items():
            t = np.asarray(s["t_ns"], dtype=np.int64)
            v = np.asarray(s["values"], dtype=np.float64)
            sigs[name] = (t, v.reshape(len(t), -1))
        station = raw["meta"]["station"]
        out[station] = StationSignals(station, raw["meta"], sigs, raw.get("rejected", {}))
    return out
