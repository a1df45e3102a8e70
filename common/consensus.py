"""Target-free arbitration from what every pilot says: `consensus` (DESIGN.md §3). Pure code.

The slave never knows the task target in a real deployment, so this mode weighs its sources by what it can
observe: each engaged master operator k's own command z_k (MasterCommand.operators_m, v4) and the co-pilot's
filtered position x_cpf. Nothing older than MAX_HISTORY_S is ever read, and no task key at all.

1. Consistency with its own recent motion. A pilot drawing a smooth task moves smoothly; a subjective error
   is an extra excursion, which shows as a larger second difference Δ²p(t) = p(t) − 2 p(t − h) + p(t − 2h),
   h = `span_s`: the deviation from the pilot's own constant-velocity extrapolation, taken at the samples'
   own times (a master operator's as the master sampled it; lost or late messages leave gaps). On the
   paper's 0.1 m / 10 s circle |Δ²| ≤ 1.6 mm at h = 0.2 s; a 5 cm / 2 s excursion reaches 10 mm. The
   roughness E_s is the peak of (Δ²p)² over the last `window_s`, the prior weight π_s = (E_s + floor²)^−p.
2. Agreement, at the master's sample time, where every source is measured rather than predicted: z_k
   against the co-pilot's own position at that time. The weights are a robust (Cauchy) mean by iteratively
   reweighted least squares seeded with the prior-weighted mean:

       r̂ ← Σ w_s p_s / Σ w_s,   w_s = π_s / (1 + ((p_s − r̂) / scale)²)

   A source that disagrees with the others by several `scale` loses its weight; when the majority is the
   one that errs (two masters making the same mistake), the smoother source seeds r̂ and keeps it.

From the normalised weights: the co-pilot's weight W_m (Eq. 13), mapped into `weight_bounds`, where a master
with an untrusted operator yields to a trusted co-pilot (its restoration extrapolates the fusion, the
error included); and a re-weighting v_k of the operators inside X_mf, the command being X_mf shifted by
Σ_k (v_k − 1/n) z_k (`master_offset_m`, zero while the n operators are trusted alike), so an operator who
errs alone is outvoted even though the master station fused it. Both go through rate limiters.

With two sources (one master operator and the co-pilot) agreement cannot say which of two smooth commands
errs, and only the roughness prior decides. A pilot who holds an error for longer than the roughness
window, together with another pilot holding nearly the same position, outvotes a correct third.
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass

import numpy as np

from common.ddpg import weight_from_action

MAX_HISTORY_S = 2.0  # no input older than this is ever read (a task's period must not leak its path)


@dataclass(frozen=True)
class ConsensusSettings:
    """Constants of the `consensus` arbitration (chosen on the tuning sets of teleop/arbitration_eval.py)."""

    span_s: float = 0.2  # h of the second difference Δ²p
    window_s: float = 1.2  # roughness: the peak of (Δ²p)² over this long
    floor_m: float = 0.004  # |Δ²p| of a smooth task: keeps π defined and alike between smooth sources
    scale_m: float = 0.005  # agreement scale of the Cauchy weights
    iterations: int = 3
    power: float = 1.0  # π_s = (E_s + floor²)^−power

    @property
    def history_s(self) -> float:
        """The longest look back of any input: the second difference's 2h plus the roughness window."""
        return 2.0 * self.span_s + self.window_s


