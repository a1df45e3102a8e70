"""The task reference path X_ref that every operator draws (DESIGN.md §7, `[task]`).

The path lies in the horizontal plane z = center_m[2], over the contact surface. With ω = 2π / period_s
and (cx, cy) the first two entries of `center_m`:

- ``circle``:  x = cx + r·sin(ωt),  y = cy + r·cos(ωt)          (a circle of radius r around the centre,
  starting at (cx, cy + r) and running clockwise seen from above)
- ``figure8``: x = cx + r·sin(ωt),  y = cy + r·sin(ωt)·cos(ωt)  (a lemniscate through the centre)
- ``line``:    x = cx + r·sin(ωt),  y = cy                      (a back-and-forth stroke along x)

On top of the shape, the pen may lift and press periodically (so it makes and breaks contact, which is what
force feedback must render): z = center_m[2] + lift_m · (1 − cos(2π t / lift_period_s)) / 2, lowest (pressing
deepest) at t = 0. `lift_m = 0` keeps the path flat; the scenario's `[task]` default lifts it
(common.scenario.TaskConfig).

Velocity and acceleration are the analytic derivatives. Times are seconds since the shared task start t0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SHAPES = ("circle", "figure8", "line")


@dataclass(frozen=True)
class TaskPath:
    """A periodic reference path X_ref(t) in metres, world frame (robot base at the origin)."""

    shape: str = "circle"
    """One of `SHAPES`."""
    center_m: tuple[float, float, float] = (0.55, 0.0, 0.198)
    """Centre of the path; its z is the height of the whole path (2 mm below the default surface top)."""
    radius_m: float = 0.10
    """Radius r (circle), half-width (figure8, line)."""
    period_s: float = 10.0
    """Time for one full lap."""
    lift_m: float = 0.0
    """Peak-to-peak height of the periodic lift above the path's lowest z (0: flat)."""
    lift_period_s: float = 5.0
    """Period of the lift-and-press cycle."""

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"shape: unknown shape {self.shape!r}, expected one of {', '.join(SHAPES)}")
        center = tuple(float(c) for c in self.center_m)
        if len(center) != 3 or not all(math.isfinite(c) for c in center):
            raise ValueError(f"center_m: expected three finite numbers, got {self.center_m!r}")
        object.__setattr__(self, "center_m", center)  # accept lists (TOML arrays), store a tuple
        if not (math.isfinite(self.radius_m) and self.radius_m > 0.0):
            raise ValueError(f"radius_m: must be a finite number > 0, got {self.radius_m!r}")
        if not (math.isfinite(self.period_s) and self.period_s > 0.0):
            raise ValueError(f"period_s: must be a finite number > 0, got {self.period_s!r}")
        if not (math.isfinite(self.lift_m) and self.lift_m >= 0.0):
            raise ValueError(f"lift_m: must be a finite number >= 0, got {self.lift_m!r}")
        if not (math.isfinite(self.lift_period_s) and self.lift_period_s > 0.0):
            raise ValueError(f"lift_period_s: must be a finite number > 0, got {self.lift_period_s!r}")

    @classmethod
    def from_config(cls, cfg) -> TaskPath:
        """The path a scenario's `[task]` table (common.scenario.TaskConfig) describes."""
        return cls(
            shape=cfg.shape,
            center_m=tuple(cfg.center_m),
            radius_m=cfg.radius_m,
            period_s=cfg.period_s,
            lift_m=cfg.lift_m,
            lift_period_s=cfg.lift_period_s,
        )

    @property
    def lift_omega_rad_s(self) -> float:
        """Angular rate of the lift, 2π / lift_period_s."""
        return 2.0 * math.pi / self.lift_period_s

    @property
    def omega_rad_s(self) -> float:
        """Angular rate ω = 2π / period_s."""
        return 2.0 * math.pi / self.period_s

    def position_m(self, t_s: float | np.ndarray) -> np.ndarray:
        """X_ref at time t_s: shape (3,) for a scalar time, (N, 3) for N times."""
        if isinstance(t_s, float | int):  # one tick's time: plain floats, ~5x faster than the array path
            return np.array(self.position_xyz_m(float(t_s)))
        t, scalar = _times(t_s)
        w, r = self.omega_rad_s, self.radius_m
        s, c = np.sin(w * t), np.cos(w * t)
        out = np.empty((t.size, 3))
        out[:, 0] = r * s
        if self.shape == "circle":
            out[:, 1] = r * c
        elif self.shape == "figure8":
            out[:, 1] = r * s * c
        else:
            out[:, 1] = 0.0
        out[:, 2] = 0.5 * self.lift_m * (1.0 - np.cos(self.lift_omega_rad_s * t))
        out += np.asarray(self.center_m)
        return out[0] if scalar else out

    def position_xyz_m(self, t: float) -> list[float]:
        """`position_m` for one time as three Python floats (the same expressions; the per-tick path)."""
        w, r = self.omega_rad_s, self.radius_m
        s, c = math.sin(w * t), math.cos(w * t)
        y = r * c if self.shape == "circle" else r * s * c if self.shape == "figure8" else 0.0
        z = 0.5 * self.lift_m * (1.0 - math.cos(self.lift_omega_rad_s * t))
        cx, cy, cz = self.center_m
        return [r * s + cx, y + cy, z + cz]

    def velocity_m_s(self, t_s: float | np.ndarray) -> np.ndarray:
        """dX_ref/dt at time t_s, same shapes as `position_m`."""
        t, scalar = _times(t_s)
        w, r = self.omega_rad_s, self.radius_m
        out = np.zeros((t.size, 3))
        out[:, 0] = r * w * np.cos(w * t)
        if self.shape == "circle":
            out[:, 1] = -r * w * np.sin(w * t)
        elif self.shape == "figure8":
            out[:, 1] = r * w * np.cos(2.0 * w * t)  # d/dt (r/2)·sin(2ωt)
        wl = self.lift_omega_rad_s
        out[:, 2] = 0.5 * self.lift_m * wl * np.sin(wl * t)
        return out[0] if scalar else out

    def acceleration_m_s2(self, t_s: float | np.ndarray) -> np.ndarray:
        """d²X_ref/dt² at time t_s, same shapes as `position_m`."""
        t, scalar = _times(t_s)
        w, r = self.omega_rad_s, self.radius_m
        out = np.zeros((t.size, 3))
        out[:, 0] = -r * w**2 * np.sin(w * t)
        if self.shape == "circle":
            out[:, 1] = -r * w**2 * np.cos(w * t)
        elif self.shape == "figure8":
            out[:, 1] = -2.0 * r * w**2 * np.sin(2.0 * w * t)
        wl = self.lift_omega_rad_s
        out[:, 2] = 0.5 * self.lift_m * wl**2 * np.cos(wl * t)
        return out[0] if scalar else out


