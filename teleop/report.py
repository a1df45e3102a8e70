"""`teleop report`: run the learning experiments offline over several seeds and write docs/results.md.

Every number in the generated section comes from runs this command makes (offline, deterministic per seed)
or from `models/ddpg_training.json` (written by `teleop train`). Sections sit between
`<!-- BEGIN learning -->` / `<!-- END learning -->`; the rest of docs/results.md is left as it is.

Runs per seed: dual-pilot and triple-pilot with the shipped learned arbitration (`ddpg`, which observes the
closed-form weight computed from the known target) and with the target-free `consensus` and
`unknown_target`; triple-pilot with the paper's restoration `ddpg` (trained for 0.5 s), `ddpg_age` and
`history_lstsq` beside the shipped `scored_blend`; the restoration section (teleop/restoration_eval.py)
covers held-out and recorded human motion. The restoration-vs-delay curve sweeps the forward delay; the
generalisation table runs the triple-pilot setting with tasks, links and error schedules the agents were
not tuned on.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common.provenance import REPO_ROOT
from common.scenario import Scenario, load_scenario, scenario_from_dict

log = logging.getLogger(__name__)

SECTION = "learning"
PAPER = {  # DESIGN.md §8
    "dual": {"master": 0.057569, "copilot": 0.058192, "final": 0.022571},
    "triple": {"master_fused": 0.04747, "final": 0.0051387},
}
DELAYS_S = (0.0, 0.1, 0.25, 0.5, 0.75, 1.0)
NO_ERRORS = "no operator errors (tremor and filters only)"
RATE_DEV_SEED0 = 100  # the rate-limiter sweep's seeds: apart from the reported ones


def _stale(worst_age_s: float) -> float:
    """`safety.stale_after_s` for a run whose commands may be `worst_age_s` old: the shipped 1 s unless the
    link makes commands older (a 1 s delay would otherwise leave every command stale, nothing to measure)."""
    return max(1.0, worst_age_s + 0.25)


def variant(s: Scenario, **changes) -> Scenario:
    """A copy of `s` with dotted keys replaced, e.g. variant(s, **{"link.forward_delay_s": 0.2})."""
    d = s.to_dict()
    for key, value in changes.items():
        node = d
        *path, last = key.split(".")
        for p in path:
            node = node[p]
        node[last] = value
    return scenario_from_dict(d, name=s.name)


def replicate(s: Scenario, seed: int) -> Scenario:
    """Seed 0: the scenario as written. Seed k > 0: new operator and link seeds, and every scheduled error
    shifted by up to ±0.5 s and scaled by 0.8–1.2 (drawn from `seed`), so seeds vary more than the tremor."""
    if seed == 0:
        return variant(s, seed=0)
    rng = np.random.default_rng(seed)
    d = s.to_dict()
    d["seed"] = seed
    for op in (*d["masters"], d["copilot"]):
        op["seed"] = None
        for e in op["errors"]:
            e["start_s"] = max(0.0, e["start_s"] + float(rng.uniform(-0.5, 0.5)))
            e["amplitude_m"] = e["amplitude_m"] * float(rng.uniform(0.8, 1.2))
    d["link"]["seed"] = None
    return scenario_from_dict(d, name=s.name)


def run(s: Scenario, out: Path, plots: bool = False) -> dict:
    """One offline run into `out`; its metrics."""
    from teleop.cli import write_metrics
    from teleop.offline import run_offline

    run_offline(s, out, rerun=False)
    m = write_metrics(out)
    if plots:
        from teleop.plots import plot_run

        plot_run(out)
    return m


def failover_share(run_dir: Path) -> tuple[int, float, float]:
    """Measured ticks where the slave's safety fail-over, not the arbitration, chose the command (authority
    other than blend), the share of final_vs_ref's squared x error on them, and the x RMSE on the others."""
    from common.assembly import task_path
    from common.metrics import zoh
    from common.signals import read_signals

    slave = read_signals(run_dir)["slave"]
    s = scenario_from_dict(slave.meta["scenario"])
    ticks, final = slave.get("final")
    at = ticks[ticks >= int(slave.get("delayed")[0][0]) + int(s.warmup_s * 1e9)]
    ref = task_path(s).position_m((at - int(slave.meta["t0_ns"])) * 1e-9)[:, 0]
    x = zoh(ticks, final, at).reshape(len(at), 3, -1)[:, 0, 0]
    t_a, auth = slave.get("authority")
    other = zoh(t_a, auth, at)[:, 0] != 0  # 0: Authority.BLEND (slave_station.safety_layer)
    e2 = (x - ref) ** 2
    blended = float(np.sqrt(np.mean(e2[~other]))) if (~other).any() else float("nan")
    return int(other.sum()), float(e2[other].sum() / e2.sum()) if e2.sum() > 0 else 0.0, blended


def ms(values: list[float | None]) -> str:
    """mean ± std in millimetres over seeds."""
    v = np.array([x for x in values if x is not None], dtype=np.float64) * 1e3
    if v.size == 0:
        return "n/a"
    return f"{v.mean():.2f} ± {v.std():.2f}"


def mean(values) -> float:
    return float(np.mean([v for v in values if v is not None]))


