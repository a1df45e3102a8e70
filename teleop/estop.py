"""`teleop estop`: raise (or reset) the emergency stop of a running system from any machine.

An operator's stop button: publishes a latched `EmergencyStop` on `teleop/<run>/estop` as one of the
station roles (under the secure profile the ACL lets every role publish there). The slave holds until a
reset (`--reset`) arrives; the reset is explicit, never a timeout.
"""

from __future__ import annotations

import logging
import time

from common import keys
from common.inbox import stamp_and_encode
from common.messages import EmergencyStop
from common.zenoh_net import DEFAULT_ROUTER, client_config, secure_client_config

log = logging.getLogger(__name__)


def send_estop(
    router: str,
    run_id: str,
    *,
    engaged: bool,
    role: str = "master",
    reason: str = "",
    secure_dir: str | None = None,
    repeats: int = 3,
    match_timeout_s: float = 2.0,
) -> bool:
    """Publish the stop (or the reset) a few times, 50 ms apart (each is idempotent). Returns whether any
    subscriber matched the key within `match_timeout_s` (Zenoh's matching status, through the router).
    True means some station of the run subscribes (every role does), not that the slave heard it; False
    means none does (wrong run id or router, or the system is down)."""
    import zenoh

    conf = secure_client_config(secure_dir, role, router) if secure_dir else client_config(router)
    with zenoh.open(conf) as session:
        pub = session.declare_publisher(keys.estop(run_id), congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + match_timeout_s
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        matched = pub.matching_status.matching
        epoch = time.time_ns()
        for seq in range(repeats):
            msg = EmergencyStop(station=role, epoch=epoch, seq=seq, send_ns=0, engaged=engaged, reason=reason)
            pub.put(stamp_and_encode(msg, time.time_ns()))
            time.sleep(0.05)
    log.info(
        "emergency stop %s sent on %s as %s", "ENGAGED" if engaged else "reset", keys.estop(run_id), role
    )
    return matched


def register(subparsers) -> None:
    p = subparsers.add_parser("estop", help="raise (or --reset) the latched emergency stop of a running run")
    p.add_argument("--run-id", required=True)
    p.add_argument("--router", default=DEFAULT_ROUTER)
    p.add_argument("--reset", action="store_true", help="release the stop (explicit reset)")
    p.add_argument("--as", dest="role", default="master", choices=["master", "copilot", "slave"])
    p.add_argument("--reason", default="operator stop button")
    p.add_argument("--secure", metavar="DIR", default=None, help="the secure profile's certs folder")
    p.set_defaults(func=cmd_estop)


def cmd_estop(args) -> int:
    import sys

    heard = send_estop(
        args.router,
        args.run_id,
        engaged=not args.reset,
        role=args.role,
        reason=args.reason,
        secure_dir=args.secure,
    )
    if not heard:
        print(
            f"teleop: no station subscribes to {keys.estop(args.run_id)} through {args.router}: "
            "check the run id and the router (sent anyway)",
            file=sys.stderr,
        )
        return 1
    return 0
