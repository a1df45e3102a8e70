"""`python -m teleop.router --listen EP`: a Zenoh router (a Python session in router mode) for one machine."""

from __future__ import annotations

import argparse
import logging
import signal
import threading

import zenoh

from common.zenoh_net import DEFAULT_ROUTER, router_config

log = logging.getLogger("teleop.router")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m teleop.router")
    p.add_argument("--listen", default=DEFAULT_ROUTER, help="endpoint to listen on")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s [router] %(levelname)s: %(message)s")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(router_config(args.listen)):
        log.info("Zenoh router listening on %s", args.listen)
        stop.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
