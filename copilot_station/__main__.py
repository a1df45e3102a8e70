"""`python -m copilot_station --scenario F [--router EP] [--secure DIR] [--out DIR] [--run-id ID]`
[--t0-ns T].
"""

from __future__ import annotations

import logging

from common.assembly import copilot_deadmen, copilot_operators
from common.station_main import StationProcess
from copilot_station.config import CopilotConfig
from copilot_station.station import CopilotStation
from teleoperators.console.driver import start_console
from teleoperators.devices import DeviceError, Feeds, start_devices


def main(argv: list[str] | None = None) -> int:
    proc = StationProcess.from_argv("copilot", argv)
    s = proc.scenario
    if not s.copilot.enabled:
        logging.getLogger(__name__).info("the scenario disables the co-pilot; nothing to do")
        return 0
    station = CopilotStation(
        CopilotConfig.from_scenario(s),
        copilot_operators(s),
        t0_ns=0,
        epoch=proc.epoch,
        signals=proc.signals,
        viz=proc.viz,
        deadmen=copilot_deadmen(s),
    )
    console, feed = start_console(
        station,
        s,
        proc.run_dir,
        port_offset=1,
        secure_dir=proc.args.secure,
    )  # a live co-pilot: its browser console, beside the robot
    try:
        devices = start_devices(station, s, [s.copilot] * len(station.operators))  # device pilots
    except DeviceError as exc:
        if console is not None:
            console.close()
        raise SystemExit(f"{proc.role}: {exc}") from None
    feed = Feeds(feed, devices) if devices is not None else feed
    try:
        with proc.open_session() as session:
            return proc.run(session, station, feed=feed)
    finally:
        if console is not None:
            console.close()


if __name__ == "__main__":
    raise SystemExit(main())
