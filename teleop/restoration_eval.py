"""Restoration evaluated where it must hold: shipped, held-out and recorded-human scenarios.

Three evaluation sets (issue 20):
- `shipped`: the shipped synthetic scenarios (dual and triple pilot) over seeds 0–4 (`report.replicate`);
- `heldout`: synthetic variations nothing was tuned on: other shapes, periods, radii, delays 0.2–1 s and
  jitter, each over seeds 0–1;
- `human_tune` / `human_validation`: recorded human hand motion (data/human_motion, UCR GunPoint's TRAIN
  split) replayed as the only master operator; the tuning part chose the constants of
  common/scored_blend.py, the validation part was not looked at while tuning.

Each scenario runs once offline with the restoration under test; `none`, `linear_extrapolation` and the
peaks come from the same run's signals (common/metrics.py), so every ratio compares like with like.

`record_inputs` and `replay` are the tuning harness: one offline run records what the slave's restoration
was given (every accepted master command and every restore call), and any candidate restoration then
replays those inputs in milliseconds, graded against the master's X_mc on the same ticks.
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from common.scenario import (
    CopilotConfig,
    OperatorConfig,
    Scenario,
    TaskConfig,
    load_scenario,
    scenario_from_dict,
)
from teleop.human_motion import OUT_DIR as HUMAN_DIR
from teleop.human_motion import recordings

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = REPO_ROOT / "scenarios"
SHIPPED = ("dual_pilot", "triple_pilot")
SEEDS = (0, 1, 2, 3, 4)
HELDOUT_SEEDS = (0, 1)
TUNE_SEEDS = (101, 102, 103)
# (name, dotted changes on triple_pilot): shapes, periods, radii, delays 0.2–1 s, jitter
HELDOUT: tuple[tuple[str, dict], ...] = (
    ("figure8_0.4s", {"task.shape": "figure8", "link.forward_delay_s": 0.4, "link.backward_delay_s": 0.4}),
    ("figure8_fast", {"task.shape": "figure8", "task.period_s": 6.0}),
    ("line_r0.15", {"task.shape": "line", "task.radius_m": 0.15}),
    ("circle_r0.05_6s", {"task.radius_m": 0.05, "task.period_s": 6.0}),
    ("circle_15s", {"task.period_s": 15.0}),
    ("delay_0.2s", {"link.forward_delay_s": 0.2, "link.backward_delay_s": 0.2}),
    ("delay_0.8s", {"link.forward_delay_s": 0.8, "link.backward_delay_s": 0.8}),
    ("delay_1.0s", {"link.forward_delay_s": 1.0, "link.backward_delay_s": 1.0}),
    ("jitter_0.05s", {"link.jitter_s": 0.05}),
    ("udp_loss", {"link.mode": "udp", "link.loss": 0.05, "link.jitter_s": 0.02}),
)
SETS = ("shipped", "heldout", "human_tune", "human_validation")
TUNING_SETS = ("synthetic_tune", "human_tune")


def _with(s: Scenario, **changes) -> Scenario:
    from teleop.report import _stale, variant

    s = variant(s, **changes)
    worst = max(s.link.forward_delay_s, s.link.backward_delay_s) + 3 * s.link.jitter_s
    return variant(s, **{"safety.stale_after_s": _stale(worst)})


def human_scenario(csv: Path, name: str) -> Scenario:
    """One recorded pilot as the only master, on the paper's 0.5 s link; the recording is the target."""
    base = load_scenario(SCENARIOS / "triple_pilot.toml")
    rel = str(csv.relative_to(REPO_ROOT)) if csv.is_relative_to(REPO_ROOT) else str(csv)
    return scenario_from_dict(
        base.to_dict()
        | {
            "name": name,
            "masters": [msgspec_dict(OperatorConfig(replay_csv=rel))],
            "copilot": msgspec_dict(CopilotConfig(enabled=False)),
            "task": msgspec_dict(TaskConfig(shape="recorded", path_csv=rel)),
            "arbitration": base.to_dict()["arbitration"] | {"mode": "master_only"},
        },
        name=name,
    )


def msgspec_dict(obj) -> dict:
    import msgspec

    return msgspec.to_builtins(obj)


