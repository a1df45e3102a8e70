"""`teleop estop`: raise (or reset) the emergency stop of a running system from any machine.

An operator's stop button: publishes a latched `EmergencyStop` on `teleop/<run>/estop` as one of the
station roles (under the secure profile the ACL lets every role publish there). The slave holds until a
reset (`--reset`) arrives; the reset is explicit, never a timeout. The command succeeds (exit 0) only when a
slave's own state reports the stop (or the reset) as latched; otherwise it says what it knows and exits 1.
"""

from __future__ import annotations

import enum
import logging
import threading
import time

from common import keys
from common.inbox import stamp_and_encode
from common.messages import EmergencyStop, Rejected, SlaveState, decode
from common.zenoh_net import DEFAULT_ROUTER, client_config, secure_client_config

log = logging.getLogger(__name__)

CONFIRM_TIMEOUT_S = 1.0
"""How long `teleop estop` waits for a slave state reporting the latch, after sending."""


class Outcome(enum.Enum):
    """What `send_estop` knows after sending."""

    CONFIRMED = "confirmed"  # a slave's state reports the stop (or the reset) as latched
    UNCONFIRMED = "unconfirmed"  # some station subscribes, but no slave state confirmed it in time
    UNHEARD = "unheard"  # no station of the run subscribes (wrong run id or router, or the system is down)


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
    confirm_timeout_s: float = CONFIRM_TIMEOUT_S,
) -> tuple[Outcome, str | None]:
    """Publish the stop (or the reset) a few times, 50 ms apart (each is idempotent), then wait up to
    `confirm_timeout_s` after the last for a slave state (`SlaveState.estop_engaged`, read straight from
    Zenoh: the delay is injected at the receiving station) reporting the latch as asked. A state reports the
    slave's latch as it is, so one sent before the stop arrived is true too (an engaged slave is stopped):
    no clocks are compared. Returns the outcome and the confirming slave's station id. Zenoh's matching status
    (through the router, within `match_timeout_s`) tells an unheard stop from an unconfirmed one."""
    import zenoh

    conf = secure_client_config(secure_dir, role, router) if secure_dir else client_config(router)
    confirmed = threading.Event()
    by: list[str] = []

    def on_state(sample: zenoh.Sample) -> None:
        try:
            st = decode(sample.payload.to_bytes(), SlaveState)
        except Rejected:
            return
        if st.estop_engaged is engaged:  # None (a slave that does not report it) never confirms
            by.append(st.station)
            confirmed.set()

    with zenoh.open(conf) as session:
        pub = session.declare_publisher(keys.estop(run_id), congestion_control=zenoh.CongestionControl.BLOCK)
        # Under the secure profile only the master and co-pilot roles may read slave states: the slave's own
        # stop stays unconfirmed.
        states = session.declare_subscriber(keys.slave_states(run_id), on_state)
        deadline = time.monotonic() + match_timeout_s
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        matched = pub.matching_status.matching
        epoch = time.time_ns()
        for seq in range(repeats):
            msg = EmergencyStop(station=role, epoch=epoch, seq=seq, send_ns=0, engaged=engaged, reason=reason)
            pub.put(stamp_and_encode(msg, time.time_ns()))
            time.sleep(0.05)
        confirmed.wait(confirm_timeout_s if matched else 0.0)
        states.undeclare()
    log.info(
        "emergency stop %s sent on %s as %s", "ENGAGED" if engaged else "reset", keys.estop(run_id), role
    )
    if confirmed.is_set():
        return Outcome.CONFIRMED, by[0]
    return (Outcome.UNCONFIRMED if matched else Outcome.UNHEARD), None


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

    what = "emergency stop" if not args.reset else "emergency stop reset"
    outcome, slave = send_estop(
        args.router,
        args.run_id,
        engaged=not args.reset,
        role=args.role,
        reason=args.reason,
        secure_dir=args.secure,
    )
    if outcome is Outcome.CONFIRMED:
        log.info("%s confirmed by slave %s", what, slave)
        return 0
    if outcome is Outcome.UNCONFIRMED:
        print(
            f"teleop: {what} sent on {keys.estop(args.run_id)}, but no slave confirmed it within "
            f"{CONFIRM_TIMEOUT_S:g} s "
            "(is the slave running? under --secure only --as master or copilot may read the slave's state)",
            file=sys.stderr,
        )
        return 1
    print(
        f"teleop: no station subscribes to {keys.estop(args.run_id)} through {args.router}: "
        "check the run id and the router (sent anyway)",
        file=sys.stderr,
    )
    return 1
