"""The `teleop` command: run, measure and inspect multi-pilot teleoperation (DESIGN.md §7)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

log = logging.getLogger("teleop")


def _fail(msg: str, code: int = 2) -> int:
    print(f"teleop: {msg}", file=sys.stderr)
    return code


def _load(path: str):
    from common.scenario import load_scenario

    return load_scenario(path)


def write_metrics(run_dir: Path) -> dict:
    """(Re)compute RUN_DIR/metrics.json from the stations' signals."""
    from common.metrics import compute_metrics
    from common.signals import read_signals

    metrics = compute_metrics(read_signals(run_dir))
    (run_dir / "metrics.json").write_text(
        json.dumps(metrics, indent=2, sort_keys=False, allow_nan=False) + "\n"
    )
    return metrics


def _metrics_or_fail(run_dir: Path, code: int) -> dict | int:
    """`write_metrics`, or the exit code after a one-line reason when the run cannot be measured."""
    try:
        return write_metrics(run_dir)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        return _fail(f"cannot compute metrics for {run_dir}: {exc}", code)


def finish_recording(run_dir: Path) -> Path | None:
    """Merge the stations' recordings into RUN_DIR/recording.rrd and verify it."""
    from common.rerun_log import merge_recordings, verify_recording

    parts = sorted((run_dir / "rerun").glob("*.rrd"))
    if not parts:
        return None
    out = merge_recordings(parts, run_dir / "recording.rrd")
    verify_recording(out)
    return out


def summary(m: dict) -> str:
    """A short table of the run's RMSEs and measured delays."""
    rx, r3, d = m["rmse_x"], m["rmse_3d"], m["delay"]

    def f(v, scale=1e3, unit="mm"):
        return "   n/a" if v is None else f"{v * scale:7.2f} {unit}"

    rows = [
        f"run {m['scenario']} ({m['mode']}, {m['duration_s']:.1f} s, {m['steps']} slave ticks)",
        f"  {'RMSE':<28}{'x':>10}{'3-D':>12}",
    ]
    for k in rx:
        rows.append(f"  {k:<28}{f(rx[k]):>10}{f(r3[k]):>12}")
    rows.append(
        f"  {'baseline final_vs_ref_x':<28}"
        + ", ".join(f"{k} {f(v).strip()}" for k, v in m["baselines"]["final_vs_ref_x"].items())
    )
    rows.append(
        f"  delay forward  configured {d['configured_forward_s']:.3f} s, measured p50 "
        f"{f(d['measured_forward_s_p50'], 1e3, 'ms')} p99 {f(d['measured_forward_s_p99'], 1e3, 'ms')}"
    )
    rows.append(
        f"  delay backward configured {d['configured_backward_s']:.3f} s, measured p50 "
        f"{f(d['measured_backward_s_p50'], 1e3, 'ms')} p99 {f(d['measured_backward_s_p99'], 1e3, 'ms')}"
    )
    fz = m["force"]
    direct = m["baselines"]["force_direct_reflection"]
    rows.append(
        f"  force ({fz['source']}) RMSE {f(fz['rmse_n'], 1, 'N')}; delayed direct reflection "
        f"{f(direct['rmse_n'], 1, 'N')}"
    )
    for name, lp in m["loop"].items():
        if lp:
            timing = "simulated time" if lp.get("simulated") else f"overrun {lp['overrun_ratio']:.3f}"
            rows.append(
                f"  loop {name:<8} {lp['rate_hz']:7.1f} Hz, {timing}, "
                f"step p50 {lp['step_us_p50']:.0f} us p99 {lp['step_us_p99']:.0f} us"
            )
    if m.get("engagement"):
        rows.append("  engaged  " + ", ".join(f"{k} {100 * v:.0f} %" for k, v in m["engagement"].items()))
    if m.get("has_target") is False:
        rows.append("  a free task ([task] target = false): nothing to compare with a target")
    if m["rejected"]:
        rows.append(f"  rejected {m['rejected']}")
    return "\n".join(rows)


def cmd_up(args) -> int:
    from common.scenario import ScenarioError
    from common.zenoh_net import DEFAULT_ROUTER, SECURE_ROUTER
    from teleop.launcher import LaunchError, launch

    try:
        s = _load(args.scenario)
    except ScenarioError as exc:
        return _fail(str(exc))
    out = Path(args.out)
    duration = args.duration if args.duration is not None else s.duration_s
    if duration <= s.warmup_s:
        return _fail(f"--duration {duration} must exceed the scenario's warmup_s {s.warmup_s}")
    run_id = args.run_id or f"{s.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    scen_copy = out / "scenario.toml"
    out.mkdir(parents=True, exist_ok=True)
    scen_copy.write_text(Path(args.scenario).read_text())
    env = {"TELEOP_VIEWER": "1"} if args.viewer else {}
    t = time.monotonic()
    try:
        launch(
            scen_copy,
            out,
            router=args.router or (SECURE_ROUTER if args.secure else DEFAULT_ROUTER),
            run_id=run_id,
            duration_s=duration,
            copilot_enabled=s.copilot.enabled,
            extra_env=env,
            secure_dir=Path(args.secure) if args.secure else None,
        )
    except LaunchError as exc:
        return _fail(str(exc), 1)
    except KeyboardInterrupt:
        return _fail("interrupted", 130)
    log.info("stations finished in %.1f s", time.monotonic() - t)
    rec = finish_recording(out)
    m = _metrics_or_fail(out, 1)
    if isinstance(m, int):
        return m
    print(summary(m))
    if rec:
        viewer = Path(sys.executable).parent / "rerun"
        print(f"  recording {rec}  (open with: {viewer if viewer.exists() else 'rerun'} {rec})")
    print(f"  metrics   {out / 'metrics.json'}")
    return 0


