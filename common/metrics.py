"""metrics.json from the stations' recorded signals (DESIGN.md §7). Pure computation.

Every signal is sampled at the slave's control ticks on the shared clock by zero-order hold, from
`warmup_s` after the slave first received a master command. A station stamps a tick's records with the
time that tick actually started, a little after its slot t0 + k·period on the shared grid (offline:
exactly on it), and each station's lateness differs; so the records are first put back on their slots
(`tick_slots`), and a tick's sample of another station's signal is that station's sample of the same slot,
as offline. Without it, about half the slave's ticks sampled the master's previous tick in a
distributed run. Baselines come from the same run's signals, over the ticks where their inputs exist, so
every run shows where its strategy stands. Figures that cannot be computed are null, never NaN.
"""

from __future__ import annotations

import numpy as np

from common.assembly import task_path
from common.control import extrapolate
from common.scenario import Scenario, scenario_from_dict
from common.signals import StationSignals

ORACLE_WINDOW_S = 0.5


def zoh(t_ns: np.ndarray, values: np.ndarray, at_ns: np.ndarray) -> np.ndarray:
    """Zero-order hold: the last sample at or before each instant (NaN before the first)."""
    idx = np.searchsorted(t_ns, at_ns, side="right") - 1
    out = values[np.clip(idx, 0, None)].astype(np.float64)
    out[idx < 0] = np.nan
    return out


def on_grid(t_ns: np.ndarray, t0_ns: int, period_ns: int) -> np.ndarray:
    """Each time moved down to its control slot t0 + k·period (times before t0 to earlier slots)."""
    t = np.asarray(t_ns, dtype=np.int64)
    return t0_ns + (t - t0_ns) // period_ns * period_ns


def tick_slots(t_ns: np.ndarray, st: StationSignals, t0_ns: int, period_ns: int) -> np.ndarray:
    """The control slot each of a station's records belongs to.

    The runtime stamps a tick's records with the tick's actual start, which its `loop` record gives as
    slot + lateness (and the state read after the tick's physics with that start plus one period), so a
    record is matched to its tick exactly, even one that started a period or more late. A record that
    matches no start (receive-time stamps, runs without `loop` records) is moved down to its slot."""
    t = np.asarray(t_ns, dtype=np.int64)
    out = on_grid(t, t0_ns, period_ns)
    if "loop" not in st.signals:
        return out
    loop_t, loop_v = st.get("loop")
    starts = loop_t.astype(np.int64) + loop_v[:, 0].astype(np.int64)  # lateness ns, exact in float64
    order = np.argsort(starts, kind="stable")
    starts, slots = starts[order], loop_t.astype(np.int64)[order]
    found = np.zeros(len(t), dtype=bool)
    for shift in (0, period_ns):  # the tick's start, then the end of its physics
        q = t - shift
        i = np.clip(np.searchsorted(starts, q), 0, len(starts) - 1)
        hit = ~found & (starts[i] == q)
        out = np.where(hit, slots[i] + shift, out)
        found |= hit
    return out