class _Roughness:
    """E_s of one source: the largest (Δ²p)² per axis over the last `window_s`, from its own samples.

    Samples are keyed by their sample time (a master operator's as the master sampled it, not as the slave
    predicts it now: the roughness is the pilot's own, free of the link and the restoration); a repeated
    sample time adds nothing. Δ² at each new sample t uses the newest samples at or before t − h and t − 2h.
    The window's peak, not its mean: an excursion is rough while it departs and returns, and a pilot who
    holds still far off the path between the two must stay suspect (sliding maxima, monotonic deques).
    """

    def __init__(self, span_s: float, window_s: float) -> None:
        self.span_s = span_s
        self.window_s = window_s
        self.t: list[float] = []
        self.pos: list[list[float]] = []
        self.peaks: list[deque[tuple[float, float]]] = [deque(), deque(), deque()]
        self.E: list[float] | None = None

    def push(self, t_s: float, p: list[float]) -> list[float] | None:
        """Add a sample; the current E per axis, or None until the first Δ² exists."""
        if self.t and t_s <= self.t[-1]:
            return self.E
        self.t.append(t_s)
        self.pos.append(p)
        t2 = t_s - 2.0 * self.span_s + 1e-9  # (1 ns of slack for float sample times)
        drop = bisect.bisect_right(self.t, t2) - 1  # keep one sample at or before t − 2h, none older
        if drop > 0:
            del self.t[:drop], self.pos[:drop]
        if self.t[0] > t2:  # not yet 2h of samples
            return self.E
        i = bisect.bisect_right(self.t, t_s - self.span_s + 1e-9) - 1
        b, c = self.pos[i], self.pos[0]
        # the deviation from the constant-velocity extrapolation through the samples at t_b and t_c, at their
        # own times (lost or late messages leave gaps; on a regular grid it is p − 2 p_b + p_c)
        t_b, t_c = self.t[i], self.t[0]
        k = (t_s - t_b) / (t_b - t_c) if t_b > t_c else 1.0
        self.E = []
        for q, x, y, z in zip(self.peaks, p, b, c, strict=True):
            d2 = (x - y - k * (y - z)) ** 2  # (Δ²p)² on this axis
            while q and q[-1][1] <= d2:
                q.pop()
            q.append((t_s, d2))
            while q[0][0] <= t_s - self.window_s:
                q.popleft()
            self.E.append(q[0][1])
        return self.E


def robust_weights(P: list[float], prior: list[float], scale_m: float, iterations: int) -> list[float]:
    """Cauchy IRLS weights of the sources' positions P on one axis with prior weights, normalised.

    Per axis in Python floats: at three sources numpy's per-call cost was most of the slave tick's share.
    """
    w = prior
    r = sum(wi * p for wi, p in zip(w, P, strict=True)) / sum(w)  # seed: the prior-weighted mean
    for _ in range(iterations):
        w = [pi / (1.0 + ((p - r) / scale_m) ** 2) for pi, p in zip(prior, P, strict=True)]
        r = sum(wi * p for wi, p in zip(w, P, strict=True)) / sum(w)
    total = sum(w)
    return [wi / total for wi in w]


