"""Interaction trials on the simulated iiwa: presses and slides on each material (paper §III-C).

Each trial moves the pen from a few millimetres above the surface down into it, either holds it there
(`press`) or drags it sideways (`slide`), and lifts it again. Depth, vertical speed, start position, hold
time and (for slides) lateral speed and direction are drawn from a numpy Generator seeded by
(seed, material, trial index), so every trial is reproducible on its own. Moves between waypoints follow a
minimum-jerk (quintic smoothstep) profile whose peak speed is the drawn speed.

Every tick records the flange force/torque reading F_se (the measured force, training only) and the
Kalman-filtered slave state X̂_s that the estimator sees: the master-side filter of common.kalman
(`FusionKalman`, one observation row, the preset given) run over the tool-tip positions. The filter runs
from the first free-air positioning move, so it has settled when the recorded part begins.

Trials are returned as one column table (`dict[str, np.ndarray]`) with the material label in every row;
`write_trials` / `read_trials` store it as Parquet.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from common.kalman import FusionKalman, make_preset
from common.materials import get_material
from common.scenario import SURFACE_TOP_Z_M
from slave_station.robot import IiwaSim, RobotConfig

logger = logging.getLogger(__name__)

TRIAL_MATERIALS = ("hard_silicon", "soft_silicon", "sponge")
AXES = ("x", "y", "z")
STATE_COLUMNS = tuple(f"xs_hat_{a}{d}" for a in AXES for d in ("", "_dot", "_ddot"))
"""X̂_s per axis: position (m), velocity (m/s), acceleration (m/s²)."""


@dataclass(frozen=True)
class TrialSettings:
    """Ranges the trial parameters are drawn from (uniform unless stated)."""

    control_dt_s: float = 0.01
    kalman_preset: str = "paper"
    depth_m: tuple[float, float] = (0.0005, 0.0035)
    """Commanded indentation below the surface top."""
    speed_m_s: tuple[float, float] = (0.004, 0.015)
    """Peak vertical speed of the descent and the lift."""
    start_clearance_m: float = 0.003
    """Height above the surface where each trial starts and ends."""
    hold_s: tuple[float, float] = (0.3, 0.8)
    """Time spent at depth (press) or sliding (slide)."""
    slide_speed_m_s: tuple[float, float] = (0.02, 0.08)
    slide_probability: float = 0.5
    xy_min_m: tuple[float, float] = (0.45, -0.10)
    xy_max_m: tuple[float, float] = (0.65, 0.10)
    settle_s: float = 0.3
    """Free-air hold before and after the recorded part."""
    reposition_speed_m_s: float = 0.15
    """Speed of the unrecorded free-air move to the next trial's start."""

    def __post_init__(self) -> None:
        for name in ("depth_m", "speed_m_s", "hold_s", "slide_speed_m_s"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi:
                raise ValueError(f"{name} must satisfy 0 < low <= high, got {(lo, hi)!r}")
        if not 0.0 <= self.slide_probability <= 1.0:
            raise ValueError(f"slide_probability must lie in [0, 1], got {self.slide_probability!r}")


@dataclass(frozen=True)
class TrialPlan:
    """The drawn parameters of one trial."""

    material: str
    index: int
    kind: str  # "press" | "slide"
    x_m: float
    y_m: float
    depth_m: float
    speed_m_s: float
    hold_s: float
    slide_speed_m_s: float
    slide_heading_rad: float


def plan_trial(material: str, index: int, seed: int, s: TrialSettings) -> TrialPlan:
    """Draw one trial's parameters from a Generator seeded by (seed, material, index)."""
    mat_id = TRIAL_MATERIALS.index(material)
    rng = np.random.default_rng([seed, mat_id, index])
    kind = "slide" if rng.random() < s.slide_probability else "press"
    return TrialPlan(
        material=material,
        index=index,
        kind=kind,
        x_m=float(rng.uniform(s.xy_min_m[0], s.xy_max_m[0])),
        y_m=float(rng.uniform(s.xy_min_m[1], s.xy_max_m[1])),
        depth_m=float(rng.uniform(*s.depth_m)),
        speed_m_s=float(rng.uniform(*s.speed_m_s)),
        hold_s=float(rng.uniform(*s.hold_s)),
        slide_speed_m_s=float(rng.uniform(*s.slide_speed_m_s)),
        slide_heading_rad=float(rng.uniform(-np.pi, np.pi)),
    )


def _min_jerk(p0: np.ndarray, p1: np.ndarray, peak_speed_m_s: float, dt_s: float) -> np.ndarray:
    """Points from p0 to p1 (excluding p0) on a quintic smoothstep with the given peak speed."""
    dist = float(np.linalg.norm(p1 - p0))
    if dist == 0.0:
        return np.empty((0, 3))
    duration = 1.875 * dist / peak_speed_m_s  # peak of the quintic's derivative is 1.875 / T
    n = max(1, int(np.ceil(duration / dt_s)))
    u = np.arange(1, n + 1) / n
    s = 10 * u**3 - 15 * u**4 + 6 * u**5
    return p0 + s[:, None] * (p1 - p0)


def trial_waypoints(plan: TrialPlan, s: TrialSettings, top_z_m: float = SURFACE_TOP_Z_M) -> np.ndarray:
    """(T, 3) tool-tip targets of the recorded part of a trial, one per control tick."""
    dt = s.control_dt_s
    above = np.array([plan.x_m, plan.y_m, top_z_m + s.start_clearance_m])
    bottom = np.array([plan.x_m, plan.y_m, top_z_m - plan.depth_m])
    hold_n = max(1, int(round(plan.hold_s / dt)))
    settle_n = max(1, int(round(s.settle_s / dt)))
    parts = [np.repeat(above[None], settle_n, axis=0), _min_jerk(above, bottom, plan.speed_m_s, dt)]
    if plan.kind == "slide":
        heading = np.array([np.cos(plan.slide_heading_rad), np.sin(plan.slide_heading_rad), 0.0])
        end = bottom + heading * plan.slide_speed_m_s * plan.hold_s
        parts.append(_min_jerk(bottom, end, plan.slide_speed_m_s, dt))
        bottom = end
    else:
        parts.append(np.repeat(bottom[None], hold_n, axis=0))
    lifted = np.array([bottom[0], bottom[1], top_z_m + s.start_clearance_m])
    parts += [_min_jerk(bottom, lifted, plan.speed_m_s, dt), np.repeat(lifted[None], settle_n, axis=0)]
    return np.concatenate(parts)


def run_trials(
    material: str, n_trials: int, seed: int, s: TrialSettings | None = None
) -> dict[str, np.ndarray]:
    """Run `n_trials` trials on `material` in one simulated world; one row per control tick."""
    s = s or TrialSettings()
    if material not in TRIAL_MATERIALS:
        raise ValueError(f"material must be one of {TRIAL_MATERIALS}, got {material!r}")
    get_material(material)
    if n_trials < 1:
        raise ValueError(f"n_trials must be >= 1, got {n_trials}")
    rows: dict[str, list] = {k: [] for k in ("trial", "kind", "t_s")}
    arrays: dict[str, list[np.ndarray]] = {"cmd": [], "ee": [], "xs_hat": [], "force": []}
    kf_preset = make_preset(s.kalman_preset, s.control_dt_s)
    cfg = RobotConfig(control_dt_s=s.control_dt_s, surface=material, surface_top_z_m=SURFACE_TOP_Z_M)
    with IiwaSim(cfg) as sim:
        pos = sim.home_tool_pos_m()
        kf = FusionKalman(kf_preset, n_obs=1, control_dt_s=s.control_dt_s)
        for i in range(n_trials):
            plan = plan_trial(material, i, seed, s)
            targets = trial_waypoints(plan, s)
            # Unrecorded free-air move to this trial's start; the filter keeps running.
            for x in _min_jerk(pos, targets[0], s.reposition_speed_m_s, s.control_dt_s):
                sim.command(x)
                kf.step(sim.step().ee_pos_m[None, :])
            for k, x in enumerate(targets):
                sim.command(x)
                st = sim.step()
                X_s_hat = kf.step(st.ee_pos_m[None, :])  # (3 axes, [x, ẋ, ẍ])
                rows["trial"].append(i)
                rows["kind"].append(plan.kind)
                rows["t_s"].append(k * s.control_dt_s)
                arrays["cmd"].append(x)
                arrays["ee"].append(st.ee_pos_m)
                arrays["xs_hat"].append(X_s_hat.ravel())
                arrays["force"].append(st.force_n)
            pos = targets[-1]
    out: dict[str, np.ndarray] = {
        "material": np.full(len(rows["trial"]), material),
        "trial": np.asarray(rows["trial"], dtype=np.int64),
        "kind": np.asarray(rows["kind"]),
        "t_s": np.asarray(rows["t_s"]),
    }
    for name, cols in (
        ("cmd", [f"cmd_{a}_m" for a in AXES]),
        ("ee", [f"ee_{a}_m" for a in AXES]),
        ("xs_hat", list(STATE_COLUMNS)),
        ("force", [f"f_se_{a}_n" for a in AXES]),
    ):
        block = np.asarray(arrays[name])
        for j, col in enumerate(cols):
            out[col] = block[:, j]
    logger.info("trials: %s, %d trials, %d ticks", material, n_trials, len(out["trial"]))
    return out


def generate_trials(
    n_trials: int, seed: int, s: TrialSettings | None = None, materials: tuple[str, ...] = TRIAL_MATERIALS
) -> dict[str, np.ndarray]:
    """`n_trials` trials on each material, concatenated (rows carry their material label)."""
    parts = [run_trials(m, n_trials, seed, s) for m in materials]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def settings_dict(s: TrialSettings) -> dict:
    """The settings as plain JSON-able values (for cache keys and provenance)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(s).items()}


def write_trials(table: dict[str, np.ndarray], path: str | Path, meta: dict | None = None) -> Path:
    """Store the trial table as Parquet; `meta` goes into the file's key–value metadata as JSON."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tbl = pa.table({k: pa.array(v) for k, v in table.items()})
    tbl = tbl.replace_schema_metadata({"teleop": json.dumps(meta or {}, sort_keys=True)})
    tmp = path.with_suffix(".tmp")
    pq.write_table(tbl, tmp)
    tmp.replace(path)
    return path


def read_trials(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """The trial table and its metadata, as written by `write_trials`."""
    import json

    import pyarrow.parquet as pq

    tbl = pq.read_table(path)
    meta = json.loads((tbl.schema.metadata or {}).get(b"teleop", b"{}"))
    return {name: tbl.column(name).to_numpy(zero_copy_only=False) for name in tbl.column_names}, meta