def finite_or_none(obj):
    """`obj` with every non-finite float replaced by None, in nested dicts and lists (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite_or_none(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def rmse_x(a: np.ndarray, b: np.ndarray) -> float | None:
    """RMSE of the x axis (the paper's figures), metres, over the ticks where both exist."""
    return _rms(a[:, 0] - b[:, 0])


def rmse_3d(a: np.ndarray, b: np.ndarray) -> float | None:
    """RMS of the Euclidean error over all three axes, metres, over the ticks where both exist."""
    return _rms(np.sqrt(np.sum((a - b) ** 2, axis=1)))


def peak_abs_x(a: np.ndarray, b: np.ndarray) -> float | None:
    """The largest |error| of the x axis, metres, over the same ticks as `rmse_x` (a safety figure: one
    overshoot of the pilot is not averaged away)."""
    return _peak(a[:, 0] - b[:, 0])


def positions(state_flat: np.ndarray) -> np.ndarray:
    """Positions (N, 3) from flattened (N, 9) states [x, ẋ, ẍ] per axis; plain (N, 3) passes through."""
    if state_flat.shape[1] == 9:
        return state_flat.reshape(-1, 3, 3)[:, :, 0]
    return state_flat


def oracle_weights(m: np.ndarray, c: np.ndarray, r: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Best constant co-pilot weight for w·c + (1−w)·m ≈ r in least squares, clipped to [lo, hi]."""
    d = c - m
    den = np.sum(d * d)
    w = np.sum(d * (r - m)) / den if den > 0 else lo
    return np.clip(w, lo, hi)


def oracle_blend(
    t_ns: np.ndarray,
    m: np.ndarray,
    c: np.ndarray,
    r: np.ndarray,
    lo: float,
    hi: float,
    window_s: float | None,
) -> np.ndarray:
    """The blend with oracle weights held over `window_s` windows (None: per step), 1-D signals."""
    if window_s is None:
        d = c - m
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.where(np.abs(d) > 1e-12, (r - m) / d, lo)
        w = np.clip(w, lo, hi)
        return w * c + (1 - w) * m
    out = np.empty_like(m)
    bins = ((t_ns - t_ns[0]) // int(window_s * 1e9)).astype(np.int64)
    for b in np.unique(bins):
        sel = bins == b
        w = oracle_weights(m[sel], c[sel], r[sel], lo, hi)
        out[sel] = w * c[sel] + (1 - w) * m[sel]
    return out


def _rms(e: np.ndarray) -> float | None:
    """Root mean square over the finite entries; None if there are none."""
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e**2))) if len(e) else None


def _peak(e: np.ndarray) -> float | None:
    """The largest |e| over the finite entries (None if there are none)."""
    e = e[np.isfinite(e)]
    return float(np.max(np.abs(e))) if e.size else None


def _pct(x: np.ndarray, q: float) -> float | None:
    return float(np.percentile(x, q)) if len(x) else None


def force_errors(rendered: np.ndarray, measured: np.ndarray) -> dict:
    """RMSE of the normal (z) force and its NRMSE over the measured range."""
    err = rendered[:, 2] - measured[:, 2]
    rmse = float(np.sqrt(np.nanmean(err**2)))
    span = float(np.nanmax(measured[:, 2]) - np.nanmin(measured[:, 2]))
    return {"rmse_n": rmse, "nrmse": rmse / span if span > 0 else None}


def loop_stats(st: StationSignals) -> dict | None:
    if "loop" not in st.signals:
        return None
    t, v = st.get("loop")
    lateness_ns, step_ns, overrun = v[:, 0], v[:, 1], v[:, 2]
    # 4th column (newer runs): the step's CPU time in its thread, i.e. the wall time minus preemption
    step_cpu_ns = v[:, 3] if v.shape[1] > 3 else np.zeros(0)
    period_ns = st.meta.get("control_dt_s", 0.01) * 1e9
    span_ns = float(t[-1] - t[0]) + period_ns if len(t) else 0.0
    if st.meta.get("mode") == "offline":  # simulated time: no lateness or overrun exists to be measured
        return {
            "simulated": True,
            "rate_hz": len(t) / (span_ns * 1e-9) if span_ns > 0 else None,  # the simulated control rate
            "overrun_ratio": None,
            "step_us_p50": _pct(step_ns / 1e3, 50),
            "step_us_p99": _pct(step_ns / 1e3, 99),
            "step_cpu_us_p50": _pct(step_cpu_ns / 1e3, 50),
            "step_cpu_us_p99": _pct(step_cpu_ns / 1e3, 99),
            "start_lateness_us_p99": None,
            "max_consecutive_overruns": None,
            "missed_ticks": None,
        }
    return {
        "rate_hz": len(t) / (span_ns * 1e-9) if span_ns > 0 else None,
        "overrun_ratio": float(np.mean(overrun)) if len(t) else None,
        "step_us_p50": _pct(step_ns / 1e3, 50),
        "step_us_p99": _pct(step_ns / 1e3, 99),
        "step_cpu_us_p50": _pct(step_cpu_ns / 1e3, 50),
        "step_cpu_us_p99": _pct(step_cpu_ns / 1e3, 99),
        "start_lateness_us_p99": _pct(lateness_ns / 1e3, 99),
        "max_consecutive_overruns": longest_run(overrun > 0),
        "missed_ticks": int(st.meta.get("loop", {}).get("missed_ticks", 0)),
        # how the loop thread was scheduled (common.runtime): SCHED_FIFO priority (0: normal), idle QoS held
        "realtime_priority": int(st.meta.get("realtime_priority", 0)),
        "low_latency_idle": bool(st.meta.get("low_latency_idle", False)),
        "realtime_left_after_ticks": st.meta.get("realtime_left_after_ticks"),  # None: kept all run
    }


def longest_run(flags: np.ndarray) -> int:
    """Length of the longest run of consecutive True values."""
    best = run = 0
    for f in flags:
        run = run + 1 if f else 0
        best = max(best, run)
    return best


def _arbitration_baselines(at, sig: dict, ref: np.ndarray, lo: float, hi: float) -> dict:
    """final_vs_ref_x of the fixed, single-source and oracle blends from the same signals, over the ticks
    where both commands exist (a co-pilot that starts late has none before)."""
    arb: dict[str, float | None] = {}
    m_x, r_x = sig["restored"][:, 0], ref[:, 0]
    c_x = sig["copilot"][:, 0] if sig["copilot"] is not None else None
    ok = np.isfinite(m_x) & (np.isfinite(c_x) if c_x is not None else True)
    m_o, r_o = m_x[ok], r_x[ok]
    arb["master_only"] = _rms(m_o - r_o)
    if c_x is not None:
        c_o = c_x[ok]
        if ok.any():
            arb["fixed_half"] = _rms(0.5 * c_o + 0.5 * m_o - r_o)
            arb["copilot_only"] = _rms(c_o - r_o)
            arb["oracle"] = _rms(oracle_blend(at[ok], m_o, c_o, r_o, lo, hi, ORACLE_WINDOW_S) - r_o)
            arb["oracle_per_step"] = _rms(oracle_blend(at[ok], m_o, c_o, r_o, lo, hi, None) - r_o)
    return arb


def compute_metrics(stations: dict[str, StationSignals]) -> dict:
    """The metrics.json contents for one run."""
    for role in ("master", "slave"):
        if role not in stations:
            raise ValueError(f"the run has no {role} signals; stations present: {sorted(stations)}")
    slave, master = stations["slave"], stations["master"]
    s: Scenario = scenario_from_dict(slave.meta["scenario"])
    t0 = int(slave.meta["t0_ns"])
    period_ns = int(round(s.control_dt_s * 1e9))
    ticks = tick_slots(slave.get("final")[0], slave, t0, period_ns)
    if "delayed" not in slave.signals:
        rejected = ", ".join(f"{k}={v}" for k, v in sorted(slave.rejected.items())) or "none"
        raise ValueError(
            "the slave never executed a master command; nothing to measure "
            f"(messages it rejected: {rejected}; `stale` means older than safety.stale_after_s)"
        )
    # the first master command received (consumed from the link, accepted or not; DESIGN.md §7)
    # (records at release times, not in order across inputs: the earliest)
    first_cmd_ns = int(
        slave.get("forward_delay_s" if "forward_delay_s" in slave.signals else "delayed")[0].min()
    )
    at = ticks[ticks >= first_cmd_ns + int(s.warmup_s * 1e9)]
    if len(at) == 0:
        raise ValueError("no slave ticks after the warm-up; the run is too short")

    # a free task (no target): nothing to compare with
    ref = task_path(s).position_m((at - t0) * 1e-9) if s.task.has_target else None

    def sampled(st: StationSignals | None, name: str) -> np.ndarray | None:
        if st is None or name not in st.signals:
            return None
        t, v = st.get(name)
        return zoh(tick_slots(t, st, t0, period_ns), v, at)

    delayed_state = sampled(slave, "delayed")
    age_s = sampled(slave, "delayed_age_s")[:, 0]
    sig = {
        "master_fused": positions(sampled(master, "master_fused")),
        "delayed": positions(delayed_state),
        "restored": positions(sampled(slave, "restored")),
        "final": positions(sampled(slave, "final")),
        "ee": sampled(slave, "ee"),
    }
    copilot_pos = sampled(slave, "copilot_received")
    sig["copilot"] = positions(copilot_pos) if copilot_pos is not None else None

    pairs: dict[str, tuple[np.ndarray | None, np.ndarray | None]] = {}
    for k in range(1, len(s.masters) + 1):
        pairs[f"master_{k}_vs_ref"] = (sampled(master, f"master_{k}"), ref)
    pairs |= {
        "master_fused_vs_ref": (sig["master_fused"], ref),
        "copilot_vs_ref": (sig["copilot"], ref),
        "delayed_vs_master_fused": (sig["delayed"], sig["master_fused"]),
        "restored_vs_master_fused": (sig["restored"], sig["master_fused"]),
        "final_vs_ref": (sig["final"], ref),
        "slave_ee_vs_final": (sig["ee"], sig["final"]),
    }
    rx = {k: (rmse_x(a, b) if a is not None and b is not None else None) for k, (a, b) in pairs.items()}
    px = {k: (peak_abs_x(a, b) if a is not None and b is not None else None) for k, (a, b) in pairs.items()}
    r3 = {k: (rmse_3d(a, b) if a is not None and b is not None else None) for k, (a, b) in pairs.items()}

    # --- baselines from the same signals
    lo, hi = s.arbitration.weight_bounds
    arb: dict[str, float | None] = dict.fromkeys(
        ("fixed_half", "master_only", "copilot_only", "oracle", "oracle_per_step")
    )
    if ref is not None:
        arb |= _arbitration_baselines(at, sig, ref, lo, hi)
    X_d = delayed_state.reshape(-1, 3, 3)
    fused_x = sig["master_fused"][:, 0]

    def restore_err(X: np.ndarray) -> float | None:
        return _rms(X[:, 0, 0] - fused_x)

    def restore_peak(X: np.ndarray) -> float | None:
        return _peak(X[:, 0, 0] - fused_x)

    X_lin, X_quad = extrapolate(X_d, age_s, order=1), extrapolate(X_d, age_s, order=2)
    restoration = {
        "none": restore_err(X_d),
        "linear_extrapolation": restore_err(X_lin),
        "quadratic_extrapolation": restore_err(X_quad),
    }
    restoration_peak = {
        "none": restore_peak(X_d),
        "linear_extrapolation": restore_peak(X_lin),
        "quadratic_extrapolation": restore_peak(X_quad),
    }

    measured = sampled(slave, "force_measured")

    def force_vs_measured(master_force: np.ndarray | None) -> dict:
        """A force at the master against the slave's measured one, at the ticks where both exist (none:
        e.g. no slave state ever reached the master)."""
        if master_force is None or measured is None:
            return {"rmse_n": None, "nrmse": None}
        ok = ~np.isnan(measured[:, 2]) & ~np.isnan(master_force[:, 2])
        return force_errors(master_force[ok], measured[ok]) if ok.any() else {"rmse_n": None, "nrmse": None}

    direct = force_vs_measured(sampled(master, "force_received"))
    force = {"source": master.meta.get("force_source", "direct_reflection")}
    force |= force_vs_measured(sampled(master, "force_rendered"))

    w_x = sampled(slave, "weight")[:, 0]

    def delays(st: StationSignals, name: str) -> tuple[float | None, float | None]:
        if name not in st.signals:
            return None, None
        d = st.get(name)[1][:, 0]
        return _pct(d, 50), _pct(d, 99)

    # how much of the run each master operator was in the fusion (its enable held; a live pilot's own)
    engagement = {}
    if "engaged" in master.signals:
        engaged = master.get("engaged")[1]
        engagement = {f"master_{k + 1}": float(engaged[:, k].mean()) for k in range(engaged.shape[1])}

    fwd50, fwd99 = delays(slave, "forward_delay_s")
    bwd50, bwd99 = delays(master, "backward_delay_s")
    rejected: dict[str, int] = {}
    for st in stations.values():
        for reason, n in st.rejected.items():
            rejected[reason] = rejected.get(reason, 0) + int(n)

    return finite_or_none(
        {
            "scenario": s.name,
            "mode": slave.meta.get("mode", "unknown"),
            "duration_s": s.duration_s,
            "steps": int(len(ticks)),
            "provenance": {
                "git_sha": slave.meta.get("git_sha", "unknown"),
                "packages": slave.meta.get("packages", {}),
                "scenario": slave.meta["scenario"],
                "kalman_preset": s.kalman.preset,
                "restoration": s.restoration.mode,
                "arbitration": s.arbitration.mode,
                "models": {**master.meta.get("models", {}), **slave.meta.get("models", {})},
                "run_id": slave.meta.get("run_id"),
                "evaluated_ticks": int(len(at)),
            },
            "delay": {
                "configured_forward_s": s.link.forward_delay_s,
                "measured_forward_s_p50": fwd50,
                "measured_forward_s_p99": fwd99,
                "configured_backward_s": s.link.backward_delay_s,
                "measured_backward_s_p50": bwd50,
                "measured_backward_s_p99": bwd99,
            },
            "rmse_x": rx,
            "rmse_3d": r3,
            "peak_abs_x": px,
            "baselines": {
                "final_vs_ref_x": arb,
                "restored_vs_master_fused_x": restoration,
                "restored_vs_master_fused_peak_x": restoration_peak,
                "force_direct_reflection": direct,
            },
            "force": force,
            "weights": {
                "mean": float(np.nanmean(w_x)),
                "min": float(np.nanmin(w_x)),
                "max": float(np.nanmax(w_x)),
            },
            "loop": {name: loop_stats(st) for name, st in stations.items()},
            "engagement": engagement,
            "has_target": bool(s.task.has_target),
            "rejected": rejected,
        }
    )