def evaluation_set(name: str, mode: str) -> list[tuple[str, Scenario]]:
    """(label, scenario) of one evaluation set, every scenario with restoration `mode`."""
    from teleop.report import replicate

    out: list[tuple[str, Scenario]] = []
    if name == "shipped":
        for stem in SHIPPED:
            base = load_scenario(SCENARIOS / f"{stem}.toml")
            out += [(f"{stem}/seed{k}", replicate(base, k)) for k in SEEDS]
    elif name == "heldout":
        base = load_scenario(SCENARIOS / "triple_pilot.toml")
        for label, changes in HELDOUT:
            out += [(f"{label}/seed{k}", _with(replicate(base, 100 + k), **changes)) for k in HELDOUT_SEEDS]
    elif name == "synthetic_tune":  # replicate seeds no table reports: for tuning only
        for stem in SHIPPED:
            base = load_scenario(SCENARIOS / f"{stem}.toml")
            out += [(f"{stem}/seed{k}", replicate(base, k)) for k in TUNE_SEEDS]
    elif name in ("human_tune", "human_validation"):
        part = "tune" if name == "human_tune" else "validation"
        out = [(p.stem, human_scenario(p, p.stem)) for p in recordings(part, HUMAN_DIR)]
    else:
        raise ValueError(f"unknown evaluation set {name!r}; one of {', '.join(SETS)}")
    return [(label, _with(s, **{"restoration.mode": mode})) for label, s in out]


# ---------------------------------------------------------------- one run and its figures


def figures(m: dict) -> dict:
    """The restoration figures of one run's metrics.json (metres)."""
    b = m["baselines"]
    return {
        "restored": m["rmse_x"]["restored_vs_master_fused"],
        "none": b["restored_vs_master_fused_x"]["none"],
        "linear": b["restored_vs_master_fused_x"]["linear_extrapolation"],
        "restored_peak": m["peak_abs_x"]["restored_vs_master_fused"],
        "none_peak": b["restored_vs_master_fused_peak_x"]["none"],
        "linear_peak": b["restored_vs_master_fused_peak_x"]["linear_extrapolation"],
        "tracking": m["rmse_x"]["slave_ee_vs_final"],
    }


def _run_one(args: tuple[str, Scenario, str]) -> tuple[str, dict]:
    from teleop.report import run

    label, s, out = args
    return label, figures(run(s, Path(out)))


def evaluate(name: str, mode: str, out: Path, jobs: int = 2) -> dict[str, dict]:
    """Run one evaluation set offline (in `jobs` processes); figures per scenario label."""
    todo = [(label, s, str(out / name / label.replace("/", "_"))) for label, s in evaluation_set(name, mode)]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        return dict(pool.map(_run_one, todo))


def verdicts(rows: dict[str, dict], synthetic: bool) -> dict[str, bool]:
    """The issue's bounds, per scenario: RMSE and peak ≤ none, RMSE ≤ linear (synthetic: ≤ 0.5× none)."""
    out = {}
    for label, f in rows.items():
        ok = (
            f["restored"] <= f["none"]
            and f["restored_peak"] <= f["none_peak"]
            and f["restored"] <= f["linear"]
        )
        if synthetic:
            ok = ok and f["restored"] <= 0.5 * f["none"]
        out[label] = ok
    return out


# ---------------------------------------------------------------- the tuning harness


class _Recorder:
    """Stands in for the slave's restoration in one offline run and keeps every input it was given."""

    name = "none"

    def __init__(self) -> None:
        self.events: list[tuple] = []

    def observe(self, msg) -> None:
        self.events.append(("observe", msg))

    def restore(self, X_d: np.ndarray, age_s: float) -> np.ndarray:
        self.events.append(("restore", np.array(X_d, dtype=np.float64), float(age_s)))
        return np.array(X_d, dtype=np.float64)


def record_inputs(s: Scenario, out: Path) -> dict:
    """One offline run of `s`; the restoration's inputs and the master's X_mc (x_m per master tick)."""
    import slave_station.build as build
    from common.signals import read_signals
    from teleop.offline import run_offline

    rec = _Recorder()
    original = build.make_restoration
    build.make_restoration = lambda cfg: rec
    try:
        run_offline(s, out, rerun=False)
    finally:
        build.make_restoration = original
    t, v = read_signals(out)["master"].get("master_fused")
    return {"events": rec.events, "t_ns": t, "x_mc": v.reshape(len(t), 3, 3)[:, :, 0], "warmup_s": s.warmup_s}


