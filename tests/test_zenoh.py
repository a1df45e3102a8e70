"""Two client sessions through a Python router on its own port, scouting off."""

import contextlib
import threading
import time

import zenoh

from common import keys
from common.messages import MasterCommand, decode, encode
from common.zenoh_net import client_config, free_tcp_endpoint, router_config


def test_two_sessions_through_a_router():
    ep = free_tcp_endpoint()
    with zenoh.open(router_config(ep)):
        with zenoh.open(client_config(ep)) as a, zenoh.open(client_config(ep)) as b:
            got, done = [], threading.Event()

            def on_sample(sample):
                got.append(decode(sample.payload.to_bytes(), MasterCommand))
                if len(got) == 20:
                    done.set()

            sub = b.declare_subscriber(keys.master_commands("ztest"), on_sample)
            alive = []
            tok_sub = b.liveliness().declare_subscriber(
                keys.alive_all("ztest"),
                lambda s: alive.append(
                    (str(s.key_expr), "PUT" if s.kind == zenoh.SampleKind.PUT else "DELETE")
                ),
                history=True,
            )
            token = a.liveliness().declare_token(keys.alive("ztest", "master", "master"))
            # BLOCK: the default (DROP) loses messages on a loaded machine, and this checks delivery
            pub = a.declare_publisher(
                keys.master_command("ztest"), express=True, congestion_control=zenoh.CongestionControl.BLOCK
            )
            time.sleep(0.3)  # let the subscription propagate through the router
            for i in range(20):
                pub.put(
                    encode(
                        MasterCommand(
                            station="master",
                            epoch=1,
                            seq=i,
                            send_ns=time.time_ns(),
                            state_m=[[0.0] * 3] * 3,
                            n_operators=2,
                        )
                    )
                )
            assert done.wait(5.0), f"only {len(got)} of 20 messages arrived"
            assert [m.seq for m in got] == list(range(20))
            token.undeclare()
            time.sleep(0.3)
            assert (keys.alive("ztest", "master", "master"), "PUT") in alive
            assert (keys.alive("ztest", "master", "master"), "DELETE") in alive
            sub.undeclare()
            tok_sub.undeclare()


def test_session_configs():
    c = client_config("tcp/10.0.0.1:7447")
    assert c.get_json("mode") == '"client"'
    assert c.get_json("scouting/multicast/enabled") == "false"
    assert c.get_json("scouting/gossip/enabled") == "false"
    assert c.get_json("connect/endpoints") == '["tcp/10.0.0.1:7447"]'
    r = router_config("tcp/127.0.0.1:7999")
    assert r.get_json("mode") == '"router"' and r.get_json("listen/endpoints") == '["tcp/127.0.0.1:7999"]'
    assert r.get_json("scouting/multicast/enabled") == "false"


def test_payloads_above_the_zenoh_cap_are_not_delivered_and_oversized_ones_are_rejected():
    """The receive cap in the session configs (MAX_MESSAGE_BYTES): a put above it never reaches the
    subscriber; one above MAX_PAYLOAD_BYTES but under the cap arrives and the decoder rejects it as
    "oversized". The publisher uses Zenoh's defaults (an intruder need not use our config)."""
    from common.inbox import Inbox
    from common.link import LinkConfig
    from common.messages import MAX_PAYLOAD_BYTES
    from common.signals import SignalLog
    from common.zenoh_net import MAX_MESSAGE_BYTES

    assert MAX_PAYLOAD_BYTES < MAX_MESSAGE_BYTES
    ep = free_tcp_endpoint()
    intruder = zenoh.Config()
    intruder.insert_json5("mode", '"client"')
    intruder.insert_json5("connect/endpoints", f'["{ep}"]')
    intruder.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(router_config(ep)):
        with zenoh.open(client_config(ep)) as rx, zenoh.open(intruder) as tx:
            sizes, last = [], threading.Event()
            log = SignalLog("slave")
            inbox = Inbox("master", MasterCommand, LinkConfig(), log, {"master"})

            def on_sample(sample):
                payload = sample.payload.to_bytes()
                sizes.append(len(payload))
                inbox.push_payload(payload, time.time_ns())
                if len(payload) == 1:
                    last.set()

            sub = rx.declare_subscriber(keys.master_commands("zcap"), on_sample)
            time.sleep(0.3)
            sent = [
                MAX_PAYLOAD_BYTES + 1,
                2 * MAX_PAYLOAD_BYTES,
                MAX_MESSAGE_BYTES + 1,
                4 * MAX_MESSAGE_BYTES,
                1,
            ]
            for n in sent:
                tx.put(keys.master_command("zcap"), bytes(n))
                time.sleep(0.05)
            assert last.wait(5.0), sizes
            sub.undeclare()
    print(f"\n[zenoh cap] sent {sent} bytes, delivered {sizes}, rejected {dict(log.rejected)}")
    assert sizes == [MAX_PAYLOAD_BYTES + 1, 2 * MAX_PAYLOAD_BYTES, 1]
    assert log.rejected["oversized"] == 2, log.rejected
    assert inbox.pop_ready(time.time_ns()) == []


