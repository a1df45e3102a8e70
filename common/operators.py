"""Operators: synthetic humans drawing the task path, and replayed recordings (DESIGN.md §4).

A `SyntheticOperator` commands, at task time t (seconds since t0),

    X(t) = X_ref(max(t − lag, 0)) + tremor(t) + drift(t) + errors(t)

- tremor: per axis the sum of `TREMOR_COMPONENTS` sinusoids with frequencies uniform in
  `TREMOR_BAND_HZ` (physiological tremor, 8–12 Hz) and uniform random phases, with equal amplitudes
  a = tremor_m·sqrt(2 / TREMOR_COMPONENTS), so each axis's RMS over a long window equals `tremor_m`
  (sinusoids of distinct frequencies are orthogonal on average, so their mean squares add: a²/2 each).
- drift: per axis the sum of `DRIFT_COMPONENTS` sinusoids with frequencies uniform in `DRIFT_BAND_HZ`
  (below 0.1 Hz) and random phases, each of amplitude drift_m / DRIFT_COMPONENTS, so |drift| ≤ drift_m.
- errors: each `SubjectiveError` is a raised-cosine excursion
  amplitude_m·(1 − cos(2π(t − start)/duration))/2 on its axis over [start, start + duration], zero
  outside: continuous with a continuous derivative, peak amplitude_m at the window's middle.

An attentive co-pilot (paper §III-A: "aware of the error at the master side ... compensated by improving its
own trajectory") multiplies its own error offsets by 1 − s(t), where s(t) ∈ [0, 1] is 1 while any master
error window is active, ramps smoothly (raised cosine, `ATTENTION_RAMP_S`) just inside each window's edges,
and is 0 outside all of them. Overlapping windows combine as s = 1 − Π(1 − s_i), which stays smooth.

Every random part is drawn from `np.random.default_rng(spec.seed)` at construction; evaluation is pure.
`ReplayOperator` interpolates a recording; `read_csv`/`write_csv` are the only file I/O in this module.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from common.task import TaskPath

AXES = ("x", "y", "z")
TREMOR_BAND_HZ = (8.0, 12.0)
TREMOR_COMPONENTS = 3
DRIFT_BAND_HZ = (0.01, 0.1)
DRIFT_COMPONENTS = 3
ATTENTION_RAMP_S = 0.25
"""Longest ramp of an attentive co-pilot's suppression at each edge of a master error window."""
CSV_COLUMNS = ("t_s", "x_m", "y_m", "z_m")


@dataclass(frozen=True)
class SubjectiveError:
    """A scheduled operator mistake: a smooth excursion of `amplitude_m` on `axis` (DESIGN.md §4)."""

    start_s: float
    """Task time the excursion begins."""
    duration_s: float
    """Length of the window, > 0."""
    amplitude_m: float
    """Peak offset, signed."""
    axis: str = "x"
    """``"x"``, ``"y"`` or ``"z"``."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_s) and self.start_s >= 0.0):
            raise ValueError(f"start_s: must be a finite number >= 0, got {self.start_s!r}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise ValueError(f"duration_s: must be a finite number > 0, got {self.duration_s!r}")
        if not math.isfinite(self.amplitude_m):
            raise ValueError(f"amplitude_m: must be finite, got {self.amplitude_m!r}")
        if self.axis not in AXES:
            raise ValueError(f"axis: unknown axis {self.axis!r}, expected one of {', '.join(AXES)}")

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def active(self, t_s: float | np.ndarray) -> np.ndarray:
        """Whether t_s lies in the closed window [start_s, end_s]."""
        t = np.asarray(t_s, dtype=float)
        return (t >= self.start_s) & (t <= self.end_s)

    def offset_m(self, t_s: float | np.ndarray) -> np.ndarray:
        """The excursion on this error's axis (a scalar per time): raised cosine inside the window."""
        t = np.asarray(t_s, dtype=float)
        phase = np.clip((t - self.start_s) / self.duration_s, 0.0, 1.0)
        return self.amplitude_m * 0.5 * (1.0 - np.cos(2.0 * np.pi * phase))