class ConsensusArbitration:
    """`consensus`: weights from the sources' own smoothness and their agreement; never reads X_ref."""

    name = "consensus"

    def __init__(
        self,
        weight_bounds: tuple[float, float],
        initial_copilot_weight: float,
        max_weight_rate_per_s: float,
        settings: ConsensusSettings = ConsensusSettings(),
    ) -> None:
        weight_from_action(0.0, weight_bounds)  # validates the bounds
        s = settings
        if min(s.span_s, s.window_s, s.floor_m, s.scale_m) <= 0 or s.iterations < 1:
            raise ValueError(f"consensus settings must be positive: {s}")
        self.settings = s
        self.weight_bounds = weight_bounds
        self.max_weight_rate_per_s = max_weight_rate_per_s
        self._rough: dict[str, _Roughness] = {}
        self._W_c: np.ndarray = np.full(3, initial_copilot_weight)  # applied (rate-limited), per axis
        self._cp_t: deque[float] = deque()  # the co-pilot's sample times and positions, ≤ MAX_HISTORY_S
        self._cp_x: deque[list[float]] = deque()
        self._v: dict[str, list[float]] = {}  # applied master-side operator shares, per axis
        self.master_offset_m = np.zeros(3)  # added to X_mf's position before Eq. 13
        self.source_names: list[str] = []
        self.source_weights = np.zeros((0, 3))  # target weights of this tick (S, 3), rows as source_names

    def _roughness(self, name: str, t_s: float, p: list[float]) -> list[float] | None:
        r = self._rough.get(name)
        if r is None:
            r = self._rough[name] = _Roughness(self.settings.span_s, self.settings.window_s)
        return r.push(t_s, p)

    def weights(self, inp) -> np.ndarray:
        """W_m's diagonal; sets `master_offset_m` (the operators' re-weighting inside X_mf) as a side result.

        Per axis in Python floats (three sources, three axes: numpy's per-call cost would dominate)."""
        s = self.settings
        x_mf = inp.X_mf[:, 0].tolist()
        cop = inp.X_cpf[:, 0].tolist()
        x_mc = inp.X_d[:, 0].tolist() if inp.X_d is not None else x_mf
        ops: dict[str, list[float]] = {}  # each master operator's own sample z_k
        if inp.operators_m is not None and inp.X_d is not None:
            ops = {f"master/{k}": list(z) for k, z in inp.operators_m}
        fused_only = not ops
        if fused_only:  # a master that does not send its operators: its fusion is one source
            ops = {"master": x_mc}
        names = [*ops, "copilot"]
        # the co-pilot's own recent positions, to compare with the masters' at their sample time
        self._cp_t.append(inp.copilot_sample_s)
        self._cp_x.append(cop)
        while self._cp_t[0] < inp.copilot_sample_s - MAX_HISTORY_S:
            self._cp_t.popleft()
            self._cp_x.popleft()
        if fused_only:  # nothing to compare at the master's sample time: the restored fusion, now
            P = [x_mf, cop]
        else:  # at the master's sample time, where every source is measured, not predicted
            i = max(bisect.bisect_right(self._cp_t, inp.master_sample_s) - 1, 0)
            P = [*ops.values(), self._cp_x[i]]
        floor2 = s.floor_m**2
        E = []
        for name in names:
            sample = (inp.copilot_sample_s, cop) if name == "copilot" else (inp.master_sample_s, ops[name])
            e = self._roughness(name, *sample)
            E.append([floor2] * 3 if e is None else e)
        for gone in set(self._rough) - set(names):  # a released operator starts afresh when it returns
            del self._rough[gone]
            self._v.pop(gone, None)
        n_ops = len(ops)
        m = self.max_weight_rate_per_s * inp.dt_s
        lo, hi = self.weight_bounds
        W = []  # per axis: the source weights (S,)
        for ax in range(3):
            prior = [(e[ax] + floor2) ** -s.power for e in E]
            W.append(robust_weights([p[ax] for p in P], prior, s.scale_m, s.iterations))
        self.source_names = names
        self.source_weights = np.array(W).T  # (S, 3)
        W_c = self._W_c.tolist()
        v = {name: self._v.get(name, [1.0 / n_ops] * 3) for name in ops}
        for ax, w in enumerate(W):
            top = max(w)
            T_c, T_k = w[-1] / top, [wk / top for wk in w[:-1]]  # trust relative to the most trusted
            total_k = max(sum(w[:-1]), 1e-12)
            share = [wk / total_k for wk in w[:-1]]  # the operators' shares among themselves
            # The master's restoration extrapolates its fusion, errors included, so a master with any
            # untrusted operator is only as good as that operator while the co-pilot is trusted; with the
            # co-pilot untrusted, the re-weighted master is the best there is.
            T_m = sum(a * b for a, b in zip(share, T_k, strict=True)) * (1.0 - T_c * (1.0 - min(T_k)))
            target = lo + (hi - lo) * T_c / max(T_c + T_m, 1e-12)
            W_c[ax] += min(max(target - W_c[ax], -m), m)  # rate limiter
            for name, sh in zip(ops, share, strict=True):
                old = v[name][ax]
                v[name] = list(v[name])
                v[name][ax] = min(max(old + min(max(sh - old, -m), m), 0.0), 1.0)
            total = max(sum(v[name][ax] for name in ops), 1e-12)
            for name in ops:
                v[name][ax] /= total
        self._v = v
        self._W_c = np.array(W_c)
        # Σ_k (v_k − 1/n) z_k: zero while the operators are trusted alike, so X_mf is then used as fused
        self.master_offset_m = np.array(
            [sum((v[name][ax] - 1.0 / n_ops) * ops[name][ax] for name in ops) for ax in range(3)]
        )
        return self._W_c.copy()