def update_section(path: Path, name: str, body: str) -> None:
    """Replace (or append) the text between `<!-- BEGIN name -->` and `<!-- END name -->`."""
    begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
    text = (
        path.read_text() if path.is_file() else "# Results\n\nGenerated by commands; do not edit by hand.\n"
    )
    block = f"{begin}\n{body.rstrip()}\n{end}"
    if begin in text and end in text:
        i, j = text.index(begin), text.index(end) + len(end)
        text = text[:i] + block + text[j:]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.write_text(text)


def bench_inference(n: int = 20_000) -> dict:
    """µs per tick of the learned strategies (restoration + arbitration, three axes), p50/p99."""
    from common.control import ArbitrationInput
    from slave_station.config import SlaveConfig, make_arbitration, make_restoration
    from teleop.bench import prime_restoration

    cfg = SlaveConfig()
    rest, arb = make_restoration(cfg), make_arbitration(cfg)
    cons = make_arbitration(SlaveConfig(arbitration="consensus"))
    hist = make_restoration(SlaveConfig(restoration="history_lstsq"))
    rng = np.random.default_rng(0)
    t = 0.01 * np.arange(256)  # 2.56 s of a 0.1 m circle at 100 Hz: a full, plausible history
    w = 2 * np.pi / 10.0
    path = np.zeros((256, 3, 3))
    path[:, 0] = np.stack(
        [0.55 + 0.1 * np.cos(w * t), -0.1 * w * np.sin(w * t), -0.1 * w**2 * np.cos(w * t)], 1
    )
    path[:, 1] = np.stack([0.1 * np.sin(w * t), 0.1 * w * np.cos(w * t), -0.1 * w**2 * np.sin(w * t)], 1)
    path[:, 2, 0] = 0.2
    prime_restoration(hist, path, 0.01)
    X = path[-1] + rng.normal(scale=1e-4, size=(256, 3, 3))  # states near the newest: the predictor's path
    hist.restore(X[0], 0.51)
    if not hist.using_history:
        raise RuntimeError("bench_inference: the history restoration fell back; the timing would be wrong")
    ref = np.zeros(3)
    out = {}
    gc.collect()
    gc.freeze()  # as the station loop does (common/runtime.py)
    for name, fn in (
        ("restoration_" + rest.name, lambda k: rest.restore(X[k % 256], 0.51)),
        ("restoration_" + hist.name, lambda k: hist.restore(X[k % 256], 0.51)),
        (
            "arbitration_" + arb.name,
            lambda k: arb.weights(ArbitrationInput(X[k % 256], X[-k % 256], ref, 0.01)),
        ),
        (  # two master operators beside the fusion, sample times 0.5 s apart (tick k at k·10 ms)
            "arbitration_" + cons.name,
            lambda k: cons.weights(
                ArbitrationInput(
                    X[k % 256],
                    X[-k % 256],
                    None,
                    0.01,
                    X[(k + 1) % 256],
                    [(1, X[k % 256][:, 0].tolist()), (2, X[(k + 7) % 256][:, 0].tolist())],
                    0.01 * k - 0.5,
                    0.01 * k,
                )
            ),
        ),
        (
            f"one tick: {hist.name} + {arb.name} (as the scenarios ship)",
            lambda k: arb.weights(ArbitrationInput(hist.restore(X[k % 256], 0.51), X[-k % 256], ref, 0.01)),
        ),
    ):
        t = np.empty(n)
        for k in range(n):
            c0 = time.perf_counter_ns()
            fn(k)
            t[k] = time.perf_counter_ns() - c0
        out[name] = {"us_p50": float(np.percentile(t, 50) / 1e3), "us_p99": float(np.percentile(t, 99) / 1e3)}
    gc.unfreeze()
    return out


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _verdict(ok: bool) -> str:
    return "met" if ok else "**missed**"


