"""A station's input adapter: decode and validate payloads, then pass them through the emulated link.

Used identically by the wall-clock runtime (payloads from Zenoh) and the offline runner (payloads from a
queue), so both runs see the same decoding, the same link and the same rejection counts.
"""

from __future__ import annotations

import logging

from common.link import Link, LinkConfig
from common.messages import Held, Message, Rejected, StreamGuard, decode, encode
from common.signals import SignalLog

log = logging.getLogger(__name__)


def stamp_and_encode(msg: Message, send_ns: int) -> bytes:
    """Stamp `send_ns` (the sender's clock at publish time) and encode."""
    msg.send_ns = int(send_ns)
    return encode(msg)


class Inbox:
    """One input stream of a station: expected message type, allowed senders, and its link."""

    def __init__(
        self,
        name: str,
        expected: type,
        link: LinkConfig,
        signals: SignalLog,
        allowed_stations: set[str] | None = None,
        guard: StreamGuard | None = None,
    ) -> None:
        self.name = name
        self.expected = expected
        self.link: Link[Message] = Link(link)
        self.guard = guard if guard is not None else StreamGuard(allowed_stations)
        self.signals = signals
        self._last_log_ns: dict[str, int] = {}
        self._unconfirmed: dict[str, int] = {}  # the guard's counts, as last added to signals.rejected

    def set_t0_ns(self, t0_ns: int) -> None:
        """The run's t0: the link's scheduled faults count from it."""
        self.link.set_t0_ns(t0_ns)

    def _reject(self, exc: Rejected, now_ns: int) -> None:
        self.signals.reject(exc.reason)
        last = self._last_log_ns.get(exc.reason)
        if last is None or now_ns - last >= 1_000_000_000:  # at most once per second per reason
            self._last_log_ns[exc.reason] = now_ns
            log.warning("%s: rejected a message (%s)", self.name, exc)

    def push_payload(self, payload: bytes, arrival_ns: int) -> Message | None:
        """A payload as it came off the network at `arrival_ns`; the link holds it for its delay. Returns
        the decoded message, or None when it was rejected or the link dropped it (udp loss)."""
        try:
            msg = decode(payload, self.expected)
        except Rejected as exc:
            self._reject(exc, arrival_ns)
            return None
        return msg if self.link.push(msg, arrival_ns) is not None else None

    def _check(self, msg: Message, now_ns: int) -> Message | None:
        """The stream guard's verdict: the message, or None (rejected and counted, or held unconfirmed)."""
        try:
            return self.guard.check(msg)
        except Held:
            return None
        except Rejected as exc:
            self._reject(exc, now_ns)
            return None
        finally:
            self._count_unconfirmed()

    def _count_unconfirmed(self) -> None:
        """Mirror the guard's own counts into signals.rejected (a confirming run un-counts its members)."""
        now = self.guard.counts()
        if now == self._unconfirmed:
            return
        rejected = self.signals.rejected
        for reason in now.keys() | self._unconfirmed.keys():
            total = rejected.get(reason, 0) + now.get(reason, 0) - self._unconfirmed.get(reason, 0)
            if total:
                rejected[reason] = total
            else:
                rejected.pop(reason, None)
        self._unconfirmed = now

    def pop_ready(self, now_ns: int) -> list[Message]:
        """Messages the link releases by `now_ns`, in order, after the sequence/epoch checks."""
        return [m for msg in self.link.pop_ready(now_ns) if (m := self._check(msg, now_ns)) is not None]

    def pop_ready_timed(self, now_ns: int) -> list[tuple[int, Message]]:
        """As `pop_ready`, with each message's release time (the offline runner consumes at that time)."""
        out = []
        for release_ns, msg in self.link.pop_ready_timed(now_ns):
            if (m := self._check(msg, now_ns)) is not None:
                out.append((release_ns, m))
        return out

    def next_release_ns(self) -> int | None:
        return self.link.next_release_ns()