@dataclass(frozen=True)
class OperatorSpec:
    """What a synthetic human adds to the task path. Defaults: a steady hand with 0.1 mm tremor."""

    seed: int = 0
    """Seeds every random part (tremor and drift frequencies and phases)."""
    tremor_m: float = 1e-4
    """RMS of the physiological tremor (8–12 Hz) on each axis."""
    lag_s: float = 0.0
    """Reaction lag: the operator draws the path as it was lag_s ago."""
    drift_m: float = 0.0
    """Bound on the slow (< 0.1 Hz) drift on each axis."""
    errors: tuple[SubjectiveError, ...] = ()
    """Scheduled subjective errors."""

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) or self.seed < 0:
            raise ValueError(f"seed: must be an integer >= 0, got {self.seed!r}")
        for name in ("tremor_m", "lag_s", "drift_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
        errors = tuple(self.errors)
        for k, e in enumerate(errors):
            if not isinstance(e, SubjectiveError):
                raise ValueError(f"errors[{k}]: expected a SubjectiveError, got {type(e).__name__}")
        object.__setattr__(self, "errors", errors)  # accept lists, store a tuple


@dataclass(frozen=True)
class Deadman:
    """An operator's enable (deadman) switch: held except inside the `released` windows (start_s, duration_s).

    A released operator's input drops out of the fusion; with every operator released the station stops
    commanding, so the slave's watchdog holds the robot.
    """

    released: tuple[tuple[float, float], ...] = ()

    def engaged(self, t_s: float) -> bool:
        return not any(start <= t_s < start + duration for start, duration in self.released)


def deadmen_for(
    n_operators: int, deadmen: Sequence[Deadman] | None, operators: Sequence[Operator] = ()
) -> list[Deadman]:
    """One deadman switch per operator (always held when none are given). An operator that carries its own
    enable switch (a live pilot: `teleoperators.live.LiveOperator`) is its own deadman."""
    out = list(deadmen) if deadmen is not None else [Deadman()] * n_operators
    if len(out) != n_operators:
        raise ValueError(f"{len(out)} deadman switches for {n_operators} operators")
    return [
        op if callable(getattr(op, "engaged", None)) else d for op, d in zip(operators, out, strict=False)
    ] + out[len(operators) :]


def sample_operators(
    operators: Sequence[Operator], deadmen: Sequence[Deadman], t_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every operator's command at t_s: (z (n, 3), engaged (n,) bool, z with released operators as NaN).

    The NaN rows are what a fusion filter skips, so a released operator drops out of it.
    """
    z = np.array([op.position_m(t_s) for op in operators])  # as np.stack, without its checks (a tick's cost)
    flags = [d.engaged(t_s) for d in deadmen]
    engaged = np.array(flags, dtype=bool)
    if all(flags):  # the usual tick: nothing to mask (callers never write into z or z_used)
        return z, engaged, z
    return z, engaged, np.where(engaged[:, None], z, np.nan)


@runtime_checkable
class Operator(Protocol):
    """Anything that commands a position: synthetic, replayed, and later a live device."""

    def position_m(self, t_s: float) -> np.ndarray:
        """Commanded position (3,) in metres at task time t_s (seconds since t0)."""
        ...


def _sinusoid_sum(t: np.ndarray, amp: np.ndarray, freq_hz: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """Σ_k amp[a,k]·sin(2π f[a,k] t + φ[a,k]) for each axis a: (N,) times → (N, 3)."""
    arg = 2.0 * np.pi * t[:, None, None] * freq_hz[None] + phase[None]
    return np.sum(amp[None] * np.sin(arg), axis=2)


def _raised_cosine_ramp(x: np.ndarray) -> np.ndarray:
    """0 for x ≤ 0, 1 for x ≥ 1, (1 − cos πx)/2 between: continuous with a continuous derivative."""
    x = np.clip(x, 0.0, 1.0)
    return 0.5 * (1.0 - np.cos(np.pi * x))


class SyntheticOperator:
    """A simulated human following `task` with the imperfections of `spec` (see the module docstring)."""

    def __init__(
        self,
        task: TaskPath,
        spec: OperatorSpec,
        *,
        attentive_to: Sequence[SubjectiveError] = (),
    ) -> None:
        """`attentive_to`: the masters' error windows; while one is active this operator suppresses its
        own errors (an attentive co-pilot, paper §III-A). Empty: never suppresses."""
        self.task = task
        self.spec = spec
        self.attentive_to: tuple[SubjectiveError, ...] = tuple(attentive_to)
        for k, e in enumerate(self.attentive_to):
            if not isinstance(e, SubjectiveError):
                raise ValueError(f"attentive_to[{k}]: expected a SubjectiveError, got {type(e).__name__}")
        rng = np.random.default_rng(spec.seed)
        shape = (3, TREMOR_COMPONENTS)
        self._tremor_f_hz = rng.uniform(*TREMOR_BAND_HZ, size=shape)
        self._tremor_phase = rng.uniform(0.0, 2.0 * np.pi, size=shape)
        self._tremor_amp = np.full(shape, spec.tremor_m * math.sqrt(2.0 / TREMOR_COMPONENTS))
        shape = (3, DRIFT_COMPONENTS)
        self._drift_f_hz = rng.uniform(*DRIFT_BAND_HZ, size=shape)
        self._drift_phase = rng.uniform(0.0, 2.0 * np.pi, size=shape)
        self._drift_amp = np.full(shape, spec.drift_m / DRIFT_COMPONENTS)
        # Tremor and drift stacked for the scalar fast path: Σ amp·sin(ω t + φ) per axis.
        self._osc_amp = np.concatenate([self._tremor_amp, self._drift_amp], axis=1)
        self._osc_w = 2.0 * np.pi * np.concatenate([self._tremor_f_hz, self._drift_f_hz], axis=1)
        self._osc_phase = np.concatenate([self._tremor_phase, self._drift_phase], axis=1)
        # The same per axis as (amp, ω, φ) floats, for `position_m`: (first oscillator, the others).
        self._osc_rows: list[tuple[tuple[float, float, float], list[tuple[float, float, float]]]] = []
        for amps, ws, phases in zip(
            self._osc_amp.tolist(), self._osc_w.tolist(), self._osc_phase.tolist(), strict=True
        ):
            row = list(zip(amps, ws, phases, strict=True))
            self._osc_rows.append((row[0], row[1:]))

    # --- components, each (3,) for a scalar time or (N, 3) for N times ---

    def tremor_m(self, t_s: float | np.ndarray) -> np.ndarray:
        """The tremor offset alone."""
        t, scalar = _times(t_s)
        out = _sinusoid_sum(t, self._tremor_amp, self._tremor_f_hz, self._tremor_phase)
        return out[0] if scalar else out

    def drift_m(self, t_s: float | np.ndarray) -> np.ndarray:
        """The slow drift offset alone."""
        t, scalar = _times(t_s)
        out = _sinusoid_sum(t, self._drift_amp, self._drift_f_hz, self._drift_phase)
        return out[0] if scalar else out

    def suppression(self, t_s: float | np.ndarray) -> np.ndarray:
        """s(t) ∈ [0, 1]: how much of its own error an attentive operator suppresses (0 if not attentive)."""
        t = np.asarray(t_s, dtype=float)
        keep = np.ones_like(t)
        for w in self.attentive_to:
            ramp_s = min(ATTENTION_RAMP_S, w.duration_s / 4.0)
            s_i = _raised_cosine_ramp((t - w.start_s) / ramp_s) * _raised_cosine_ramp((w.end_s - t) / ramp_s)
            keep = keep * (1.0 - s_i)
        return 1.0 - keep

    def error_offset_m(self, t_s: float | np.ndarray) -> np.ndarray:
        """The sum of this operator's subjective errors, after any attentive suppression."""
        t, scalar = _times(t_s)
        out = np.zeros((t.size, 3))
        for e in self.spec.errors:
            out[:, AXES.index(e.axis)] += e.offset_m(t)
        if self.attentive_to:
            out *= (1.0 - self.suppression(t))[:, None]
        return out[0] if scalar else out

    def error_active(self, t_s: float) -> bool:
        """Whether one of this operator's error windows contains t_s and is not fully suppressed."""
        in_window = any(bool(e.active(t_s)) for e in self.spec.errors)
        return in_window and float(self.suppression(t_s)) < 1.0

    # --- the command ---

    def positions_m(self, t_s: np.ndarray) -> np.ndarray:
        """Commanded positions (N, 3) at the task times t_s (N,)."""
        t, _ = _times(t_s)
        path = self.task.position_m(np.maximum(t - self.spec.lag_s, 0.0))
        return path + self.tremor_m(t) + self.drift_m(t) + self.error_offset_m(t)

    def position_m(self, t_s: float) -> np.ndarray:
        """Commanded position (3,) at task time t_s.

        The same sum as `positions_m` (a test holds them equal) on a scalar fast path in Python floats: this
        runs every tick of a station loop, where numpy's per-call overhead on (3, k) arrays dominates. The
        oscillators are added in numpy's order, which is left to right for a row of fewer than 8 terms
        (6 here; numpy sums 8 or more pairwise), and `math.sin` is the libm sine numpy also calls here, so the
        result is bit for bit that of the array form.
        """
        t = float(t_s)
        out = self.task.position_xyz_m(max(t - self.spec.lag_s, 0.0))
        for ax, ((a, w, ph), rest) in enumerate(self._osc_rows):  # tremor and drift: Σ_k amp·sin(ω t + φ)
            osc = a * math.sin(w * t + ph)
            for a, w, ph in rest:
                osc += a * math.sin(w * t + ph)
            out[ax] += osc
        if self.spec.errors:
            keep = 1.0  # 1 − suppression(t), scalar form
            for w in self.attentive_to:
                if w.start_s < t < w.end_s:
                    ramp_s = min(ATTENTION_RAMP_S, w.duration_s / 4.0)
                    up = 0.5 * (1.0 - math.cos(math.pi * min((t - w.start_s) / ramp_s, 1.0)))
                    down = 0.5 * (1.0 - math.cos(math.pi * min((w.end_s - t) / ramp_s, 1.0)))
                    keep *= 1.0 - up * down
            for e in self.spec.errors:
                if e.start_s < t < e.start_s + e.duration_s and keep > 0.0:
                    phase = (t - e.start_s) / e.duration_s
                    out[AXES.index(e.axis)] += (
                        keep * e.amplitude_m * 0.5 * (1.0 - math.cos(2.0 * math.pi * phase))
                    )
        return np.array(out)


class ReplayOperator:
    """A recorded trajectory, linearly interpolated and held at its first and last samples."""

    def __init__(self, t_s: np.ndarray, xyz_m: np.ndarray) -> None:
        t = np.asarray(t_s, dtype=float)
        xyz = np.asarray(xyz_m, dtype=float)
        _check_samples(t, xyz)
        self.t_s = t
        self.xyz_m = xyz

    @classmethod
    def from_csv(cls, path: str | Path) -> ReplayOperator:
        """Load a recording written by `write_csv` (header t_s,x_m,y_m,z_m). Reads a file."""
        return cls(*read_csv(path))

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    def positions_m(self, t_s: np.ndarray) -> np.ndarray:
        """Positions (N, 3) at times t_s (N,)."""
        t, _ = _times(t_s)
        return np.stack([np.interp(t, self.t_s, self.xyz_m[:, a]) for a in range(3)], axis=1)

    def position_m(self, t_s: float) -> np.ndarray:
        """Position (3,) at time t_s."""
        return self.positions_m(np.array([float(t_s)]))[0]


def _check_samples(t: np.ndarray, xyz: np.ndarray) -> None:
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"t_s: expected a non-empty 1-D array, got shape {t.shape}")
    if xyz.shape != (t.size, 3):
        raise ValueError(f"xyz_m: expected shape ({t.size}, 3) to match t_s, got {xyz.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t_s: contains NaN or infinite values")
    if not np.all(np.isfinite(xyz)):
        raise ValueError("xyz_m: contains NaN or infinite values")
    if np.any(np.diff(t) <= 0.0):
        k = int(np.argmax(np.diff(t) <= 0.0)) + 1
        raise ValueError(f"t_s: times must strictly increase, sample {k} ({t[k]}) follows {t[k - 1]}")


def read_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read (t_s (N,), xyz_m (N, 3)) from a CSV with columns t_s,x_m,y_m,z_m. Reads a file.

    Extra columns are ignored. Raises ValueError on a missing column, a non-numeric or non-finite value,
    no rows, or times that do not strictly increase.
    """
    path = Path(path)
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        header = [h.strip() for h in reader.fieldnames or []]
        missing = [c for c in CSV_COLUMNS if c not in header]
        if missing:
            raise ValueError(
                f"{path}: missing column(s) {', '.join(missing)}; expected {','.join(CSV_COLUMNS)}"
            )
        reader.fieldnames = header
        rows: list[list[float]] = []
        for row in reader:
            try:
                rows.append([float(row[c]) for c in CSV_COLUMNS])
            except (TypeError, ValueError):
                raise ValueError(
                    f"{path}:{reader.line_num}: expected numbers in {','.join(CSV_COLUMNS)}"
                ) from None
    if not rows:
        raise ValueError(f"{path}: no samples")
    data = np.asarray(rows)
    try:
        _check_samples(data[:, 0], data[:, 1:])
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return data[:, 0], data[:, 1:]


def write_csv(path: str | Path, t_s: np.ndarray, xyz_m: np.ndarray) -> None:
    """Write samples as CSV t_s,x_m,y_m,z_m with full float precision (exact round trip). Writes a file."""
    t = np.asarray(t_s, dtype=float)
    xyz = np.asarray(xyz_m, dtype=float)
    _check_samples(t, xyz)
    with Path(path).open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(CSV_COLUMNS)
        for ti, p in zip(t, xyz, strict=True):
            writer.writerow([repr(float(ti)), *(repr(float(v)) for v in p)])


def _times(t_s: float | np.ndarray) -> tuple[np.ndarray, bool]:
    """Times as a 1-D float array, and whether the caller passed a scalar."""
    t = np.asarray(t_s, dtype=float)
    if t.ndim > 1:
        raise ValueError(f"t_s: expected a scalar or a 1-D array of times, got shape {t.shape}")
    return np.atleast_1d(t), t.ndim == 0
