"""The learning work's subcommands: `teleop train`, `teleop plots RUN_DIR`, `teleop report`."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_plots(args: argparse.Namespace) -> int:
    from teleop.plots import plot_run

    run_dir = Path(args.run_dir)
    if not (run_dir / "signals").is_dir():
        print(f"teleop: {run_dir} holds no signals/ folder; is it a run folder?")
        return 2
    for p in plot_run(run_dir):
        print(p)
    return 0


def register(subparsers) -> None:
    from teleop import report, train

    train.register(subparsers)
    report.register(subparsers)
    pl = subparsers.add_parser("plots", help="x-direction profile PNGs of a run (paper Figs. 2–5)")
    pl.add_argument("run_dir")
    pl.set_defaults(func=cmd_plots)
