"""What every station process shares: command line, logging, run folder, and the run around the loop.

A station's `__main__` builds its station, opens the Zenoh session and calls `StationProcess.run`.
Flags may come from the environment (`TELEOP_ROUTER`, `TELEOP_OUT`, `TELEOP_RUN_ID`, `TELEOP_SECURE_DIR`),
which compose uses. `--secure DIR` switches the session to the secure profile (TLS, mutual authentication
with the station's certificate, usrpwd with its credentials; `common.zenoh_net.secure_client_config`).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from pathlib import Path

from common.assembly import station_inputs, station_outputs
from common.provenance import git_sha, package_versions
from common.rerun_log import RunLog
from common.runtime import StationRuntime, install_stop_handlers
from common.scenario import Scenario, ScenarioError, load_scenario
from common.signals import SignalLog, remove_segments, write_signals
from common.zenoh_net import DEFAULT_ROUTER, SecurityConfigError, client_config, secure_client_config

log = logging.getLogger(__name__)


def setup_logging(prefix: str, level: str = "INFO") -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s {prefix} %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def station_parser(role: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m {role}_station", description=f"The {role} station process.")
    p.add_argument("--scenario", default=os.environ.get("TELEOP_SCENARIO"), help="scenario TOML file")
    p.add_argument(
        "--router", default=os.environ.get("TELEOP_ROUTER", DEFAULT_ROUTER), help="Zenoh router endpoint"
    )
    p.add_argument("--out", default=os.environ.get("TELEOP_OUT", "runs/latest"), help="run folder")
    p.add_argument(
        "--secure",
        metavar="DIR",
        default=os.environ.get("TELEOP_SECURE_DIR") or None,
        help="secure profile: certs folder from `teleop certs` (env TELEOP_SECURE_DIR); router must be tls/",
    )
    p.add_argument(
        "--run-id", default=os.environ.get("TELEOP_RUN_ID", "run"), help="run id (key space, recording id)"
    )
    p.add_argument(
        "--t0-ns", type=int, default=None, help="shared start instant (time.time_ns); else announced"
    )
    dur = os.environ.get("TELEOP_DURATION")
    p.add_argument(
        "--duration",
        type=float,
        default=float(dur) if dur else None,
        help="override the scenario's duration_s (env TELEOP_DURATION)",
    )
    p.add_argument("--gui", action="store_true", help="slave only: PyBullet GUI instead of DIRECT")
    p.add_argument("--no-rerun", action="store_true", help="do not write a Rerun recording")
    p.add_argument("--log-level", default=os.environ.get("TELEOP_LOG_LEVEL", "INFO"))
    return p


class StationProcess:
    """Parsed flags, scenario, signal log and recording of one station process."""

    def __init__(self, role: str, args: argparse.Namespace) -> None:
        self.role = role
        self.args = args
        self.station_id = role
        if not args.scenario:
            raise SystemExit(f"{role}: --scenario (or TELEOP_SCENARIO) is required")
        try:
            self.scenario: Scenario = load_scenario(args.scenario)
        except ScenarioError as exc:
            raise SystemExit(f"{role}: {exc}") from None
        if args.duration is not None:
            import msgspec

            self.scenario = msgspec.structs.replace(self.scenario, duration_s=float(args.duration))
        self.run_dir = Path(args.out)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.run_id = args.run_id
        self.epoch = time.time_ns()  # boot epoch: new at every process start
        self.signals = SignalLog(
            self.station_id, meta=run_meta(self.scenario, role, self.run_id, "distributed")
        )
        self.signals.meta["epoch"] = self.epoch
        path = None if args.no_rerun else self.run_dir / "rerun" / f"{self.station_id}.rrd"
        # `teleop up --viewer` sets TELEOP_VIEWER: spawn (or join) a native viewer when there is a screen,
        # else the slave serves a web viewer; the file is written either way.
        live = os.environ.get("TELEOP_VIEWER") == "1"
        has_screen = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
        # Worker mode: Rerun runs in a child process started here, before the loop (and Zenoh) start, so
        # the loop thread only buffers and never pays a flush's 4-8 ms nor shares the GIL with Rerun.
        self.viz = RunLog(
            self.run_id,
            self.station_id,
            path,
            spawn_viewer=live and has_screen,
            serve=live and not has_screen and role == "slave",
            worker=True,
        )

    @classmethod
    def from_argv(cls, role: str, argv: list[str] | None = None) -> StationProcess:
        args = station_parser(role).parse_args(argv)
        setup_logging(f"[{role}]", args.log_level)
        return cls(role, args)

    def zenoh_config(self):
        """The session's config: plain client, or the secure profile with this station's identity."""
        if not self.args.secure:
            return client_config(self.args.router)
        try:
            return secure_client_config(self.args.secure, self.role, self.args.router)
        except SecurityConfigError as exc:
            raise SystemExit(f"{self.role}: {exc}") from None

    def open_session(self):
        """Open the Zenoh session; exit non-zero with the reason when it cannot be opened."""
        import zenoh

        conf = self.zenoh_config()
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            how = f"secure profile {self.args.secure}" if self.args.secure else "plain TCP"
            msg = f"{self.role}: cannot reach the router {self.args.router} ({how}): {exc}"
            raise SystemExit(msg) from None

    def run(self, session, station, required_roles: set[str] | None = None, feed=None) -> int:
        """Run the station's loop on an open session; write signals and close the recording. `feed`: the
        live pilots' hand-over around each step (`teleoperators.console.driver.LiveFeed`)."""
        stop = threading.Event()
        install_stop_handlers(stop)
        s = self.scenario
        rt = StationRuntime(
            session,
            station,
            run_id=self.run_id,
            station_id=self.station_id,
            inputs=station_inputs(self.role, s, self.run_id, self.signals),
            outputs=station_outputs(self.role, self.run_id),
            signals=self.signals,
            control_dt_s=s.control_dt_s,
            duration_s=s.duration_s,
            t0_ns=self.args.t0_ns,
            required_roles=required_roles,
            stop=stop,
            on_start=self.viz.set_t0_ns,
            run_dir=self.run_dir,
            feed=feed,
        )
        try:
            stats = rt.run()
        finally:
            rt.close()
            # Beside the station's own peak_rss_mb (teleop.bench reports both); read before the close,
            # while the worker still runs, and before the signals are written.
            self.signals.meta["rerun_worker_peak_rss_mb"] = self.viz.worker_peak_rss_mb()
            if feed is not None:  # live pilots: the console stops, its counts go with the signals
                self.signals.meta.update(feed.close())
            out = write_signals(self.signals, self.run_dir)
            remove_segments(self.run_dir, self.station_id)  # the complete file supersedes them
            try:
                self.viz.close()
            except RuntimeError as exc:  # the worker died: the run's signals are whole, the recording is not
                log.error("%s", exc)
        log.info("done: %d ticks, %d overruns; signals in %s", stats.ticks, stats.overruns, out)
        return 0


def run_meta(s: Scenario, role: str, run_id: str, mode: str) -> dict:
    return {
        "role": role,
        "run_id": run_id,
        "mode": mode,
        "scenario": s.to_dict(),
        "control_dt_s": s.control_dt_s,
        "git_sha": git_sha(),
        "packages": package_versions(),
    }
