"""Processes the benchmark starts: a publisher, a receiver, and a bare loop (`python -m teleop.bench_peer`).

- `pub`: publishes at a fixed rate, alternating blocks of raw timestamps (8 bytes) on the raw key and our
  stamped `MasterCommand`s on the station key, so both paths are measured interleaved in the same run.
- `recv`: a raw Zenoh subscriber (latency = callback time − timestamp) beside a StationRuntime whose one
  inbox has a link of `--delay` (latency = the instant our link hands the message to the station − send_ns),
  exactly the path a station's input takes; each payload's arrival (the callback's stamp) is kept too, so a
  delayed latency splits into the transport before the link and the link's release lateness (paired by
  each message's epoch and sequence number).
- `bare`: the station loop (same sleep-then-spin, same timing records) around a station that does nothing:
  the machine's own floor for loop jitter and overruns.
"""

from __future__ import annotations

import argparse
import json
import struct
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from common.inbox import Inbox, stamp_and_encode
from common.link import LinkConfig
from common.messages import MasterCommand
from common.runtime import StationRuntime
from common.signals import SignalLog
from common.zenoh_net import client_config

RAW_KEY = "teleop/bench/raw"
OURS_KEY = "teleop/bench/master/master/command"
BLOCK_S = 0.5


class NullStation:
    """A station that consumes messages and does no work: records what the loop measures."""

    role = "bench"
    epoch = 1
    viz = None

    def __init__(self, signals: SignalLog) -> None:
        self.signals = signals
        self.t0_ns = 0
        self.received: list[tuple[int, int]] = []  # (epoch, seq) of each message, in receive order

    def receive(self, msg, now_ns: int) -> None:
        self.signals.record("latency_ns", now_ns, now_ns - msg.send_ns)
        self.received.append((msg.epoch, msg.seq))

    def step(self, now_ns: int, publish) -> None:
        pass


class TimedInbox(Inbox):
    """An Inbox that also keeps each accepted message's arrival time, by (epoch, seq)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.arrivals_ns: dict[tuple[int, int], int] = {}

    def push_payload(self, payload: bytes, arrival_ns: int):
        msg = super().push_payload(payload, arrival_ns)
        if msg is not None:
            self.arrivals_ns[(msg.epoch, msg.seq)] = arrival_ns
        return msg


def run_pub(args) -> None:
    with zenoh.open(client_config(args.router)) as session:
        raw = session.declare_publisher(RAW_KEY, express=True)
        ours = session.declare_publisher(OURS_KEY, express=True, priority=zenoh.Priority.REAL_TIME)
        time.sleep(0.5)  # let subscriptions propagate
        period_ns = int(1e9 / args.rate)
        start = time.time_ns() + 200_000_000
        n = int(args.duration * args.rate)
        state = [[0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [0.2, 0.0, 0.0]]
        for k in range(n):
            due = start + k * period_ns
            while (now := time.time_ns()) < due:
                if due - now > 200_000:
                    time.sleep((due - now - 150_000) * 1e-9)
            block = int((due - start) * 1e-9 / BLOCK_S)
            if block % 2 == 0:
                raw.put(struct.pack("<q", time.time_ns()))
            else:
                msg = MasterCommand(
                    station="master", epoch=1, seq=k, send_ns=0, state_m=state, n_operators=1, sample_ns=now
                )  # a real sample time: the payload is as large as the master's
                ours.put(stamp_and_encode(msg, time.time_ns()))


def run_recv(args) -> None:
    raw_lat: list[int] = []
    signals = SignalLog("bench")

    def on_raw(sample) -> None:
        now = time.time_ns()
        raw_lat.append(now - struct.unpack("<q", sample.payload.to_bytes())[0])

    stop = threading.Event()
    with zenoh.open(client_config(args.router)) as session:
        sub = session.declare_subscriber(RAW_KEY, on_raw)
        inbox = TimedInbox("bench", MasterCommand, LinkConfig(delay_s=args.delay), signals, {"master"})
        station = NullStation(signals)
        rt = StationRuntime(
            session,
            station,
            run_id="bench",
            station_id="bench",
            inputs=[("teleop/bench/master/*/command", inbox)],
            outputs={},
            signals=signals,
            control_dt_s=1.0 / args.control_rate,
            duration_s=args.duration,
            t0_ns=time.time_ns(),
            stop=stop,
        )
        rt.run()
        rt.close()
        sub.undeclare()
    ours = signals.signals.get("latency_ns")
    out = {
        "raw_ns": raw_lat,
        "ours_ns": [int(v) for v in ours.values[:, 0].tolist()] if ours else [],
        "ours_receive_ns": ours.t_ns.tolist() if ours else [],
        "ours_arrival_ns": [inbox.arrivals_ns.get(key) for key in station.received],  # paired by seq
        "delay_s": args.delay,
    }
    Path(args.out).write_text(json.dumps(out))


def run_bare(args) -> None:
    signals = SignalLog("bare")
    with zenoh.open(client_config(args.router)) as session:
        rt = StationRuntime(
            session,
            NullStation(signals),
            run_id="bare",
            station_id="bare",
            inputs=[],
            outputs={},
            signals=signals,
            control_dt_s=1.0 / args.control_rate,
            duration_s=args.duration,
            t0_ns=args.t0_ns or time.time_ns() + 200_000_000,
        )
        rt.run()
        rt.close()
    t, v = signals.signals["loop"].array() if "loop" in signals.signals else (np.array([]), np.zeros((0, 4)))
    meta = {k: signals.meta.get(k) for k in ("realtime_priority", "low_latency_idle")}
    Path(args.out).write_text(json.dumps({"t_ns": t.tolist(), "loop": v.tolist(), **meta}))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m teleop.bench_peer")
    p.add_argument("what", choices=["pub", "recv", "bare"])
    p.add_argument("--router", required=True)
    p.add_argument("--rate", type=float, default=100.0, help="pub: messages per second")
    p.add_argument("--control-rate", type=float, default=100.0, help="recv/bare: loop rate")
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--delay", type=float, default=0.0, help="recv: the link's injected delay")
    p.add_argument("--t0-ns", type=int, default=None)
    p.add_argument("--out", default="bench_peer.json")
    args = p.parse_args(argv)
    {"pub": run_pub, "recv": run_recv, "bare": run_bare}[args.what](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
