"""The task reference path X_ref that every operator draws (DESIGN.md §7, `[task]`).

The path lies in the horizontal plane z = center_m[2], over the contact surface. With ω = 2π / period_s
and (cx, cy) the first two entries of `center_m`:

- ``circle``:  x = cx + r·sin(ωt),  y = cy + r·cos(ωt)          (a circle of radius r around the centre,
  starting at (cx, cy + r) and running clockwise seen from above)
- ``figure8``: x = cx + r·sin(ωt),  y = cy + r·sin(ωt)·cos(ωt)  (a lemniscate through the centre)
- ``line``:    x = cx + r·sin(ωt),  y = cy                      (a back-and-forth stroke along x)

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

    @property
    def omega_rad_s(self) -> float:
        """Angular rate ω = 2π / period_s."""
        return 2.0 * math.pi / self.period_s

    def position_m(self, t_s: float | np.ndarray) -> np.ndarray:
        """X_ref at time t_s: shape (3,) for a scalar time, (N, 3) for N times."""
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
        out[:, 2] = 0.0
        out += np.asarray(self.center_m)
        return out[0] if scalar else out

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
        return out[0] if scalar else out


def _times(t_s: float | np.ndarray) -> tuple[np.ndarray, bool]:
    """Times as a 1-D float array, and whether the caller passed a scalar."""
    t = np.asarray(t_s, dtype=float)
    if t.ndim > 1:
        raise ValueError(f"t_s: expected a scalar or a 1-D array of times, got shape {t.shape}")
    return np.atleast_1d(t), t.ndim == 0
