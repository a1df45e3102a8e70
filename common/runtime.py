"""The wall-clock shell around a station's step code, over an open Zenoh session (module exists for I/O).

A station's `__main__` opens the session (`with zenoh.open(conf) as session:`) and hands it here. Zenoh
callbacks only enqueue payloads with their arrival time; one loop thread owns the station and
- feeds arrivals into the station's inboxes (decode, validate, link emulation),
- hands released messages to `station.receive` at the moment the link releases them (the loop wakes for
  the next release or the next tick, whichever is first, and on every arrival of an input whose link can
  release it within `COALESCE_MIN_PERIODS` periods; arrivals on slower links, the delayed master↔slave
  link, wait for the loop's next wake, which comes before their release: see `_make_callback`),
- steps the station on the shared tick grid `t0 + k·dt`, and records per-tick loop timing.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import logging
import os
import queue
import resource
import signal
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common import keys
from common.inbox import Inbox, stamp_and_encode
from common.messages import Message, Rejected, StartAnnouncement, decode
from common.signals import SignalLog, segment_pieces, write_segment_bytes

log = logging.getLogger(__name__)

PRESENCE = -1
"""Arrival-queue index of a liveliness change (not an inbox)."""

SEGMENT_S = 1.0
"""Signals are written as an append-only segment this often, so a killed station loses about this much plus
the time the loop takes to encode the last one: about 1 s typically, up to ~3 s on a starved machine."""
SEGMENT_PIECES_PER_TICK_NS = 30_000
"""After every step the loop encodes pieces of the pending signal segment for this long (`segment_pieces`:
~5 µs each). A 1 kHz slave's segment is ~560 pieces, ~4 ms, so it is done ~150 ms into its second. Encoding
in the slack instead, in bursts of up to the slack, was no better in 1 kHz runs: there the loop thread is
real-time and holds a CPU the other stations' loops are waiting for."""

SPIN_MIN_NS = 30_000
SPIN_MARGIN_NS = 20_000
"""Bounds of the adaptive spin before each deadline (`StationRuntime._adapt_spin`)."""

GIL_SWITCH_INTERVAL_S = 2e-4
"""Longest wait of the loop thread for the GIL while another thread runs Python (`run`)."""

PR_SET_TIMERSLACK = 29


def set_timer_slack_ns(ns: int = 1) -> bool:
    """Linux: let this thread's timed waits end within `ns` of their deadline rather than the default
    50 µs slack (halves the oversleep of a 1 kHz loop here). False where it is not available."""
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return False
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    return prctl(PR_SET_TIMERSLACK, ns, 0, 0, 0) == 0


COALESCE_MIN_PERIODS = 2
"""An input whose link holds every message at least this many control periods does not wake the loop on
arrival (`_make_callback`)."""

MAX_BACKLOG = 256
"""Payloads one input may have queued, unread, before its callback drops new ones (`_make_callback`)."""

CPU_DMA_LATENCY = Path("/dev/cpu_dma_latency")


def _env_number(name: str, default: float, lo: float = float("-inf"), hi: float = float("inf")) -> float:
    """A number from the environment, or `default` (with a warning) when it is malformed or out of range."""
    raw = os.environ.get(name)
    if raw is None:
        return default
    try:
        value = float(raw)
    except ValueError:
        value = float("nan")
    if not lo <= value <= hi:  # also NaN
        log.warning("%s=%r is not a number in [%g, %g]; using %g", name, raw, lo, hi, default)
        return default
    return value


LOW_LATENCY_IDLE_FROM_HZ = _env_number("TELEOP_LOW_LATENCY_IDLE_FROM_HZ", 500.0)
"""From this loop rate up the runtime asks the kernel to keep idle CPUs in their polling state
(environment `TELEOP_LOW_LATENCY_IDLE_FROM_HZ`; `inf` turns it off)."""


