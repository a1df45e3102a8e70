"""`python -m master_station --scenario F [--router EP] [--secure DIR] [--out DIR] [--run-id ID]`
[--t0-ns T].
"""

from __future__ import annotations

from common.assembly import master_deadmen, master_operators
from common.station_main import StationProcess
from master_station.config import MasterConfig
from master_station.station import MasterStation
from teleoperators.console.driver import start_console
from teleoperators.devices import DeviceError, Feeds, start_devices


def main(argv: list[str] | None = None) -> int:
    proc = StationProcess.from_argv("master", argv)
    s = proc.scenario
    station = MasterStation(
        MasterConfig.from_scenario(s),
        master_operators(s),
        t0_ns=0,
        epoch=proc.epoch,
        signals=proc.signals,
        viz=proc.viz,
        deadmen=master_deadmen(s),
    )
    # Without --t0-ns the master announces t0 once these stations are alive (DESIGN.md §1).
    required = {"slave", "copilot"} if s.copilot.enabled else {"slave"}
    console, feed = start_console(
        station,
        s,
        proc.run_dir,
        secure_dir=proc.args.secure,
    )
    try:
        devices = start_devices(station, s, list(s.masters))  # device pilots
    except DeviceError as exc:
        if console is not None:
            console.close()
        raise SystemExit(f"{proc.role}: {exc}") from None
    feed = Feeds(feed, devices) if devices is not None else feed
    try:
        with proc.open_session() as session:
            return proc.run(session, station, required_roles=required, feed=feed)
    finally:
        if console is not None:
            console.close()  # already closed by the run (its counts are in the signals); not if it failed


if __name__ == "__main__":
    raise SystemExit(main())