def replay(make: Callable[[], object], inputs: dict) -> dict:
    """Replay recorded inputs into a fresh restoration from `make()`; x errors against X_mc after warm-up."""
    r = make()
    t_ns, x_mc = inputs["t_ns"], inputs["x_mc"]
    send_ns = 0
    first_ns = None
    errs = {"restored": [], "none": [], "linear": []}
    for ev in inputs["events"]:
        if ev[0] == "observe":
            r.observe(ev[1])
            send_ns = ev[1].send_ns
            continue
        _, X_d, age_s = ev
        now_ns = send_ns + int(round(age_s * 1e9))
        first_ns = now_ns if first_ns is None else first_ns
        X_mf = r.restore(X_d, age_s)
        if now_ns < first_ns + inputs["warmup_s"] * 1e9:
            continue
        i = int(np.searchsorted(t_ns, now_ns, side="right")) - 1
        truth = x_mc[i, 0]
        errs["restored"].append(X_mf[0, 0] - truth)
        errs["none"].append(X_d[0, 0] - truth)
        errs["linear"].append(X_d[0, 0] + X_d[0, 1] * age_s - truth)
    out = {}
    for k, e in errs.items():
        e = np.asarray(e)
        out[k] = float(np.sqrt(np.mean(e**2)))
        out[f"{k}_peak"] = float(np.max(np.abs(e)))
    return out


# ---------------------------------------------------------------- the report section

MODES = ("scored_blend", "history_lstsq", "ddpg_age")
SET_TITLES = {
    "shipped": "shipped synthetic scenarios (dual and triple pilot, seeds 0–4)",
    "heldout": "held-out synthetic variations (seeds 100–101)",
    "human_tune": "recorded human motion, tuning part (GunPoint TRAIN)",
    "human_validation": "recorded human motion, validation part (GunPoint TRAIN)",
}


def _summary(rows: dict[str, dict], synthetic: bool) -> dict:
    r = [f["restored"] / f["none"] for f in rows.values()]
    rl = [f["restored"] / f["linear"] for f in rows.values()]
    p = [f["restored_peak"] / f["none_peak"] for f in rows.values()]
    ok = verdicts(rows, synthetic)
    return {
        "mean": float(np.mean(r)),
        "max": float(np.max(r)),
        "max_lin": float(np.max(rl)),
        "max_peak": float(np.max(p)),
        "ok": sum(ok.values()),
        "n": len(ok),
    }


def section(out: Path, modes: tuple[str, ...] = MODES, jobs: int = 2) -> tuple[str, dict]:
    """Run every set with every mode; the markdown section and the figures behind it."""
    results = {m: {name: evaluate(name, m, out / m, jobs=jobs) for name in SETS} for m in modes}
    default = modes[0]
    md = [
        "Generated by `teleop report` (teleop/restoration_eval.py): each scenario runs once offline per "
        "restoration; `none` and `linear_extrapolation` come from the same run's signals. Errors are the "
        "x axis of X_mf against X_mc over the metrics' ticks (DESIGN.md §7); *peak* is the largest |error| "
        "there. Bounds (issue 20): RMSE and peak ≤ `none`'s, RMSE ≤ linear extrapolation's, and on the "
        "synthetic sets RMSE ≤ 0.5× `none`. Recorded human motion: UCR GunPoint's TRAIN split "
        "(data/human_motion/README.md), one recorded hand as the only master; its TEST split was never read. "
        "`scored_blend`'s constants were chosen on the tuning part and on seeds 101–103 of the shipped "
        "scenarios; the validation part, the held-out variations and seeds 0–4 were not used to choose them.",
        "",
    ]
    rows = []
    summaries: dict[str, dict[str, dict]] = {}
    for name in SETS:
        synthetic = name in ("shipped", "heldout")
        for m in modes:
            sm = _summary(results[m][name], synthetic)
            summaries.setdefault(m, {})[name] = sm
            rows.append(
                [SET_TITLES[name], f"`{m}`", f"{sm['mean']:.2f}", f"{sm['max']:.2f}", f"{sm['max_lin']:.2f}",
                 f"{sm['max_peak']:.2f}", f"{sm['ok']} of {sm['n']}"]
            )  # fmt: skip
    md += [
        "### Restoration on every evaluation set",
        "",
        _table(
            [
                "set",
                "restoration",
                "÷ none (mean)",
                "÷ none (max)",
                "÷ linear (max)",
                "peak ÷ none's peak (max)",
                "within bounds",
            ],
            rows,
        ),  # fmt: skip
        "",
    ]
    detail = []
    for name in SETS:
        for label, f in results[default][name].items():
            mm = [f"{f[k] * 1e3:.2f}" for k in ("restored", "none", "linear")]
            mm += [f"{f[k] * 1e3:.1f}" for k in ("restored_peak", "none_peak", "linear_peak")]
            detail.append([name, label, *mm])
    md += [
        f"### `{default}` per scenario (mm)",
        "",
        _table(["set", "scenario", "RMSE", "none", "linear", "peak", "none's peak", "linear's peak"], detail),
        "",
    ]
    # findings, each computed from the figures above
    worst_ok = {m: sum(v["ok"] for v in summaries[m].values()) for m in modes}
    total = sum(v["n"] for v in summaries[default].values())
    hv, ht = summaries[default]["human_validation"], summaries[default]["human_tune"]
    lin_human = [f["linear"] / f["none"] for n in ("human_tune", "human_validation")
                 for f in results[default][n].values()]  # fmt: skip
    md += [
        "Findings:",
        "",
        f"- `{default}` meets every bound on {worst_ok[default]} of {total} scenarios; "
        + ", ".join(f"`{m}` on {worst_ok[m]}" for m in modes[1:])
        + ".",
        f"- On the human validation part it restores to {hv['mean']:.2f}× `none` (tuning part "
        f"{ht['mean']:.2f}×), peaking at most {hv['max_peak']:.2f}× `none`'s peak.",
        "- Linear extrapolation with the master's Kalman velocity is "
        f"{min(lin_human):.2f}–{max(lin_human):.2f}× `none` on recorded human motion: "
        + ("worse than not restoring on every recording." if min(lin_human) > 1 else "not uniformly better."),
        "",
    ]
    return "\n".join(md), results