def hold_cpu_dma_latency(us: int = 0) -> int | None:
    """Linux PM QoS: ask that no CPU idle state with a wake-up latency above `us` be used while the
    returned descriptor stays open (close it to release). None where not permitted (not root, a container
    without the device), which only costs speed.

    Why: on this 2-vCPU VM an idle vCPU halts between ticks, and a 1 kHz step then runs ~2x slower from
    cold caches and wakes ~30 µs later (co-pilot step after a 0.9 ms sleep: 67–92 µs p50 without, 40 µs
    with; 23–25 µs back to back). The usual real-time setting (tuned's latency-performance profile)."""
    try:
        fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
    except OSError as exc:
        log.info("cannot hold %s (%s): idle CPUs may halt between ticks", CPU_DMA_LATENCY, exc.strerror)
        return None
    try:
        os.write(fd, struct.pack("i", int(us)))
    except OSError:
        os.close(fd)
        return None
    return fd


REALTIME_FROM_HZ = _env_number("TELEOP_REALTIME_FROM_HZ", 500.0)
"""From this loop rate up the loop thread asks for real-time scheduling (`set_realtime_priority`);
environment `TELEOP_REALTIME_FROM_HZ` (`inf` turns it off)."""
REALTIME_PRIORITY = int(_env_number("TELEOP_REALTIME_PRIORITY", 50, 1, 99))
"""SCHED_FIFO priority of the loop thread (1–99; environment `TELEOP_REALTIME_PRIORITY`). Below the
kernel's own real-time threads (interrupt threads run at 50 on PREEMPT_RT; libfranka uses 80)."""


def set_realtime_priority(priority: int) -> bool:
    """Linux: run the calling thread under SCHED_FIFO at `priority`, as arm and haptic interfaces run
    their control threads (libfranka, Force Dimension SDK). False where not permitted (no CAP_SYS_NICE,
    RLIMIT_RTPRIO 0), which only costs timing: the thread stays in the normal scheduler.

    Why: at 1 kHz three stations, their Rerun workers, the router and their Zenoh threads share two vCPUs
    here, and under the
    normal scheduler a step is preempted mid-tick by whichever of them woke up; a FIFO thread is not
    preempted by normal threads, so its step takes its own CPU time. The kernel's real-time throttling
    (sched_rt_runtime_us, 95 % by default) still leaves the normal threads time if a loop never sleeps."""
    if not hasattr(os, "sched_setscheduler") or not 1 <= priority <= 99:
        return False
    try:
        # pid 0: this thread only; threads it starts later do not inherit the policy (RESET_ON_FORK)
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except OSError as exc:
        log.info("no real-time scheduling (%s): the loop thread stays in the normal scheduler", exc.strerror)
        return False
    return True


REALTIME_OVERLOAD_S = 0.2
REALTIME_MAX_BUSY = 0.9
"""A loop whose steps take more than REALTIME_MAX_BUSY of the wall time over a window of REALTIME_OVERLOAD_S
leaves real-time scheduling for the rest of the run: with the spin before each tick (up to a tenth of a
period) such a FIFO thread hardly ever sleeps, and would starve the router and the Zenoh threads it
depends on (down to the 5 % the kernel's throttling leaves them)."""


def realtime_priority_for(rate_hz: float) -> int:
    """The loop thread's default SCHED_FIFO priority at this loop rate (0: normal scheduling)."""
    return REALTIME_PRIORITY if rate_hz >= REALTIME_FROM_HZ else 0


def clear_realtime_priority() -> bool:
    """Put the calling thread back in the normal scheduler (undoes `set_realtime_priority`); False if the
    kernel refused. RESET_ON_FORK stays set: without CAP_SYS_NICE (real-time by an rtprio limit only) the
    kernel refuses to clear that flag, and with it refused the whole change."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER | os.SCHED_RESET_ON_FORK, os.sched_param(0))
    except OSError as exc:
        log.warning("could not leave real-time scheduling (%s)", exc.strerror)
        return False
    return True


START_MARGIN_S = 1.0
"""When the master announces t0 itself (compose), the run starts this long after all stations are alive."""
ANNOUNCE_BEFORE_T0_S = 0.1
"""Until t0 the master repeats its announcement this often (then once a second), so a station whose start
subscriber came up after the first one still starts on time."""


def process_age_s() -> float | None:
    """Seconds since this process was exec'd (the kernel's start time, /proc/self/stat field 22; 10 ms
    resolution), or None where /proc is missing."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # the command name may hold spaces
        start_s = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22 of the whole line
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_s
    except (OSError, ValueError, IndexError, AttributeError):
        return None