def generate(
    out: Path,
    seeds: list[int],
    docs: Path,
    duration_s: float | None = None,
    curve_seeds: int = 2,
    delays: tuple[float, ...] = DELAYS_S,
    general_seeds: int = 3,
) -> str:
    """Run everything, write figures into `docs`, return the markdown section."""
    t_start = time.perf_counter()
    scen = REPO_ROOT / "scenarios"
    dual0, triple0 = load_scenario(scen / "dual_pilot.toml"), load_scenario(scen / "triple_pilot.toml")
    rest0 = triple0.restoration.mode  # the triple-pilot scenario's restoration
    if duration_s is not None:
        dual0 = variant(dual0, duration_s=duration_s)
        triple0 = variant(triple0, duration_s=duration_s)
    runs: dict[str, list[dict]] = {}

    def collect(key: str, s: Scenario, seed: int, plots: bool = False) -> dict:
        m = run(replicate(s, seed), out / key / f"seed{seed}", plots=plots)
        runs.setdefault(key, []).append(m)
        return m

    for seed in seeds:
        first = seed == seeds[0]
        collect("dual_ddpg", variant(dual0, **{"arbitration.mode": "ddpg"}), seed, plots=first)
        collect("dual_unknown", variant(dual0, **{"arbitration.mode": "unknown_target"}), seed)
        collect("dual_consensus", variant(dual0, **{"arbitration.mode": "consensus"}), seed)
        collect("triple_ddpg", variant(triple0, **{"arbitration.mode": "ddpg"}), seed, plots=first)
        collect("triple_unknown", variant(triple0, **{"arbitration.mode": "unknown_target"}), seed)
        collect("triple_consensus", variant(triple0, **{"arbitration.mode": "consensus"}), seed)
        collect("triple_rest_ddpg", variant(triple0, **{"restoration.mode": "ddpg"}), seed)
        collect("triple_rest_age", variant(triple0, **{"restoration.mode": "ddpg_age"}), seed)
        collect("triple_rest_hist", variant(triple0, **{"restoration.mode": "history_lstsq"}), seed)

    def rx(key: str, name: str) -> list[float | None]:
        return [m["rmse_x"][name] for m in runs[key]]

    def bl(key: str, group: str, name: str) -> list[float | None]:
        return [m["baselines"][group][name] for m in runs[key]]

    n = len(seeds)
    md = [
        f"Generated by `teleop report` ({n} seeds: {', '.join(map(str, seeds))}; offline runs, "
        f"{dual0.duration_s:.0f} s each). RMSE of the x axis in mm, mean ± std over seeds. "
        "Baselines come from the same runs' signals (DESIGN.md §7). Seed 0 is each scenario file as written; "
        "seed k > 0 also draws new tremor and shifts every scheduled error by up to ±0.5 s and scales it by "
        "0.8–1.2 (`teleop.report.replicate`).",
        "",
    ]
    # ---- dual pilot
    d_master, d_cop = rx("dual_ddpg", "master_fused_vs_ref"), rx("dual_ddpg", "copilot_vs_ref")
    d_final, d_unk = rx("dual_ddpg", "final_vs_ref"), rx("dual_unknown", "final_vs_ref")
    d_ratio = [f / min(a, b) for f, a, b in zip(d_final, d_master, d_cop, strict=True)]
    d_ratio_u = [f / min(a, b) for f, a, b in zip(d_unk, d_master, d_cop, strict=True)]
    rows = [
        ["master X_mc vs ref", ms(d_master), f"{PAPER['dual']['master'] * 1e3:.2f}"],
        ["co-pilot X_cpf vs ref", ms(d_cop), f"{PAPER['dual']['copilot'] * 1e3:.2f}"],
        [
            "final X_sc vs ref, **ddpg** (DDPG2: observes the closed-form weight from the known target)",
            ms(d_final),
            f"{PAPER['dual']['final'] * 1e3:.2f}",
        ],
        [
            "final X_sc vs ref, consensus (never reads the target)",
            ms(rx("dual_consensus", "final_vs_ref")),
            "",
        ],
        ["final X_sc vs ref, unknown_target (never reads the target)", ms(d_unk), ""],
    ] + [
        [f"baseline {b}", ms(bl("dual_ddpg", "final_vs_ref_x", b)), ""]
        for b in ("fixed_half", "master_only", "copilot_only", "oracle", "oracle_per_step")
    ]
    rows.append(
        [
            "ratio final / min(master, co-pilot): ddpg, unknown_target",
            f"{np.mean(d_ratio):.3f}, {np.mean(d_ratio_u):.3f}",
            f"{PAPER['dual']['final'] / PAPER['dual']['master']:.3f}",
        ]
    )
    md += ["### Dual pilot (§III-A, LAN)", "", _table(["quantity", "ours (mm)", "paper (mm)"], rows), ""]
    md += ["![dual-pilot profile](figures/dual_pilot_profile_arbitration.png)", ""]
    md += ["![dual-pilot weight](figures/dual_pilot_weight.png)", ""]

    # ---- triple pilot
    t_mf, t_final = rx("triple_ddpg", "master_fused_vs_ref"), rx("triple_ddpg", "final_vs_ref")
    t_unk = rx("triple_unknown", "final_vs_ref")
    t_final_age, t_final_pd = rx("triple_rest_age", "final_vs_ref"), rx("triple_rest_ddpg", "final_vs_ref")
    t_ratio = [f / m for f, m in zip(t_final, t_mf, strict=True)]
    t_ratio_age = [f / m for f, m in zip(t_final_age, t_mf, strict=True)]
    t_ratio_pd = [f / m for f, m in zip(t_final_pd, t_mf, strict=True)]
    oracle = bl("triple_ddpg", "final_vs_ref_x", "oracle")
    half = bl("triple_ddpg", "final_vs_ref_x", "fixed_half")
    rows = [
        ["master fused X_mc vs ref", ms(t_mf), f"{PAPER['triple']['master_fused'] * 1e3:.2f}"],
        [
            f"final X_sc vs ref, **{rest0} + ddpg** (as shipped; DDPG2 observes the closed-form weight "
            "from the known target)",
            ms(t_final),
            f"{PAPER['triple']['final'] * 1e3:.2f}",
        ],
        [
            f"final X_sc vs ref, {rest0} + consensus (never reads the target)",
            ms(rx("triple_consensus", "final_vs_ref")),
            "",
        ],
        [f"final X_sc vs ref, {rest0} + unknown_target (never reads the target)", ms(t_unk), ""],
        ["final X_sc vs ref, ddpg_age + ddpg", ms(t_final_age), ""],
        ["final X_sc vs ref, ddpg (paper DDPG1) + ddpg", ms(rx("triple_rest_ddpg", "final_vs_ref")), ""],
    ] + [
        [f"baseline {b}", ms(bl("triple_ddpg", "final_vs_ref_x", b)), ""]
        for b in ("fixed_half", "master_only", "copilot_only", "oracle", "oracle_per_step")
    ]
    rows.append(
        [
            f"ratio final / master fused: {rest0}, ddpg_age, ddpg (restoration; DDPG2 arbitration)",
            f"{np.mean(t_ratio):.3f}, {np.mean(t_ratio_age):.3f}, {np.mean(t_ratio_pd):.3f}",
            f"{PAPER['triple']['final'] / PAPER['triple']['master_fused']:.3f}",
        ]
    )
    md += [
        "### Triple pilot (§III-B, 0.5 s each way)",
        "",
        _table(["quantity", "ours (mm)", "paper (mm)"], rows),
    ]
    md += ["", "![triple-pilot profile](figures/triple_pilot_profile_arbitration.png)", ""]
    md += ["![triple-pilot restoration](figures/triple_pilot_profile_restoration.png)", ""]
    md += ["![triple-pilot weight](figures/triple_pilot_weight.png)", ""]

    # ---- restoration at 0.5 s
    r_ship = rx("triple_ddpg", "restored_vs_master_fused")
    r_age = rx("triple_rest_age", "restored_vs_master_fused")
    r_ddpg = rx("triple_rest_ddpg", "restored_vs_master_fused")
    r_hist = rx("triple_rest_hist", "restored_vs_master_fused")
    r_none = bl("triple_ddpg", "restored_vs_master_fused_x", "none")
    r_lin = bl("triple_ddpg", "restored_vs_master_fused_x", "linear_extrapolation")
    r_quad = bl("triple_ddpg", "restored_vs_master_fused_x", "quadratic_extrapolation")
    rows = [
        [f"{rest0} (scenario as shipped)", ms(r_ship), f"{mean(r_ship) / mean(r_none):.2f}"],
        [
            "history_lstsq (least squares over the received history)",
            ms(r_hist),
            f"{mean(r_hist) / mean(r_none):.2f}",
        ],
        ["ddpg_age (DDPG1 with the message age)", ms(r_age), f"{mean(r_age) / mean(r_none):.2f}"],
        ["ddpg (paper DDPG1, trained for 0.5 s)", ms(r_ddpg), f"{mean(r_ddpg) / mean(r_none):.2f}"],
        ["none (X_d as received)", ms(r_none), "1.00"],
        ["linear_extrapolation", ms(r_lin), f"{mean(r_lin) / mean(r_none):.2f}"],
        ["quadratic_extrapolation", ms(r_quad), f"{mean(r_quad) / mean(r_none):.2f}"],
    ]
    md += [
        "### Restoration at 0.5 s (triple pilot): restored X_mf vs master fused X_mc",
        "",
        _table(["strategy", "RMSE (mm)", "÷ none"], rows),
        "",
    ]

    # ---- the weight's rate limiter, on development seeds (not the reported ones): how 5 /s was chosen
    rates = (1.0, 2.0, 5.0, 10.0, 20.0)
    dev_seeds = [RATE_DEV_SEED0 + k for k in range(curve_seeds)]
    rate_modes = (rest0, "ddpg_age") if rest0 != "ddpg_age" else (rest0,)
    rows = []
    for rate in rates:
        row = [f"{rate:g}" + (" (shipped)" if rate == triple0.arbitration.max_weight_rate_per_s else "")]
        for mode in rate_modes:
            fin, orc = [], []
            for seed in dev_seeds:
                changes = {"arbitration.max_weight_rate_per_s": rate, "restoration.mode": mode}
                run_dir = out / "rate" / f"{mode}_{rate:g}_{seed}"
                m = run(variant(replicate(triple0, seed), **changes), run_dir)
                fin.append(m["rmse_x"]["final_vs_ref"])
                orc.append(m["baselines"]["final_vs_ref_x"]["oracle"])
            row += [ms(fin), f"{mean(fin) / mean(orc):.2f}"]
        rows.append(row)
    md += [
        f"### The weight's rate limiter (triple pilot, DDPG2; development seeds {dev_seeds}; mm)",
        "",
        "The slave moves the applied co-pilot weight towards the agent's choice at most this fast "
        "(`[arbitration] max_weight_rate_per_s`, a safety shell outside the agent's loop). The shipped 5 /s "
        "was chosen from this sweep (it was 2 /s), which runs on development seeds, not on the reported "
        "ones: at 2 /s the limiter, not DDPG2, bounded the blend once the restored master was good.",
        "",
        _table(["rate (1/s)", *[h for mode in rate_modes for h in (f"final, {mode}", "÷ oracle")]], rows),
        "",
    ]

    # ---- targets
    learned = {"ddpg_age": mean(r_age), "ddpg": mean(r_ddpg)}
    best_ddpg_name = min(learned, key=learned.get)
    best_ddpg = learned[best_ddpg_name]
    if rest0 not in ("none", "linear_extrapolation"):
        learned[rest0] = mean(r_ship)
    best_name = min(learned, key=learned.get)
    best_rest = learned[best_name]
    targets = [
        [
            f"triple: final / master fused ≤ 0.108 ({rest0} + ddpg, as shipped)",
            f"{np.mean(t_ratio):.3f}",
            _verdict(np.mean(t_ratio) <= 0.108),
        ],
        [
            "triple: final / master fused ≤ 0.108 (ddpg_age + ddpg)",
            f"{np.mean(t_ratio_age):.3f}",
            _verdict(np.mean(t_ratio_age) <= 0.108),
        ],
        [
            "triple: ddpg below fixed_half",
            f"{mean(t_final) * 1e3:.2f} vs {mean(half) * 1e3:.2f} mm",
            _verdict(mean(t_final) < mean(half)),
        ],
        [
            "triple: ddpg within 1.25× oracle",
            f"{mean(t_final) / mean(oracle):.2f}×",
            _verdict(mean(t_final) <= 1.25 * mean(oracle)),
        ],
        [
            "dual: final / min(master, co-pilot) ≤ 0.39",
            f"{np.mean(d_ratio):.3f}",
            _verdict(np.mean(d_ratio) <= 0.39),
        ],
        [
            f"restoration 0.5 s: best learned ({best_name}) ≤ 0.3 × none",
            f"{best_rest / mean(r_none):.2f}×",
            _verdict(best_rest <= 0.3 * mean(r_none)),
        ],
        [
            f"restoration 0.5 s: best DDPG1 ({best_ddpg_name}) ≤ 0.3 × none",
            f"{best_ddpg / mean(r_none):.2f}×",
            _verdict(best_ddpg <= 0.3 * mean(r_none)),
        ],
        [
            f"restoration 0.5 s: best learned ({best_name}) below linear",
            f"{best_rest * 1e3:.2f} vs {mean(r_lin) * 1e3:.2f} mm",
            _verdict(best_rest < mean(r_lin)),
        ],
        [
            f"restoration 0.5 s: best learned ({best_name}) against quadratic",
            f"{best_rest * 1e3:.2f} vs {mean(r_quad) * 1e3:.2f} mm",
            "below" if best_rest < mean(r_quad) else "above",
        ],
    ]
    md += ["### Targets (issue 3)", "", _table(["target", "measured", "verdict"], targets), ""]

    # ---- restoration vs delay
    swept = ("ddpg", "ddpg_age", "history_lstsq", "scored_blend")
    curve: dict[str, list[float]] = {k: [] for k in (*swept, "none", "linear", "quadratic")}
    curve_std: dict[str, list[float]] = {k: [] for k in curve}
    for d in delays:
        vals: dict[str, list[float]] = {k: [] for k in curve}
        for seed in seeds[:curve_seeds]:
            for mode in swept:
                changes = {"link.forward_delay_s": d, "restoration.mode": mode}
                s = variant(replicate(triple0, seed), **changes, **{"safety.stale_after_s": _stale(d)})
                m = run(s, out / "delay" / f"{mode}_{d:.2f}_seed{seed}")
                vals[mode].append(m["rmse_x"]["restored_vs_master_fused"])
            b = m["baselines"]["restored_vs_master_fused_x"]
            vals["none"].append(b["none"])
            vals["linear"].append(b["linear_extrapolation"])
            vals["quadratic"].append(b["quadratic_extrapolation"])
        for k in curve:
            curve[k].append(float(np.mean(vals[k])))
            curve_std[k].append(float(np.std(vals[k])))
    _plot_curve(docs / "figures" / "restoration_vs_delay.png", delays, curve)
    rows = [
        [f"{d:.2f}"] + [f"{curve[k][i] * 1e3:.2f} ± {curve_std[k][i] * 1e3:.2f}" for k in curve]
        for i, d in enumerate(delays)
    ]
    md += [
        f"### Restoration RMSE against delay (triple pilot, {min(curve_seeds, n)} seeds; mm)",
        "",
        "`ddpg` is trained for 0.5 s only; `ddpg_age` and `history_lstsq` over 0–1 s; `scored_blend` grades "
        "its predictors as it runs; the extrapolations use the measured age.",
        "",
        _table(["forward delay (s)", *swept, "none", "linear", "quadratic"], rows),
        "",
        "![restoration vs delay](figures/restoration_vs_delay.png)",
        "",
    ]

    # ---- generalisation
    variants: dict[str, Callable[[Scenario], Scenario]] = {
        "training-like: triple pilot as shipped": lambda s: s,
        "radius 0.06 m": lambda s: variant(s, **{"task.radius_m": 0.06}),
        "radius 0.15 m, period 7 s": lambda s: variant(s, **{"task.radius_m": 0.15, "task.period_s": 7.0}),
        "figure-eight, period 14 s": lambda s: variant(s, **{"task.shape": "figure8", "task.period_s": 14.0}),
        "delay 0.8 s": lambda s: variant(
            s, **{"link.forward_delay_s": 0.8, "safety.stale_after_s": _stale(0.8)}
        ),
        "delay 0.8 s, jitter 50 ms, loss 2 %": lambda s: variant(
            s,
            **{
                "link.forward_delay_s": 0.8,
                "link.jitter_s": 0.05,
                "link.loss": 0.02,
                "safety.stale_after_s": _stale(0.8 + 0.05 + 2 * 0.2),  # two retransmissions
                # the watchdog follows the link too: a gap of jitter + two retransmissions is not a fault
                "safety.watchdog_timeout_ms": 1e3 * (0.05 + 2 * 0.2) + 50.0,
            },
        ),
        "Kalman preset consistent (agents trained on paper)": lambda s: variant(
            s, **{"kalman.preset": "consistent"}
        ),
        "other errors (masters at 3 s and 12 s, co-pilot at 8 s)": lambda s: variant(
            s,
            masters=[
                {"tremor_m": 1e-4, "errors": [{"start_s": 3.0, "duration_s": 3.0, "amplitude_m": -0.07}]},
                {"tremor_m": 1e-4, "errors": [{"start_s": 12.0, "duration_s": 2.0, "amplitude_m": 0.04}]},
            ],
            **{"copilot.errors": [{"start_s": 8.0, "duration_s": 2.0, "amplitude_m": 0.05}]},
        ),
    }
    variants[NO_ERRORS] = lambda s: variant(
        s, **{"copilot.errors": []}, masters=[{**m, "errors": []} for m in s.to_dict()["masters"]]
    )
    rows = []
    over: list[str] = []  # generalisation figures beyond 1.5× the training-like row
    floor_cop: list[float] = []
    floor_mf: list[float] = []
    base_ratio: tuple[float, float] | None = None
    for label, fn in variants.items():
        r_rest, r_none_v, r_fin, r_orc, r_half, r_age_v, r_cons = [], [], [], [], [], [], []
        fo: list[tuple[int, float, float]] = []
        for seed in seeds[:general_seeds]:
            run_dir = out / "general" / f"{len(rows)}_seed{seed}"
            s_v = fn(replicate(triple0, seed))
            m = run(s_v, run_dir)
            if rest0 != "ddpg_age":  # the station default's restoration on the same world
                s_age = variant(s_v, **{"restoration.mode": "ddpg_age"})
                m_age = run(s_age, out / "general_age" / run_dir.name)
                r_age_v.append(m_age["rmse_x"]["restored_vs_master_fused"])
            else:
                r_age_v.append(m["rmse_x"]["restored_vs_master_fused"])
            s_c = variant(s_v, **{"arbitration.mode": "consensus"})  # the target-free mode, same world
            r_cons.append(run(s_c, out / "general_consensus" / run_dir.name)["rmse_x"]["final_vs_ref"])
            fo.append(failover_share(run_dir))
            if label == NO_ERRORS:
                floor_cop.append(m["rmse_x"]["copilot_vs_ref"])
                floor_mf.append(m["rmse_x"]["master_fused_vs_ref"])
            r_rest.append(m["rmse_x"]["restored_vs_master_fused"])
            r_none_v.append(m["baselines"]["restored_vs_master_fused_x"]["none"])
            r_fin.append(m["rmse_x"]["final_vs_ref"])
            r_orc.append(m["baselines"]["final_vs_ref_x"]["oracle"])
            r_half.append(m["baselines"]["final_vs_ref_x"]["fixed_half"])
        rr, ra = mean(r_rest) / mean(r_none_v), mean(r_fin) / mean(r_orc)
        rg = mean(r_age_v) / mean(r_none_v)
        if base_ratio is None:
            base_ratio = (rr, ra, rg)
        for what, rel in (
            (f"restoration {rest0}", rr / base_ratio[0]),
            ("arbitration", ra / base_ratio[1]),
            *([("restoration ddpg_age", rg / base_ratio[2])] if rest0 != "ddpg_age" else []),
        ):
            if rel > 1.5:
                note = f"{what} on *{label}* ({rel:.2f}×)"
                if what == "arbitration" and sum(f[0] for f in fo) > 0:
                    blended = mean([f[2] for f in fo])
                    note += (
                        f": the slave's safety fail-over, not the agent, chose the command on "
                        f"{np.mean([f[0] for f in fo]):.0f} measured ticks per run (authority not blend: the "
                        f"masters' stream held up by retransmissions), {np.mean([f[1] for f in fo]):.0%} of "
                        f"final's squared error; over the blended ticks final is {blended * 1e3:.2f} mm, "
                        f"{blended / mean(r_orc):.2f}× the oracle (which blends the recorded sources "
                        "throughout)"
                    )
                over.append(note)
        rows.append(
            [
                label,
                ms(r_rest),
                ms(r_none_v),
                f"{rr:.2f} ({rr / base_ratio[0]:.2f}×)",
                f"{rg:.2f} ({rg / base_ratio[2]:.2f}×)",
                ms(r_fin),
                ms(r_cons),
                ms(r_half),
                ms(r_orc),
                f"{ra:.2f} ({ra / base_ratio[1]:.2f}×)",
                f"{mean(r_cons) / mean(r_orc):.2f}",
            ]
        )
    md += [
        f"### Generalisation (shipped agents untouched; {min(general_seeds, n)} seeds; mm)",
        "",
        "Ratios in brackets are relative to the training-like row; the target is ≤ 1.5×.",
        "",
        _table(
            [
                "scenario",
                f"{rest0} restored",
                "none",
                f"{rest0} ÷ none",
                "ddpg_age ÷ none",
                "final (ddpg, reads X_ref)",
                "final (consensus)",
                "fixed_half",
                "oracle",
                "final ÷ oracle",
                "consensus ÷ oracle",
            ],
            rows,
        ),
        "",
    ]

    # ---- why targets are missed, from the runs above
    mf_mm, floor_c, floor_m = mean(t_mf) * 1e3, mean(floor_cop) * 1e3, mean(floor_mf) * 1e3
    notes = [
        "### Notes on the targets",
        "",
        f"- Triple pilot, final / master fused = {np.mean(t_ratio):.3f} as shipped ({rest0} + ddpg), "
        f"{np.mean(t_ratio_age):.3f} with ddpg_age + ddpg and {np.mean(t_ratio_pd):.3f} with the paper's "
        "ddpg + ddpg, against the paper's 0.108. The arbitration can only blend what it receives: with the "
        "DDPG1 restorations the restored master is off by "
        f"{min(mean(r_age), mean(r_ddpg)) * 1e3:.1f} mm or more, and the windowed oracle itself reaches "
        f"only {mean(bl('triple_rest_age', 'final_vs_ref_x', 'oracle')) / mean(t_mf):.3f} with ddpg_age. "
        f"Without any operator error (row *{NO_ERRORS}*) the co-pilot's filtered command alone is "
        f"{floor_c:.2f} mm from the target and the fused masters' {floor_m:.2f} mm: the `paper` Kalman "
        "preset lags (DESIGN.md §3). Our operators' errors are smaller than the paper's (master fused "
        f"{mf_mm:.1f} mm here, {PAPER['triple']['master_fused'] * 1e3:.1f} mm there), which shrinks the "
        "denominator.",
        f"- Triple pilot, ddpg = {mean(t_final) / mean(oracle):.2f}× the oracle (target 1.25×, "
        f"{'met' if mean(t_final) <= 1.25 * mean(oracle) else 'missed'}): the oracle blends both sources "
        "inside each 0.5 s window and so cancels part of the filters' lag where the target lies between "
        "them (the restored master leads, the co-pilot's filter lags). A weight chosen from the errors' "
        "magnitudes alone can only follow the better source; DDPG2's observation therefore carries the "
        "per-step least-squares weight (Eq. 13 solved for X_e2 = 0, common/ddpg.py), and the agent learns "
        "the map from it to the weight. Against the closed-form least-squares weight itself (training "
        "table, baseline `least_squares`) the learned actor is an approximation, not an improvement.",
        f"- Restoration at 0.5 s: the best DDPG1 ({best_ddpg_name}) reaches {best_ddpg / mean(r_none):.2f}× "
        "none (target 0.3×). DDPG1 sees one received state, so the most it can express is a step along "
        "the filtered velocity and acceleration, which carry the `paper` preset's lag and the operators' "
        "tremor; `linear_extrapolation` and `quadratic_extrapolation` show the same limit. The masters' "
        "errors are smooth once they begin (raised-cosine excursions over 2–2.5 s), so the received "
        "history predicts them: `history_lstsq` (common/history.py) reaches "
        f"{mean(r_hist) / mean(r_none):.2f}× none with a linear predictor over the last second of "
        "received positions, fitted by least squares on the `ddpg_age` training environment, not on "
        "these runs. It is learned by regression, "
        "not by DDPG. The paper's `ddpg` applies its 0.5 s correction whatever the delay, so it "
        "over-corrects at small delays (delay table). The station's default and the scenario files' "
        f"choice is `{rest0}` ({mean(r_ship) / mean(r_none):.2f}× none here): it grades its predictors, "
        "`history_lstsq`'s among them, against the states that arrive later, and its figures on held-out "
        "and recorded human motion are in the restoration section below.",
        "- Generalisation beyond 1.5× of the training-like row: "
        + ("; ".join(over) if over else "none")
        + ". Ratios to the oracle grow where the oracle itself gets very small (a path with little error "
        "leaves the filters' lag as the whole error). The training-like row is at 0.5 s; with a longer "
        "delay every restoration predicts further ahead, so its ratio to `none` grows with the delay alone "
        "(delay table: `history_lstsq` "
        + ", ".join(
            f"{curve['history_lstsq'][i] / curve['none'][i]:.2f}× none at {d:.2f} s"
            for i, d in enumerate(delays)
            if curve["none"][i] > 0
        )
        + "). The `consistent` Kalman preset changes the lag and noise of the received signal, and "
        "`history_lstsq`'s coefficients were fitted to the `paper` preset's: like DDPG1, it is a model "
        "per filter.",
        "- Where `ddpg_age` loses to a baseline or to `ddpg` on the delay sweep: "
        + (
            "; ".join(
                f"{d:.2f} s ({curve['ddpg_age'][i] * 1e3:.2f} mm against "
                + ", ".join(
                    f"{k} {curve[k][i] * 1e3:.2f}"
                    for k in ("none", "linear", "ddpg")
                    if curve[k][i] < curve["ddpg_age"][i]
                )
                + ")"
                for i, d in enumerate(delays)
                if min(curve[k][i] for k in ("none", "linear", "ddpg")) < curve["ddpg_age"][i]
            )
            or "nowhere"
        )
        + ".",
        "- `ddpg` (DDPG2) observes φ = atanh(2·w_ls − 1), w_ls being Eq. 13's per-step least-squares weight "
        "solved against the known target X_ref, so its nearness to the oracle is largely built in. "
        "`consensus` and `unknown_target` never read X_ref; the arbitration section below has all three on "
        "the shipped, held-out and recorded-human sets.",
        "",
    ]
    md += notes

    # ---- training and inference
    md += _training_section()
    md += _history_training_line()
    bench = bench_inference()
    rows = [[k, f"{v['us_p50']:.1f}", f"{v['us_p99']:.1f}"] for k, v in bench.items()]
    md += [
        "### Inference per slave tick (numpy, 3 axes)",
        "",
        _table(["strategy", "µs p50", "µs p99"], rows),
        "",
    ]
    md += [f"Report generated in {time.perf_counter() - t_start:.0f} s."]
    return "\n".join(md)


