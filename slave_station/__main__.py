"""`python -m slave_station --scenario F [--router EP] [--secure DIR] [--out DIR] [--run-id ID]`
[--t0-ns T] [--gui].
"""

from __future__ import annotations

from common.station_main import StationProcess
from slave_station.build import build_slave


def main(argv: list[str] | None = None) -> int:
    proc = StationProcess.from_argv("slave", argv)
    try:
        station = build_slave(
            proc.scenario, epoch=proc.epoch, signals=proc.signals, viz=proc.viz, gui=proc.args.gui
        )
    except ValueError as exc:
        raise SystemExit(f"slave: {exc}") from None
    try:
        with proc.open_session() as session:
            return proc.run(session, station)
    finally:
        station.robot.close()


if __name__ == "__main__":
    raise SystemExit(main())