@contextlib.contextmanager
def collector_off() -> Iterator[None]:
    """No automatic garbage collection inside (process-wide), as a control loop runs; restored on exit.

    Everything allocated before (imports, models, the robot) is long-lived: it is collected once and frozen
    out of the collector's generations. What a loop keeps alive for a while (the ~500 messages a 0.5 s link
    holds at 1 kHz, ~5 objects each) sits in the young generation, and every collection walked all of it
    (all stations' steps in one process at 1 kHz: 15 collections in 8 s, 6-15 ms each, each on one tick).
    The loop makes no cyclic garbage per tick (runs of 4 s and 12 s leave the same unreachable objects, all
    from the setup), so nothing accumulates while the collector is off."""
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0
    missed_ticks: int = 0


def quiet_input_flags(inputs: list[tuple[str, Inbox]], control_dt_s: float, estop_key: str) -> list[bool]:
    """Per input, whether its arrivals need not wake the loop: its link holds every message for at least
    COALESCE_MIN_PERIODS control periods (never the emergency stop)."""
    min_hold_s = COALESCE_MIN_PERIODS * control_dt_s
    return [k != estop_key and inbox.link.cfg.min_delay_s >= min_hold_s for k, inbox in inputs]


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGINT/SIGTERM end the loop cleanly (signals written, recording closed)."""

    def handler(signum, frame):
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


class StationRuntime:
    """Runs one station against a Zenoh session until t0 + duration, or until `stop` is set."""

    def __init__(
        self,
        session,
        station,
        *,
        run_id: str,
        station_id: str,
        inputs: list[tuple[str, Inbox]],
        outputs: dict[str, str],
        signals: SignalLog,
        control_dt_s: float,
        duration_s: float,
        t0_ns: int | None,
        required_roles: set[str] | None = None,
        stop: threading.Event | None = None,
        on_start: Callable[[int], object] | None = None,
        spin_us: float = 150.0,
        run_dir: Path | None = None,
        low_latency_idle: bool | None = None,
        realtime_priority: int | None = None,
        feed=None,
    ) -> None:
        self.session = session
        self.station = station
        self.feed = feed
        """Live pilots' hand-over around each step (`teleoperators.console.driver.LiveFeed`), or None."""
        self.run_id = run_id
        self.station_id = station_id
        self.signals = signals
        self.period_ns = int(round(control_dt_s * 1e9))
        self.duration_ns = int(round(duration_s * 1e9))
        self.t0_ns = t0_ns
        self.required_roles = required_roles
        self.stop = stop or threading.Event()
        self.on_start = on_start
        self.stats = LoopStats()
        # At most 10 % of a period spinning (adapts down only: on a busy machine a longer spin adds load).
        self.spin_max_ns = min(int(spin_us * 1e3), self.period_ns // 10)
        self.spin_ns = self.spin_max_ns
        self._oversleep_ns: list[int] = []
        self.run_dir = run_dir  # where signal segments go while running (None: only at the end)
        rate_hz = 1e9 / self.period_ns
        self.low_latency_idle = (
            rate_hz >= LOW_LATENCY_IDLE_FROM_HZ if low_latency_idle is None else low_latency_idle
        )
        """Hold /dev/cpu_dma_latency at 0 while the loop runs (`hold_cpu_dma_latency`); default: 500 Hz up."""
        if realtime_priority is None:
            realtime_priority = realtime_priority_for(rate_hz)
        self.realtime_priority = realtime_priority
        """SCHED_FIFO priority of the loop thread while it runs (0: normal scheduling); default: 500 Hz up."""
        self._segments: queue.SimpleQueue[list[bytes] | None] = queue.SimpleQueue()  # encoded pieces
        self._pieces: Iterator[bytes] | None = None  # the segment being encoded, piece by piece
        self._encoded: list[bytes] = []
        self._arrivals: queue.SimpleQueue[tuple[int, bytes, int]] = queue.SimpleQueue()
        self._quiet_arrivals: deque[tuple[int, bytes, int]] = deque()  # arrivals that wake no one
        self._inboxes = [inbox for _, inbox in inputs]
        self._queued = [0] * len(inputs)  # per input: written by the Zenoh callback thread only
        self._dropped = [0] * len(inputs)  # per input: written by the Zenoh callback thread only
        self._taken = [0] * len(inputs)  # per input: written by the loop thread only
        self._subs = []
        self._running = False  # set when the loop starts draining the arrival queue
        self._realtime = False  # the loop thread runs under SCHED_FIFO (set in `run`)
        estop_key = keys.estop(run_id)
        quiet = quiet_input_flags(inputs, control_dt_s, estop_key)
        self.quiet_inputs = [key for (key, _), q in zip(inputs, quiet, strict=True) if q]
        """Inputs whose arrivals do not wake the loop (their links hold every message ≥ 2 periods)."""
        self.signals.meta["quiet_inputs"] = list(self.quiet_inputs)
        for idx, (key_expr, _inbox) in enumerate(inputs):
            callback = self._make_callback(idx, capped=key_expr != estop_key, quiet=quiet[idx])
            self._subs.append(session.declare_subscriber(key_expr, callback))
        self._pubs = {
            ch: session.declare_publisher(
                key,
                express=True,
                priority=zenoh.Priority.REAL_TIME,
                congestion_control=zenoh.CongestionControl.DROP,
            )
            for ch, key in outputs.items()
        }
        # A station that learns t0 from the master listens before it says it is alive: the master announces
        # as soon as every required role's token is up (`_announce_t0`).
        self._start_got: queue.SimpleQueue[int] = queue.SimpleQueue()
        self._start_sub = None
        if t0_ns is None and required_roles is None:
            self._start_sub = session.declare_subscriber(keys.start(run_id), self._on_start)
        self._token = session.liveliness().declare_token(keys.alive(run_id, station.role, station_id))
        self.ready_s = process_age_s()
        """Seconds from this process's exec to its liveliness token (None where /proc is missing)."""
        self.signals.meta["ready_after_exec_s"] = self.ready_s
        log.info(
            "ready %.2f s after exec: %s alive on %s; waiting for t0",
            -1.0 if self.ready_s is None else self.ready_s,
            station_id,
            keys.alive(run_id, station.role, station_id),
        )
        # Presence of the other stations (liveliness), handed to the station in the loop thread.
        self._presence_sub = None
        if hasattr(station, "presence"):
            self._presence_sub = session.liveliness().declare_subscriber(
                keys.alive_all(run_id), self._on_presence, history=True
            )

    def _make_callback(self, idx: int, capped: bool = True, quiet: bool = False):
        """Zenoh callback of input `idx`: queue the payload, unless that input's backlog is full.

        `quiet`: the input's link holds every message for at least COALESCE_MIN_PERIODS periods, so the
        payload goes on a queue that wakes no one and the loop feeds it to the inbox at its next wake (the
        loop wakes at least once a period, before t0 too: `_loop`), well before the release. Its release
        time comes from the arrival stamped here, so it is released as if it had woken the loop: what is
        saved is one wake-up of the loop thread per message (the master and the slave receive the delayed
        link's messages at the control rate; full 1 kHz `teleop up`, 2 + 2 runs: master process CPU
        46 / 45 % against 50 / 51 %, slave 81 / 77 % against 82 / 82 %).

        Once the loop runs, the cap bounds the latency a flood on one subscribed key expression can add to
        the messages behind it (a full backlog is ~MAX_BACKLOG decodes, a few ms) and keeps it from starving
        the station's other inputs; what it drops is counted as `overloaded`. Before the loop starts nothing
        drains the queue, so nothing is dropped; the emergency stop is never capped (`capped=False`).
        Each counter has one writer thread (a client session delivers one subscriber's samples on one
        Zenoh task), so no lock is needed.
        """
        queued, taken, dropped = self._queued, self._taken, self._dropped
        put = self._quiet_arrivals.append if quiet else self._arrivals.put  # deque.append is thread-safe
        cap = MAX_BACKLOG if capped else None

        def on_sample(sample) -> None:
            if cap is not None and self._running and queued[idx] - taken[idx] >= cap:
                dropped[idx] += 1
                return
            queued[idx] += 1
            put((idx, sample.payload.to_bytes(), time.time_ns()))

        return on_sample

    # ------------------------------------------------------------ start

    def _publish(self, channel: str, msg: Message) -> None:
        self._pubs[channel].put(stamp_and_encode(msg, time.time_ns()))

    def _on_start(self, sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), StartAnnouncement)
            if msg.run_id == self.run_id:
                self._start_got.put(msg.t0_ns)
        except Rejected as exc:
            self.signals.reject(exc.reason)

    def _wait_for_t0(self) -> int | None:
        """t0 from the command line, else from the master's announcement (the master makes it)."""
        if self.t0_ns is not None:
            return self.t0_ns
        if self.required_roles is not None:
            return self._announce_t0()
        log.info("waiting for the master to announce t0 on %s", keys.start(self.run_id))
        try:
            while not self.stop.is_set():
                try:
                    return self._start_got.get(timeout=0.1)
                except queue.Empty:
                    continue
        finally:
            if self._start_sub is not None:
                self._start_sub.undeclare()
                self._start_sub = None
        return None

    def _announce_t0(self) -> int | None:
        """Master without --t0-ns: wait until every required role is alive, then announce t0."""
        alive: set[str] = set()
        lock = threading.Lock()
        prefix = keys.run_root(self.run_id) + "/alive/"

        def on_token(sample) -> None:
            role = str(sample.key_expr)[len(prefix) :].split("/")[0]
            with lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    alive.add(role)
                else:
                    alive.discard(role)

        sub = self.session.liveliness().declare_subscriber(
            keys.alive_all(self.run_id), on_token, history=True
        )
        log.info("waiting for stations %s to be alive", sorted(self.required_roles or ()))
        try:
            while not self.stop.is_set():
                with lock:
                    ready = self.required_roles <= alive
                if ready:
                    break
                time.sleep(0.05)
        finally:
            sub.undeclare()
        if self.stop.is_set():
            return None
        t0 = time.time_ns() + int(START_MARGIN_S * 1e9)
        self._start_pub = self.session.declare_publisher(keys.start(self.run_id))
        self._start_msg = StartAnnouncement(
            station=self.station_id, epoch=self.station.epoch, seq=0, send_ns=0, run_id=self.run_id, t0_ns=t0
        )
        self._announce()
        return t0

    def _announce(self) -> None:
        pub = getattr(self, "_start_pub", None)
        if pub is not None:
            self._start_msg.seq += 1
            pub.put(stamp_and_encode(self._start_msg, time.time_ns()))

    # ------------------------------------------------------------ loop

    def _wait_until(self, wake_ns: int, spin: bool = True) -> None:
        """Sleep, then spin, until `wake_ns` or the next arrival on an input that wakes the loop (not a quiet
        one: `_make_callback`), whichever comes first.

        Sleep-then-spin: a timed wait wakes up late (~60 µs here even with a 1 ns timer slack), so the loop
        blocks on the arrival queue until `spin_ns` before the deadline and polls for the rest (at most
        `spin_ns` of CPU per wake-up). Such an arrival ends the wait at once, since it may be due for release
        now.
        The spin adapts to the measured oversleep of the timed waits (`_adapt_spin`). `spin=False` (a link
        release, which a timed wait meets well within its 1 ms budget) only sleeps: at 1 kHz the releases
        fall between the ticks, and spinning for both would double the spin's CPU.
        """
        q = self._arrivals
        spin_ns = self.spin_ns if spin else 0
        while True:
            remaining = wake_ns - time.time_ns()
            try:
                if remaining > spin_ns:
                    wait_end = wake_ns - spin_ns
                    try:
                        item = q.get(timeout=(remaining - spin_ns) * 1e-9)
                    finally:
                        if spin:
                            self._oversleep_ns.append(time.time_ns() - wait_end)
                else:
                    item = q.get_nowait()
            except queue.Empty:
                if remaining <= 0:
                    return
                continue
            self._accept(item)
            return

    def _adapt_spin(self) -> None:
        """Spin for the 99th percentile of the recent timed waits' oversleep plus a margin, within bounds:
        a fixed spin either wastes a core's time on a quiet machine or wakes late on a busy one."""
        over = [d for d in self._oversleep_ns if d > 0]  # a wait cut short by an arrival is not an oversleep
        self._oversleep_ns.clear()
        if len(over) < 50:
            return
        over.sort()
        p99 = over[int(0.99 * (len(over) - 1))]
        self.spin_ns = min(max(p99 + SPIN_MARGIN_NS, SPIN_MIN_NS), self.spin_max_ns)

    def _count_dropped(self) -> None:
        if any(self._dropped):
            self.signals.rejected["overloaded"] = sum(self._dropped)

    def _on_presence(self, sample) -> None:
        """Liveliness callback (Zenoh thread): queue (PRESENCE, (role, station, alive), time)."""
        rest = str(sample.key_expr).split("/alive/", 1)[-1].split("/")
        if len(rest) >= 2:
            self._arrivals.put(
                (PRESENCE, (rest[0], rest[1], sample.kind == zenoh.SampleKind.PUT), time.time_ns())
            )

    def _accept(self, item: tuple[int, bytes, int]) -> None:
        """Feed an arrival, and any others already queued, into the inboxes (presence to the station)."""
        while True:
            idx, payload, arrival_ns = item
            if idx == PRESENCE:
                role, station_id, present = payload
                self.station.presence(role, station_id, present, arrival_ns)
            else:
                self._push(idx, payload, arrival_ns)
            try:
                item = self._arrivals.get_nowait()
            except queue.Empty:
                return

    def _feed_quiet(self) -> None:
        """Feed the arrivals of the quiet inputs into their inboxes (at their own arrival times)."""
        quiet = self._quiet_arrivals
        while quiet:
            self._push(*quiet.popleft())

    def _push(self, idx: int, payload: bytes, arrival_ns: int) -> None:
        """Feed one queued payload into input `idx`'s inbox (its link) at the callback's arrival stamp."""
        self._taken[idx] += 1
        self._inboxes[idx].push_payload(payload, arrival_ns)

    def _release(self) -> None:
        for inbox in self._inboxes:
            if inbox.next_release_ns() is None:
                continue
            # At the link's release time, as offline: a step in progress delays the handover, not the message.
            for release_ns, msg in inbox.pop_ready_timed(time.time_ns()):
                self.station.receive(msg, release_ns)

    def run(self) -> LoopStats:
        t0 = self._wait_for_t0()
        if t0 is None:
            return self.stats
        self.station.t0_ns = t0
        for inbox in self._inboxes:
            inbox.set_t0_ns(t0)
        if self.on_start is not None:
            self.on_start(t0)
        self.signals.meta["t0_ns"] = t0
        end_ns = t0 + self.duration_ns
        log.info("t0 = %d; running %.1f s at %.0f Hz", t0, self.duration_ns * 1e-9, 1e9 / self.period_ns)
        next_announce = min(time.time_ns() + int(ANNOUNCE_BEFORE_T0_S * 1e9), t0)
        next_segment = t0 + int(SEGMENT_S * 1e9)
        writer = None
        if self.run_dir is not None:
            writer = threading.Thread(target=self._write_segments, name="signal-segments", daemon=True)
            writer.start()
        with collector_off():
            self._run_loop(t0, end_ns, writer, next_announce, next_segment)
        return self.stats

    def _run_loop(self, t0: int, end_ns: int, writer, next_announce: int, next_segment: int) -> None:
        """`_loop` with the machine set up for it (timer slack, GIL interval, idle QoS, real-time)."""
        set_timer_slack_ns(1)
        # A thread holding the GIL (a Zenoh callback, the Rerun feeder) keeps it until the switch interval
        # ends when the loop asks for it: 5 ms by default, 0.2 ms here.
        switch_interval_s = sys.getswitchinterval()
        qos_fd = None
        try:
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
            qos_fd = hold_cpu_dma_latency(0) if self.low_latency_idle else None
            self.signals.meta["low_latency_idle"] = qos_fd is not None
            self._realtime = self.realtime_priority > 0 and set_realtime_priority(self.realtime_priority)
            self.signals.meta["realtime_priority"] = self.realtime_priority if self._realtime else 0
            self._running = True
            self._loop(t0, end_ns, writer, next_announce, next_segment)
        finally:
            self._running = False
            sys.setswitchinterval(switch_interval_s)  # process-wide: give it back
            if self._realtime:
                self._realtime = not clear_realtime_priority()
            if qos_fd is not None:
                os.close(qos_fd)  # releases the PM QoS request

    def _loop(self, t0: int, end_ns: int, writer, next_announce: int, next_segment: int) -> None:
        """The wall-clock loop of `run` (and its end: loop stats, peak RSS, the last signal segment)."""
        next_tick = t0
        rec = self.signals.record
        feed = getattr(self, "feed", None)
        viz = getattr(self.station, "viz", None)
        meta = self.signals.meta
        window_ns = int(REALTIME_OVERLOAD_S * 1e9)
        window_start, busy_ns = next_tick, 0  # the step time in the current overload window
        while not self.stop.is_set():
            now = time.time_ns()
            if now >= end_ns:
                break
            self._feed_quiet()
            # At least one wake a period, before t0 too: the quiet inputs are fed only when the loop wakes.
            wake = min(next_tick, now + self.period_ns)
            for inbox in self._inboxes:
                r = inbox.next_release_ns()
                if r is not None and r < wake:
                    wake = r
            # A release only sleeps, unless the tick follows within the spin: then waking late would
            # make the tick late too.
            self._wait_until(wake, spin=next_tick - wake <= self.spin_ns)
            self._release()
            now = time.time_ns()
            if now < next_tick:
                if now >= next_announce:  # before t0: the master repeats it (ANNOUNCE_BEFORE_T0_S)
                    self._announce()
                    next_announce = min(now + int(ANNOUNCE_BEFORE_T0_S * 1e9), t0)
                continue
            step_start = now
            cpu_start = time.thread_time_ns()
            if feed is not None:  # each live pilot's latest sample, handed over for this tick
                feed.before_step(step_start)
            self.station.step(step_start, self._publish)
            step_end = time.time_ns()
            step_cpu = time.thread_time_ns() - cpu_start  # compute alone: wall minus preemption and GIL waits
            if feed is not None:  # the pilots' views, from what this tick consumed (off the step's time)
                feed.after_step(step_start)
            overrun = step_end > next_tick + self.period_ns
            self.stats.ticks += 1
            self.stats.overruns += overrun
            rec("loop", next_tick, (step_start - next_tick, step_end - step_start, overrun, step_cpu))
            busy_ns += step_end - step_start
            if step_end - window_start >= window_ns:
                overloaded = busy_ns > REALTIME_MAX_BUSY * (step_end - window_start)
                if overloaded and self._realtime and "realtime_leave_refused_after_ticks" not in meta:
                    self._leave_realtime(busy_ns / (step_end - window_start))
                window_start, busy_ns = step_end, 0
            if viz is not None and viz.due(next_tick, "loop"):
                viz.set_time_ns(next_tick)
                viz.log_scalar(f"loop/{self.station_id}/step_us", (step_end - step_start) * 1e-3)
                viz.log_scalar(f"loop/{self.station_id}/start_lateness_us", (step_start - next_tick) * 1e-3)
            next_tick += self.period_ns
            if step_end >= next_tick + self.period_ns:  # a whole period passed: skip to the grid, count it
                missed = (step_end - next_tick) // self.period_ns
                self.stats.missed_ticks += missed
                next_tick += missed * self.period_ns
            if step_start >= next_announce:
                self._announce()
                self._adapt_spin()
                self._count_dropped()
                next_announce += 1_000_000_000
            if self.run_dir is not None and step_end >= next_segment:
                if self._pieces is not None:  # not done within its second: finish it now, and count it
                    meta["segments_finished_at_once"] = meta.get("segments_finished_at_once", 0) + 1
                    while self._pieces is not None:
                        self._encode_piece()
                self._pieces = segment_pieces(self.signals.take_segment())  # bounds only, no copy
                next_segment += int(SEGMENT_S * 1e9)
            if self._pieces is not None:  # SEGMENT_PIECES_PER_TICK_NS of encoding after each step
                spent_until = time.perf_counter_ns() + SEGMENT_PIECES_PER_TICK_NS
                while self._pieces is not None and time.perf_counter_ns() < spent_until:
                    self._encode_piece()
        while self._pieces is not None:
            self._encode_piece()
        self._count_dropped()
        self.signals.meta["loop"] = {
            "ticks": self.stats.ticks,
            "overruns": self.stats.overruns,
            "missed_ticks": self.stats.missed_ticks,
            "period_ns": self.period_ns,
        }
        self.signals.meta["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        if writer is not None:
            self._segments.put(None)
            writer.join(timeout=10)

    def _leave_realtime(self, busy: float) -> None:
        if not clear_realtime_priority():  # refused (logged): the loop stays FIFO, and says so
            self.signals.meta["realtime_leave_refused_after_ticks"] = self.stats.ticks
            return
        self._realtime = False
        self.signals.meta["realtime_left_after_ticks"] = self.stats.ticks
        log.warning(
            "%s stepped %.0f %% of the last %.1f s: leaving real-time scheduling for the rest of the run",
            self.station_id,
            100 * busy,
            REALTIME_OVERLOAD_S,
        )

    def _encode_piece(self) -> None:
        """Encode the next piece of the pending segment (loop thread); a finished one goes to the writer as
        its list of pieces (joining 1.6 MB here cost the next tick up to ~1 ms). A failure drops that
        segment (logged, counted in meta `segments_failed`), never the station."""
        try:
            self._encoded.append(next(self._pieces))
        except StopIteration:
            self._segments.put(self._encoded)
            self._pieces, self._encoded = None, []
        except Exception:  # e.g. something in meta msgspec cannot encode
            log.exception("could not encode a signal segment; it is dropped")
            meta = self.signals.meta
            meta["segments_failed"] = meta.get("segments_failed", 0) + 1
            self._pieces, self._encoded = None, []

    def _write_segments(self) -> None:
        """Writer thread: one append-only signal segment per second, so a killed station loses about its last
        second plus the time the loop takes to encode it (~0.2 s typically; up to ~3 s in all on a starved
        machine). The loop encodes them (`segment_pieces`); this
        thread only writes the pieces, which releases the GIL."""
        index = 0
        while (pieces := self._segments.get()) is not None:
            try:
                write_segment_bytes(pieces, self.run_dir, self.signals.station, index)
                index += 1
            except OSError as exc:
                log.warning("could not write a signal segment: %s", exc)

    def close(self) -> None:
        if self._presence_sub is not None:
            self._presence_sub.undeclare()
        for s in self._subs:
            s.undeclare()
        for p in self._pubs.values():
            p.undeclare()
        self._token.undeclare()