def plot_human(out: Path, label: str, modes: tuple[str, ...], png: Path) -> None:
    """X_mc, X_d and each mode's X_mf (x axis) on one recorded human run, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from common.metrics import positions
    from common.signals import read_signals

    fig, ax = plt.subplots(figsize=(9, 3.6))
    for k, mode in enumerate(modes):
        st = read_signals(out / mode / "human_validation" / label)
        t0 = int(st["slave"].meta["t0_ns"])
        if k == 0:
            t, v = st["master"].get("master_fused")
            ax.plot((t - t0) * 1e-9, positions(v)[:, 0], color="black", lw=1.6, label="X_mc (the pilot)")
            t, v = st["slave"].get("delayed")
            ax.plot((t - t0) * 1e-9, positions(v)[:, 0], color="0.6", lw=1.2, label="X_d (received, none)")
        t, v = st["slave"].get("restored")
        ax.plot((t - t0) * 1e-9, positions(v)[:, 0], lw=1.1, label=f"X_mf, {mode}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("x (m)")
    ax.set_title(f"recorded human motion ({label}), 0.5 s each way")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def _table(header: list[str], rows: list[list[str]]) -> str:
    from teleop.report import _table as table

    return table(header, rows)


# ---------------------------------------------------------------- command


SECTION = "restoration"
FIGURE = Path("figures") / "restoration_human_motion.png"
SECTION_TITLE = "## Restoration on held-out and recorded human motion (issue 20)"


def write_section(out: Path, docs: Path, modes: tuple[str, ...] = MODES, jobs: int = 2) -> dict:
    """Run the evaluation, write its section of docs/results.md and restoration_eval.json into `out`."""
    from teleop.report import update_section

    body, results = section(out, modes, jobs=jobs)
    label = next(iter(results[modes[0]]["human_validation"]))
    plot_human(out, label, tuple(m for m in modes if m in ("scored_blend", "history_lstsq")), docs / FIGURE)
    body += f"\n\n![restoration on recorded human motion](figures/{FIGURE.name})\n"
    out.mkdir(parents=True, exist_ok=True)
    (out / "restoration_eval.json").write_text(json.dumps(results, indent=1) + "\n")
    update_section(docs / "results.md", SECTION, f"{SECTION_TITLE}\n\n{body}")
    return results


def cmd_restoration_eval(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.docs:
        write_section(out, Path(args.docs), tuple(args.modes), jobs=args.jobs)
        log.info("wrote %s (section %s)", Path(args.docs) / "results.md", SECTION)
        return 0
    result = {}
    for name in args.sets:
        rows = evaluate(name, args.modes[0], out, jobs=args.jobs)
        result[name] = rows
        sm = _summary(rows, synthetic=name in ("shipped", "heldout"))
        log.info(
            "%s: restored/none %.2f (max %.2f), /linear max %.2f, peak/none max %.2f, %d of %d within bounds",
            name, sm["mean"], sm["max"], sm["max_lin"], sm["max_peak"], sm["ok"], sm["n"],
        )  # fmt: skip
    (out / "restoration_eval.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("restoration-eval", help="restoration over the evaluation sets (issue 20)")
    p.add_argument("--out", default="runs/restoration_eval")
    p.add_argument("--modes", nargs="+", default=list(MODES), help="the first is the one evaluated alone")
    p.add_argument("--sets", nargs="*", default=list(SETS), choices=SETS)
    p.add_argument("--docs", default=None, help="write every mode's tables into DOCS/results.md")
    p.add_argument("--jobs", type=int, default=2)
    p.set_defaults(func=cmd_restoration_eval)