class RecordedPath:
    """A target path given as samples (t_s (N,), xyz_m (N, 3)), e.g. the recording a replayed pilot draws:
    linearly interpolated and held at its first and last samples; derivatives by central differences."""

    shape = "recorded"

    def __init__(self, t_s: np.ndarray, xyz_m: np.ndarray) -> None:
        self.t_s = np.asarray(t_s, dtype=np.float64)
        self.xyz_m = np.asarray(xyz_m, dtype=np.float64)
        if self.t_s.ndim != 1 or self.t_s.size < 2 or self.xyz_m.shape != (self.t_s.size, 3):
            raise ValueError("a recorded path needs at least two samples of (t, x, y, z)")
        self._v = np.gradient(self.xyz_m, self.t_s, axis=0)
        self._a = np.gradient(self._v, self.t_s, axis=0)
        self.center_m = tuple(float(c) for c in self.xyz_m[0])

    def _interp(self, values: np.ndarray, t_s: float | np.ndarray) -> np.ndarray:
        t, scalar = _times(t_s)
        out = np.stack([np.interp(t, self.t_s, values[:, a]) for a in range(3)], axis=1)
        return out[0] if scalar else out

    def position_m(self, t_s: float | np.ndarray) -> np.ndarray:
        return self._interp(self.xyz_m, t_s)

    def position_xyz_m(self, t: float) -> list[float]:
        return self.position_m(float(t)).tolist()

    def velocity_m_s(self, t_s: float | np.ndarray) -> np.ndarray:
        return self._interp(self._v, t_s)

    def acceleration_m_s2(self, t_s: float | np.ndarray) -> np.ndarray:
        return self._interp(self._a, t_s)


class RestPoint(RecordedPath):
    """No target (`[task] shape = "none"`): only a place, the task centre, where a live pilot starts."""

    shape = "none"

    def __init__(self, center_m: tuple[float, float, float]) -> None:
        c = np.asarray(center_m, dtype=np.float64)
        super().__init__(np.array([0.0, 1.0]), np.stack([c, c]))


def _times(t_s: float | np.ndarray) -> tuple[np.ndarray, bool]:
    """Times as a 1-D float array, and whether the caller passed a scalar."""
    t = np.asarray(t_s, dtype=float)
    if t.ndim > 1:
        raise ValueError(f"t_s: expected a scalar or a 1-D array of times, got shape {t.shape}")
    return np.atleast_1d(t), t.ndim == 0