@contextlib.contextmanager
def stand_in_slave(session: zenoh.Session, run_id: str):
    """A slave's e-stop side on `session`: it records the e-stops it hears and, while `mirror[0]`, latches
    them into the `estop_engaged` of the state it publishes every 10 ms. Yields (got, mirror)."""
    from common.inbox import stamp_and_encode
    from common.messages import EmergencyStop, SlaveState

    got, latched, mirror = [], [False], [True]
    state_pub = session.declare_publisher(keys.slave_state(run_id))

    def on_estop(sample) -> None:
        msg = decode(sample.payload.to_bytes(), EmergencyStop)
        got.append(msg)
        if mirror[0]:
            latched[0] = msg.engaged

    def publish_states() -> None:
        seq = 0
        while not stop.is_set():
            st = SlaveState(
                station="slave", epoch=1, seq=seq, send_ns=0, ee_pos_m=[0.0] * 3, ee_vel_m_s=[0.0] * 3,
                force_n=[0.0] * 3, joint_pos_rad=[0.0] * 7, estop_engaged=latched[0],
            )  # fmt: skip
            state_pub.put(stamp_and_encode(st, time.time_ns()))
            seq += 1
            time.sleep(0.01)

    sub = session.declare_subscriber(keys.estop(run_id), on_estop)
    stop = threading.Event()
    states = threading.Thread(target=publish_states)
    states.start()
    try:
        yield got, mirror
    finally:
        stop.set()
        states.join()
        time.sleep(0.3)
        sub.undeclare()


def test_teleop_estop_command_succeeds_only_when_a_slave_confirms_the_latch():
    """`teleop estop` publishes a latched stop and its reset; it exits 0 only when a slave's state reports
    the latch as asked (here a stand-in slave that mirrors the e-stop it hears into its state, and one that
    ignores it), and 1 with the reason when the stop is unconfirmed or unheard."""
    import subprocess
    import sys
    from pathlib import Path

    ep = free_tcp_endpoint()
    root = Path(__file__).resolve().parent.parent

    def estop(run_id: str, *extra: str) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "teleop.cli", "estop", "--run-id", run_id, "--router", ep, *extra]
        return subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=60)

    with zenoh.open(router_config(ep)), zenoh.open(client_config(ep)) as slave:
        with stand_in_slave(slave, "estop-test") as (got, mirror):
            for extra in (["--as", "copilot"], ["--as", "copilot", "--reset"]):
                res = estop("estop-test", *extra)
                assert res.returncode == 0, res.stderr
            assert "confirmed by slave slave" in estop("estop-test").stderr  # engaged again, as master
            mirror[0] = False  # a slave that does not latch: the stop is heard but not confirmed
            res = estop("estop-test", "--reset")
            assert res.returncode == 1 and "no slave confirmed it within 1 s" in res.stderr, res.stderr
        # No subscriber of that run: the stop is not known to be heard, and the command says so.
        res = estop("no-such-run")
        assert res.returncode == 1 and "no station subscribes to teleop/no-such-run/estop" in res.stderr
    assert [m.engaged for m in got] == [True] * 3 + [False] * 3 + [True] * 3 + [False] * 3
    assert [m.station for m in got] == ["copilot"] * 6 + ["master"] * 6