def _training_section() -> list[str]:
    path = REPO_ROOT / "models" / "ddpg_training.json"
    if not path.is_file():
        return ["### Training", "", "models/ddpg_training.json is missing: run `teleop train`.", ""]
    meta = json.loads(path.read_text())
    rows = []
    notes: list[str] = []
    for name, e in meta.items():
        for rw, r in e["rewards"].items():
            shipped = "✓" if rw == e["shipped_reward"] else ""
            rows.append(
                [name, rw, str(e["steps"]), f"{r['wall_s']:.0f}", f"{r['eval_rmse_m'] * 1e3:.2f}", shipped]
            )
        base = ", ".join(f"{k} {v * 1e3:.2f}" for k, v in e["eval"]["baselines_rmse_m"].items())
        rows.append([name, "baselines", "", "", base, ""])
        changed = e.get("paper_settings_changed", [])
        if changed or e.get("n_seeds", 1) > 1:
            what = ", ".join(f"{k} = {e['settings'][k]}" for k in changed) or "none"
            line = f"- {name}: paper settings changed: {what}."
            if e.get("n_seeds", 1) > 1:
                total = sum(r.get("wall_s_all_seeds", r["wall_s"]) for r in e["rewards"].values())
                per = "; ".join(
                    f"{rw}: " + ", ".join(f"{v * 1e3:.2f}" for v in r["eval_rmse_m_per_seed"].values())
                    for rw, r in e["rewards"].items()
                )
                line += (
                    f" {e['n_seeds']} training seeds per reward, the best on the held-out episodes kept "
                    f"(held-out RMSE per seed, mm: {per}; so the shipped row's held-out figure is a "
                    f"selection, not an unbiased estimate); wall time of all seeds {total:.0f} s."
                )
            notes.append(line)
    return [
        "### Training (`teleop train`, held-out episodes of the training environments)",
        "",
        "stable-baselines3 DDPG, paper settings (actor 1×3 ReLU + tanh, γ 0.99, minibatch 100, buffer 10⁴, "
        "OU noise 0.01 decaying by 10⁻⁵ per step, 20 episodes × 2000 steps of 0.01 s), critic widened to "
        "64-64 (the paper's 5-5-5-2 critic dies; see common/ddpg.py). One torch thread. The wall time is "
        "that of the shipped seed's run.",
        "",
        _table(["agent", "reward", "steps", "wall s", "held-out RMSE (mm)", "shipped"], rows),
        "",
        *notes,
        *([""] if notes else []),
    ]


