"""Target-free arbitration evaluated on the shipped, held-out and recorded-human scenarios (issue 22).

Evaluation sets:
- `shipped`: triple_pilot and dual_pilot over seeds 0–4 (`report.replicate`); the goals apply to the
  triple (three sources), the dual's two sources are reported without one;
- `heldout`: variations of triple_pilot nothing was tuned on (shapes, delays, jitter and loss, other error
  schedules, four pilots), seeds 100–101;
- `human_tune` / `human_validation`: recorded human gestures (data/human_motion, UCR GunPoint's TRAIN
  split) as the pilots' errors on the paper's circle: each pilot replays circle + ½·(its gesture − rest)
  in its error slots, on two schedules (`paper`: triple_pilot's, both masters err together while the
  co-pilot stays on task; `turns`: one pilot errs at a time). Tuning used `synthetic_tune` (triple seeds
  101–106) and `human_tune` only.

Every mode of `MODES` runs each scenario offline; `fixed_half` and the windowed oracle come from the same
run's signals (common/metrics.py), computed as they always were. The goals (three or more sources): final
≤ 0.5× fixed_half and ≤ 2× the oracle.

`record_inputs` and `replay` are the tuning harness: one offline run records every arbitration input, and
a candidate arbitration replays them in well under a second, graded on final X_sc against X_ref (x).
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from common.control import ArbitrationInput, blend
from common.metrics import ORACLE_WINDOW_S, oracle_blend
from common.operators import write_csv
from common.scenario import CopilotConfig, OperatorConfig, Scenario, load_scenario, scenario_from_dict
from teleop.human_motion import OUT_DIR as HUMAN_DIR
from teleop.human_motion import recordings
from teleop.restoration_eval import SCENARIOS, _with, msgspec_dict

log = logging.getLogger(__name__)

MODES = ("consensus", "ddpg", "unknown_target")
SEEDS = (0, 1, 2, 3, 4)
HELDOUT_SEEDS = (100, 101)
TUNE_SEEDS = (101, 102, 103, 104, 105, 106)
SETS = ("shipped", "heldout", "human_tune", "human_validation")
GESTURE_SCALE = 0.5  # GunPoint's hand rises up to ~13 cm; half is the size of the shipped errors
SLOT_S = 5.0  # a GunPoint series is 5 s: one gesture per slot
# pilot → the 5 s slots in which it errs with its gesture (m1, m2: masters; c: the co-pilot)
SCHEDULES = {
    "paper": {"m1": (1, 3), "m2": (1, 2), "c": (0,)},  # triple_pilot's: both masters err in slot 1
    "turns": {"m1": (0, 2), "m2": (1,), "c": (3,)},  # one pilot errs at a time
}


def _triple() -> Scenario:
    return load_scenario(SCENARIOS / "triple_pilot.toml")


def _err(start_s: float, duration_s: float, amplitude_m: float, axis: str = "x") -> dict:
    return {"start_s": start_s, "duration_s": duration_s, "amplitude_m": amplitude_m, "axis": axis}


def _pilots(s: Scenario, masters: list[list[dict]], copilot: list[dict], attentive: bool = True) -> Scenario:
    """`s` with synthetic masters and a co-pilot erring as given (the triple's tremor and lags)."""
    d = s.to_dict()
    d["masters"] = [
        msgspec_dict(OperatorConfig(tremor_m=1e-4, lag_s=0.05 * k)) | {"errors": e}
        for k, e in enumerate(masters)
    ]
    d["copilot"] = d["copilot"] | {"errors": copilot, "attentive": attentive}
    return scenario_from_dict(d, name=s.name)


# (name, how to make it from a replicate of triple_pilot): nothing here was looked at while tuning
HELDOUT: tuple[tuple[str, Callable[[Scenario], Scenario]], ...] = (
    ("figure8_0.4s", lambda s: _with(s, **{"task.shape": "figure8", "link.forward_delay_s": 0.4})),
    ("line_r0.15", lambda s: _with(s, **{"task.shape": "line", "task.radius_m": 0.15})),
    ("circle_15s", lambda s: _with(s, **{"task.period_s": 15.0})),
    ("delay_1.0s", lambda s: _with(s, **{"link.forward_delay_s": 1.0, "link.backward_delay_s": 1.0})),
    ("udp_loss", lambda s: _with(s, **{"link.mode": "udp", "link.loss": 0.05, "link.jitter_s": 0.02})),
    (  # the two masters err at once in opposite directions; the co-pilot errs alone later
        "opposite_errors",
        lambda s: _pilots(
            s,
            [[_err(3.0, 2.5, 0.05)], [_err(3.2, 2.0, -0.05), _err(15.0, 2.0, 0.04, "y")]],
            [_err(9.0, 3.0, -0.05)],
        ),
    ),
    (  # slow errors (5 s) and a co-pilot that is not attentive
        "slow_errors",
        lambda s: _pilots(
            s,
            [[_err(2.0, 5.0, 0.05)], [_err(11.0, 5.0, -0.06)]],
            [_err(6.0, 4.0, 0.04)],
            attentive=False,
        ),
    ),
    (  # four pilots: three masters and the co-pilot
        "four_pilots",
        lambda s: _pilots(
            s,
            [[_err(6.0, 2.5, 0.06)], [_err(6.5, 2.0, 0.05), _err(12.0, 2.0, -0.05)], [_err(15.0, 2.5, 0.05)]],
            [_err(0.0, 4.5, 0.05)],
        ),
    ),
)


# ---------------------------------------------------------------- recorded human gestures as errors


def gesture_offsets(csv: Path, t_s: np.ndarray, slots: tuple[int, ...]) -> np.ndarray:
    """½·(x − rest) of the recording in the given 5 s slots, zero elsewhere (chains rest at slot edges)."""
    from common.operators import read_csv

    t, xyz = read_csv(csv)
    x = np.interp(t_s, t, xyz[:, 0] - xyz[0, 0]) * GESTURE_SCALE
    slot = np.floor(t_s / SLOT_S).astype(int)
    return np.where(np.isin(slot, slots), x, 0.0)


def human_scenario(chains: list[Path], schedule: str, out: Path, name: str) -> Scenario:
    """triple_pilot's circle, link and strategies with three replayed pilots: circle + their gestures."""
    from common.assembly import task_path

    base = _triple()
    t = np.arange(0.0, base.duration_s + 0.5, 0.01)
    circle = task_path(base).position_m(t)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for pilot, csv in zip(("m1", "m2", "c"), chains, strict=True):
        xyz = circle.copy()
        xyz[:, 0] += gesture_offsets(csv, t, SCHEDULES[schedule][pilot])
        paths[pilot] = out / f"{name}_{pilot}.csv"
        write_csv(paths[pilot], t, xyz)
    d = base.to_dict() | {
        "name": name,
        "masters": [msgspec_dict(OperatorConfig(replay_csv=str(paths[p]))) for p in ("m1", "m2")],
        "copilot": msgspec_dict(CopilotConfig(replay_csv=str(paths["c"]))),
    }
    return scenario_from_dict(d, name=name)


def human_set(part: str, out: Path) -> list[tuple[str, Scenario]]:
    """Every chain i with chains i+1, i+2 (mod n) on both schedules."""
    files = recordings(part, HUMAN_DIR)
    n = len(files)
    rows = []
    for schedule in SCHEDULES:
        for i in range(n):
            chains = [files[i], files[(i + 1) % n], files[(i + 2) % n]]
            label = f"{schedule}_{i}"
            rows.append((label, human_scenario(chains, schedule, out / "csv", f"human_{part}_{label}")))
    return rows


def evaluation_set(name: str, mode: str, out: Path) -> list[tuple[str, Scenario]]:
    """(label, scenario) of one set, every scenario with arbitration `mode`."""
    from teleop.report import replicate

    rows: list[tuple[str, Scenario]] = []
    if name == "shipped":
        for stem in ("triple_pilot", "dual_pilot"):
            base = load_scenario(SCENARIOS / f"{stem}.toml")
            rows += [(f"{stem}/seed{k}", replicate(base, k)) for k in SEEDS]
    elif name == "synthetic_tune":
        rows = [(f"triple_pilot/seed{k}", replicate(_triple(), k)) for k in TUNE_SEEDS]
    elif name == "heldout":
        for label, make in HELDOUT:
            rows += [(f"{label}/seed{k}", make(replicate(_triple(), k))) for k in HELDOUT_SEEDS]
    elif name in ("human_tune", "human_validation"):
        rows = human_set(name.removeprefix("human_"), out)
    else:
        raise ValueError(f"unknown evaluation set {name!r}; one of {', '.join(SETS)}")
    return [(label, _with(s, **{"arbitration.mode": mode})) for label, s in rows]


def n_sources(s: Scenario) -> int:
    return len(s.masters) + (s.copilot.n_operators if s.copilot.enabled else 0)


def figures(m: dict) -> dict:
    """The arbitration figures of one run's metrics.json (metres)."""
    b = m["baselines"]["final_vs_ref_x"]
    return {
        "final": m["rmse_x"]["final_vs_ref"],
        "fixed_half": b["fixed_half"],
        "oracle": b["oracle"],
        "master_only": b["master_only"],
        "copilot_only": b["copilot_only"],
    }


def _run_one(args: tuple[str, Scenario, str]) -> tuple[str, dict]:
    from teleop.report import run

    label, s, out = args
    return label, figures(run(s, Path(out))) | {"sources": n_sources(s)}


def evaluate(name: str, mode: str, out: Path, jobs: int = 2) -> dict[str, dict]:
    """Run one set offline in `mode` (in `jobs` processes); figures per scenario label."""
    todo = [
        (label, s, str(out / name / mode / label.replace("/", "_")))
        for label, s in evaluation_set(name, mode, out / name)
    ]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        return dict(pool.map(_run_one, todo))


def verdict(f: dict) -> bool | None:
    """The goals for three or more sources; None (no goal) with two."""
    if f["sources"] < 3:
        return None
    return f["final"] <= 0.5 * f["fixed_half"] and f["final"] <= 2.0 * f["oracle"]


# ---------------------------------------------------------------- the tuning harness


class _Recorder:
    """Wraps the slave's arbitration in one offline run and keeps every input it was given."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.name = inner.name
        self.inputs: list[ArbitrationInput] = []

    def weights(self, inp: ArbitrationInput) -> np.ndarray:
        self.inputs.append(inp)
        return self.inner.weights(inp)


def record_inputs(s: Scenario, out: Path) -> dict:
    """One offline run of `s`; every arbitration input with the target at its tick (x_ref_m)."""
    import slave_station.build as build
    from teleop.offline import run_offline

    original = build.make_arbitration
    holder: list[_Recorder] = []

    def make(cfg):
        holder.append(_Recorder(original(cfg)))
        return holder[0]

    build.make_arbitration = make
    try:
        run_offline(s, out, rerun=False)
    finally:
        build.make_arbitration = original
    return {
        "inputs": holder[0].inputs,
        "warmup_ticks": int(round(s.warmup_s / s.control_dt_s)),
        "dt_s": s.control_dt_s,
    }


def replay(make: Callable[[], object], rec: dict) -> dict:
    """A fresh arbitration from `make()` on recorded inputs; x RMSE of X_sc, fixed_half's and the sources'."""
    a = make()
    err = {"final": [], "fixed_half": []}
    m, c, r = [], [], []
    for i, inp in enumerate(rec["inputs"]):
        W = np.clip(a.weights(inp), 0.0, 1.0)
        X_mf = inp.X_mf.copy()
        offset = getattr(a, "master_offset_m", None)
        if offset is not None:
            X_mf[:, 0] += offset
        if i < rec["warmup_ticks"] or inp.x_ref_m is None:
            continue
        err["final"].append(blend(W, inp.X_cpf, X_mf)[0, 0] - inp.x_ref_m[0])
        err["fixed_half"].append(0.5 * (inp.X_cpf[0, 0] + inp.X_mf[0, 0]) - inp.x_ref_m[0])
        m.append(inp.X_mf[0, 0])
        c.append(inp.X_cpf[0, 0])
        r.append(inp.x_ref_m[0])
    out = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in err.items()}
    t_ns = (np.arange(len(m)) * rec["dt_s"] * 1e9).astype(np.int64)
    oracle = oracle_blend(t_ns, np.array(m), np.array(c), np.array(r), 0.0, 1.0, ORACLE_WINDOW_S)
    out["oracle"] = float(np.sqrt(np.mean(np.square(oracle - np.array(r)))))
    return out


# ---------------------------------------------------------------- the report section

SECTION = "arbitration"
SECTION_TITLE = "## Arbitration without the task target (issue 22)"
SET_TITLES = {
    "shipped": "shipped scenarios, seeds 0–4",
    "heldout": "held-out variations of triple_pilot, seeds 100–101",
    "human_tune": "recorded human gestures as the pilots' errors, tuning part (GunPoint TRAIN)",
    "human_validation": "recorded human gestures as the pilots' errors, validation part (GunPoint TRAIN)",
}


def _mm(xs: list[float]) -> str:
    return (
        f"{1e3 * float(np.mean(xs)):.2f} ± {1e3 * float(np.std(xs)):.2f}"
        if len(xs) > 1
        else f"{1e3 * xs[0]:.2f}"
    )


def _group(label: str) -> str:
    """The row a scenario label belongs to: its name without the seed or chain index."""
    return label.split("/")[0].rsplit("_", 1)[0] if "/" not in label else label.split("/")[0]


def section(rows: dict[str, dict[str, dict]]) -> str:
    """The markdown of the evaluation: rows[f"{set}/{mode}"][label] → figures."""
    from teleop.restoration_eval import _table

    intro = f"""
        Generated by `teleop arbitration-eval --docs docs` (teleop/arbitration_eval.py): every scenario runs
        offline once per mode; `fixed_half` and the windowed oracle (the best constant co-pilot weight per
        {ORACLE_WINDOW_S:g} s window, chosen knowing X_ref) come from the same runs' signals, computed as they
        always were. x-axis RMSE of the final command X_sc against X_ref, mm. `consensus` never reads the
        target (common/consensus.py). **`ddpg` observes the closed-form per-step weight computed from the
        known target X_ref** (the paper's premise): it is shown for comparison, not as something a real
        deployment can run. `unknown_target` is the earlier target-free mode (the smoother of two sources).
        Goals with three or more sources: `consensus` ≤ 0.5× fixed_half and ≤ 2× the oracle. Tuning used
        triple_pilot seeds 101–106 and the tuning part of the human gestures only.
        """
    md = [" ".join(intro.split()), ""]
    findings = []
    for name in SETS:
        per_mode = {mode: rows.get(f"{name}/{mode}") for mode in MODES}
        if per_mode["consensus"] is None:
            continue
        cons = per_mode["consensus"]
        groups: dict[str, list[str]] = {}
        for label in cons:
            groups.setdefault(_group(label), []).append(label)
        header = ["scenario", "sources", "consensus", "ddpg (reads X_ref)", "unknown_target", "fixed_half"]
        header += ["oracle", "consensus / fixed_half", "consensus / oracle", "goals met"]
        table = []
        for g, labels in groups.items():
            f = [cons[k] for k in labels]
            fin = [x["final"] for x in f]
            r_half = [x["final"] / x["fixed_half"] for x in f]
            r_or = [x["final"] / x["oracle"] for x in f]
            v = [verdict(x) for x in f]
            met = "no goal (two sources)" if v[0] is None else f"{sum(bool(x) for x in v)}/{len(v)}"
            other = {
                mode: _mm([per_mode[mode][k]["final"] for k in labels]) if per_mode[mode] else "–"
                for mode in ("ddpg", "unknown_target")
            }
            table.append(
                [
                    g,
                    str(f[0]["sources"]),
                    _mm(fin),
                    other["ddpg"],
                    other["unknown_target"],
                    _mm([x["fixed_half"] for x in f]),
                    _mm([x["oracle"] for x in f]),
                    f"{np.mean(r_half):.2f} (max {max(r_half):.2f})",
                    f"{np.mean(r_or):.2f} (max {max(r_or):.2f})",
                    met,
                ]
            )
        md += [f"### {SET_TITLES[name]}", "", _table(header, table), ""]
        judged = {k: verdict(x) for k, x in cons.items() if verdict(x) is not None}
        if judged:
            miss = [k for k, ok in judged.items() if not ok]
            worst = max(judged, key=lambda k: cons[k]["final"] / cons[k]["oracle"])
            findings.append(
                f"- {SET_TITLES[name]}: `consensus` meets both goals on {len(judged) - len(miss)} of "
                f"{len(judged)} scenarios with three or more sources"
                + (f" (misses: {', '.join(miss)})" if miss else "")
                + f"; its worst ratio to the oracle is {cons[worst]['final'] / cons[worst]['oracle']:.2f} "
                f"({worst})."
            )
    dual = {k: x for k, x in rows.get("shipped/consensus", {}).items() if x["sources"] < 3}
    if dual:
        r = [x["final"] / x["fixed_half"] for x in dual.values()]
        findings.append(
            f"- Two sources (dual pilot): `consensus` is {np.mean(r):.2f}× fixed_half on average "
            f"(range {min(r):.2f}–{max(r):.2f}); with one master operator and the co-pilot, agreement cannot "
            "say which of two smooth commands errs, and only the roughness cue is left."
        )
    md += ["### Findings", "", *findings, ""]
    return "\n".join(md)


def write_section(rows: dict, docs: Path) -> None:
    from teleop.report import update_section

    update_section(docs / "results.md", SECTION, f"{SECTION_TITLE}\n\n{section(rows)}")


# ---------------------------------------------------------------- the command


def cmd_arbitration_eval(args: argparse.Namespace) -> int:
    out = Path(args.out)
    rows = {}
    for name in args.sets:
        for mode in args.modes:
            rows[f"{name}/{mode}"] = evaluate(name, mode, out, jobs=args.jobs)
            for label, f in rows[f"{name}/{mode}"].items():
                log.info(
                    "%s %s %s: final %.2f mm, fixed_half %.2f, oracle %.2f, %s",
                    name,
                    mode,
                    label,
                    1e3 * f["final"],
                    1e3 * f["fixed_half"],
                    1e3 * f["oracle"],
                    {True: "meets", False: "misses", None: "no goal"}[verdict(f)]
                    if mode == "consensus"
                    else "",
                )
    out.mkdir(parents=True, exist_ok=True)
    (out / "arbitration_eval.json").write_text(json.dumps(rows, indent=1) + "\n")
    if args.docs:
        write_section(rows, Path(args.docs))
        log.info("wrote %s (section %s)", Path(args.docs) / "results.md", SECTION)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("arbitration-eval", help="target-free arbitration on every evaluation set")
    p.add_argument("--out", default="runs/arbitration_eval")
    p.add_argument("--docs", default=None, help="also write the section of DOCS/results.md")
    p.add_argument("--sets", nargs="+", default=list(SETS), choices=[*SETS, "synthetic_tune"])
    p.add_argument("--modes", nargs="+", default=list(MODES))
    p.add_argument("--jobs", type=int, default=2)
    p.set_defaults(func=cmd_arbitration_eval)