def cmd_experiment(args) -> int:
    import msgspec

    from common.scenario import ScenarioError, scenario_from_dict
    from teleop.offline import LiveRecordingError, run_offline

    live_recording = None
    try:
        if Path(args.scenario).is_dir():  # a live run's folder: replay it with the samples it recorded
            from common.signals import read_signals

            live_recording = Path(args.scenario)
            meta = read_signals(live_recording)["master"].meta
            s = scenario_from_dict(meta["scenario"], name=meta["scenario"]["name"])
        else:
            s = _load(args.scenario)
    except ScenarioError as exc:
        return _fail(str(exc))
    except (OSError, KeyError, ValueError) as exc:
        return _fail(f"{args.scenario}: not a run folder with the master's signals ({exc})")
    if live_recording is not None and (args.seed is not None or args.duration is not None):
        return _fail("a live run replays as it ran: --seed and --duration do not apply to a run folder")
    try:
        if args.seed is not None:
            s = msgspec.structs.replace(s, seed=args.seed)
        if args.duration is not None:
            s = msgspec.structs.replace(s, duration_s=args.duration)
    except (ScenarioError, ValueError) as exc:
        return _fail(str(exc))
    if s.duration_s <= s.warmup_s:
        return _fail(f"duration {s.duration_s} must exceed the scenario's warmup_s {s.warmup_s}")
    out = Path(args.out)
    try:
        facts = run_offline(s, out, rerun=not args.no_rerun, live_recording=live_recording)
    except LiveRecordingError as exc:
        return _fail(str(exc))
    rec = finish_recording(out) if not args.no_rerun else None
    m = _metrics_or_fail(out, 1)
    if isinstance(m, int):
        return m
    if not args.no_plots:
        from teleop.plots import plot_run

        plot_run(out)  # x-direction profiles (paper Figs. 2–5) as PNGs
    print(summary(m))
    print(
        f"  offline: {facts['simulated_s']:.1f} s simulated in {facts['wall_s']:.2f} s "
        f"({facts['realtime_factor']:.0f}x real time)"
    )
    if rec:
        print(f"  recording {rec}")
    print(f"  metrics   {out / 'metrics.json'}")
    return 0


def cmd_metrics(args) -> int:
    run_dir = Path(args.run_dir)
    if not (run_dir / "signals").is_dir():
        return _fail(f"{run_dir} holds no signals/ folder; is it a run folder?")
    m = _metrics_or_fail(run_dir, 2)
    if isinstance(m, int):
        return m
    print(summary(m))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleop", description=__doc__)
    p.add_argument("--log-level", default="INFO")
    sub = p.add_subparsers(dest="command", required=True)

    up = sub.add_parser("up", help="distributed run: router + three station processes on this machine")
    up.add_argument("scenario")
    up.add_argument("--out", required=True)
    up.add_argument("--duration", type=float, default=None, help="seconds (default: the scenario's)")
    up.add_argument("--router", default=None, help="router endpoint to start (default tcp/127.0.0.1:7447)")
    up.add_argument("--run-id", default=None)
    up.add_argument("--viewer", action="store_true", help="also stream to a live Rerun viewer")
    up.add_argument(
        "--secure",
        metavar="DIR",
        default=None,
        help="secure profile (`teleop certs --out DIR`): TLS, mutual auth, usrpwd, ACL on tls/127.0.0.1:7447",
    )
    up.set_defaults(func=cmd_up)

    ex = sub.add_parser("experiment", help="offline run: one process, simulated time, deterministic")
    ex.add_argument("scenario", help="a scenario file, or a live run's folder to replay its pilots' samples")
    ex.add_argument("--out", required=True)
    ex.add_argument("--seed", type=int, default=None)
    ex.add_argument("--duration", type=float, default=None)
    ex.add_argument("--no-rerun", action="store_true")
    ex.add_argument("--no-plots", action="store_true", help="skip the profile PNGs")
    ex.set_defaults(func=cmd_experiment)

    me = sub.add_parser("metrics", help="(re)compute RUN_DIR/metrics.json from its signals")
    me.add_argument("run_dir")
    me.set_defaults(func=cmd_metrics)

    from teleop import bench  # performance: bench

    bench.register(sub)

    from teleop import estop  # safety: an operator's stop button

    estop.register(sub)

    from teleop import learning_cli  # learning: train, plots, report

    learning_cli.register(sub)

    from teleop import force_eval  # force estimation: force-eval, force-report

    force_eval.register(sub)

    from teleop import certs  # security: certs

    certs.register(sub)

    from teleop import snapshot  # inspection: the recording in Rerun's web viewer

    snapshot.register(sub)

    from teleop import human_motion  # evaluation data: recorded human motion (GunPoint TRAIN)

    human_motion.register(sub)

    from teleop import restoration_eval  # restoration over the evaluation sets

    restoration_eval.register(sub)

    from teleop import arbitration_eval  # target-free arbitration over the evaluation sets

    arbitration_eval.register(sub)

    from teleop import console_snapshot  # inspection: the live console, driven by a script

    console_snapshot.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level.upper(), logging.INFO),
        format="%(asctime)s [teleop] %(levelname)s %(name)s: %(message)s",
    )
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