def _history_training_line() -> list[str]:
    path = REPO_ROOT / "models" / "history_training.json"
    if not path.is_file():
        return ["models/history_training.json is missing: run `teleop train history --out models`.", ""]
    e = json.loads(path.read_text())["history_lstsq"]
    ev = e["eval"]
    return [
        f"`history_lstsq` (`teleop train history`): ridge least squares (λ = {e['ridge']:g}) on "
        f"{e['episodes']} episodes ({e['samples']} samples) of the `ddpg_age` environment, "
        f"{e['wall_s']:.1f} s wall including {e['simulate_s']:.1f} s of simulation; held-out RMSE on the "
        f"table's episodes {ev['rmse_m'] * 1e3:.2f} mm (none {ev['baselines_rmse_m']['none'] * 1e3:.2f} mm).",
        "",
    ]


def _plot_curve(path: Path, delays, curve: dict[str, list[float]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for k, v in curve.items():
        ax.plot(delays, np.array(v) * 1e3, marker="o", label=k)
    ax.set_xlabel("forward delay (s)")
    ax.set_ylabel("restored vs X_mc, RMSE x (mm)")
    ax.set_title("restoration against delay (triple pilot)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


REPORT_SECTIONS = ("learning", "restoration", "arbitration")


def cmd_report(args: argparse.Namespace) -> int:
    import shutil

    from teleop import arbitration_eval, restoration_eval

    out = Path(args.out)
    docs = Path(args.docs)
    (docs / "figures").mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.seeds))
    if "learning" in args.sections:
        body = generate(
            out,
            seeds,
            docs,
            duration_s=args.duration,
            curve_seeds=args.curve_seeds,
            general_seeds=args.general_seeds,
            delays=tuple(args.delays) if args.delays else DELAYS_S,
        )
        for key, name in (("dual_ddpg", "dual_pilot"), ("triple_ddpg", "triple_pilot")):
            for png in (out / key / "seed0").glob("*.png"):
                shutil.copyfile(png, docs / "figures" / f"{name}_{png.name}")
        update_section(
            docs / "results.md", SECTION, "## Learned restoration and arbitration (issue 3)\n\n" + body
        )
    if "restoration" in args.sections:
        restoration_eval.write_section(out / "restoration", docs)
    if "arbitration" in args.sections:
        rows = {
            f"{name}/{mode}": arbitration_eval.evaluate(name, mode, out / "arbitration")
            for name in arbitration_eval.SETS
            for mode in arbitration_eval.MODES
        }
        arbitration_eval.write_section(rows, docs)
    print(f"wrote {docs / 'results.md'} (sections {', '.join(args.sections)})")
    return 0


def register(subparsers) -> None:
    rp = subparsers.add_parser("report", help="run the learning experiments, write docs/results.md")
    rp.add_argument("--out", default="runs/report", help="folder for the runs")
    rp.add_argument("--docs", default=str(REPO_ROOT / "docs"))
    rp.add_argument("--seeds", type=int, default=5)
    rp.add_argument("--curve-seeds", type=int, default=2)
    rp.add_argument("--general-seeds", type=int, default=3)
    rp.add_argument("--duration", type=float, default=None, help="override every run's duration (tests)")
    rp.add_argument("--delays", type=float, nargs="*", default=None)
    rp.add_argument(
        "--sections",
        nargs="+",
        default=list(REPORT_SECTIONS),
        choices=REPORT_SECTIONS,
        help="which sections of docs/results.md to regenerate (default: all)",
    )
    rp.set_defaults(func=cmd_report)
