"""The emulated network link, applied in the receiving station's input adapter (DESIGN.md §5).

The link is a queue of items, each with a release time on the shared clock in integer nanoseconds. A
receiving step pushes what the network handed it (with the time it arrived) and pops what the emulated link
has released by "now". Because the link sits at the receiver, any real network in between adds to it.

- ``tcp`` (default): every item arrives, in push order. An item's release is
  ``max(previous release, arrival + delay + jitter + k·retransmit_timeout)``, where jitter is uniform in
  [0, jitter_s] and k is the number of lost transmission attempts (each attempt lost independently with
  probability `loss`, so k is geometric; capped at `MAX_RETRANSMISSIONS`). The max() is head-of-line
  blocking: a late item holds the ones behind it, so jitter never reorders.
- ``udp``: a lost item is dropped; otherwise it is released at ``arrival + delay + jitter`` and may
  overtake earlier items. Ties release in push order.

Scheduled faults (`LinkConfig.events`, times in seconds from the run's t0, given by `Link.set_t0_ns`;
before it is given the events do not apply):

- ``outage`` from `at_s` for `duration_s`: nothing is delivered in [at, at + duration). tcp holds an item
  whose release falls inside and releases it at the end of the outage (in order: head-of-line blocking);
  udp drops it.
- ``delay`` at `at_s`: items arriving from then on get the one-way delay `delay_s` instead of `delay_s` of
  the config (the latest step applies). tcp never reorders: when the delay drops, the faster items wait
  behind the slower ones already in flight.

Pure: no clocks, no I/O; all randomness from a numpy Generator seeded by `LinkConfig.seed`. Jitter and
loss draw from two independent child streams, so changing `loss` leaves the jitter sequence unchanged.
"""

from __future__ import annotations

import heapq
import math
import operator
from collections import deque
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

T = TypeVar("T")

MODES = ("tcp", "udp")
EVENT_KINDS = ("outage", "delay")
MAX_RETRANSMISSIONS = 50
"""Cap on the lost attempts of one tcp item (the probability of reaching it is loss**50)."""


@dataclass(frozen=True)
class LinkEvent:
    """A scheduled link fault, `at_s` seconds after the run's t0 (see the module docstring)."""

    at_s: float
    kind: str
    duration_s: float = 0.0
    """``outage``: how long nothing is delivered (> 0)."""
    delay_s: float = 0.0
    """``delay``: the one-way delay from `at_s` on."""

    def __post_init__(self) -> None:
        if self.kind not in EVENT_KINDS:
            raise ValueError(f"kind: unknown event {self.kind!r}, expected one of {', '.join(EVENT_KINDS)}")
        for name in ("at_s", "duration_s", "delay_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
        if self.kind == "outage" and self.duration_s <= 0.0:
            raise ValueError(f"duration_s: an outage needs a duration > 0, got {self.duration_s!r}")


@dataclass(frozen=True)
class LinkConfig:
    """One direction of an emulated link. Only the link layer and the metrics read it (DESIGN.md §1)."""

    delay_s: float = 0.0
    """One-way delay added to every item."""
    jitter_s: float = 0.0
    """Extra delay per item, uniform in [0, jitter_s]."""
    loss: float = 0.0
    """Probability that one transmission attempt is lost, in [0, 1)."""
    retransmit_timeout_s: float = 0.2
    """Extra delay per lost attempt (tcp)."""
    mode: str = "tcp"
    """``"tcp"`` or ``"udp"``."""
    seed: int = 0
    """Seed of the jitter and loss draws."""
    events: tuple[LinkEvent, ...] = ()
    """Scheduled outages and delay steps, relative to the run's t0."""

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
        if not (math.isfinite(self.loss) and 0.0 <= self.loss < 1.0):
            raise ValueError(f"loss: must lie in [0, 1), got {self.loss!r}")
        if not (math.isfinite(self.retransmit_timeout_s) and self.retransmit_timeout_s > 0.0):
            raise ValueError(
                f"retransmit_timeout_s: must be a finite number > 0, got {self.retransmit_timeout_s!r}"
            )
        if self.mode not in MODES:
            raise ValueError(f"mode: unknown mode {self.mode!r}, expected one of {', '.join(MODES)}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) or self.seed < 0:
            raise ValueError(f"seed: must be an integer >= 0, got {self.seed!r}")
        if not all(isinstance(e, LinkEvent) for e in self.events):
            raise ValueError(f"events: must be LinkEvent items, got {self.events!r}")

    @property
    def min_delay_s(self) -> float:
        """The shortest time any item spends in the link: jitter, losses and outages only add to the
        delay, and delay steps can lower it."""
        return min([self.delay_s, *(e.delay_s for e in self.events if e.kind == "delay")])


@dataclass
class LinkStats:
    """Counters since the link was created."""

    pushed: int = 0
    delivered: int = 0
    dropped: int = 0
    retransmissions: int = 0
    """Total lost attempts over all tcp items (each cost one retransmit timeout)."""
    held_by_outage: int = 0
    """tcp items whose release an outage postponed (udp: counted in `dropped`)."""


def _ns(seconds: float) -> int:
    return round(seconds * 1e9)


class Link(Generic[T]):
    """A deterministic one-way link of items of type T (see the module docstring for the rules)."""

    def __init__(self, cfg: LinkConfig) -> None:
        self.cfg = cfg
        self.stats = LinkStats()
        self._delay_ns = _ns(cfg.delay_s)
        self._jitter_ns = _ns(cfg.jitter_s)
        self._timeout_ns = _ns(cfg.retransmit_timeout_s)
        self._rng_jitter, self._rng_loss = np.random.default_rng(cfg.seed).spawn(2)
        self._fifo: deque[tuple[int, T]] = deque()  # tcp: releases are non-decreasing
        self._heap: list[tuple[int, int, T]] = []  # udp: (release, push index, item)
        self._last_release_ns: int | None = None
        self._count = 0
        self._t0_ns: int | None = None
        self._delay_steps: list[tuple[int, int]] = []  # (time from t0, delay), by time
        self._outages: list[tuple[int, int]] = []  # [start, end) from t0, by start

    def set_t0_ns(self, t0_ns: int) -> None:
        """The run's t0 on the shared clock; the scheduled events count from it."""
        self._t0_ns = operator.index(t0_ns)
        events = sorted(self.cfg.events, key=lambda e: e.at_s)
        self._delay_steps = [(_ns(e.at_s), _ns(e.delay_s)) for e in events if e.kind == "delay"]
        self._outages = [(_ns(e.at_s), _ns(e.at_s + e.duration_s)) for e in events if e.kind == "outage"]

    def _delay_at(self, arrival_ns: int) -> int:
        """The one-way delay of an item arriving at `arrival_ns` (the latest delay step before it)."""
        delay_ns = self._delay_ns
        if self._t0_ns is not None:
            for at_ns, step_ns in self._delay_steps:
                if arrival_ns - self._t0_ns < at_ns:
                    break
                delay_ns = step_ns
        return delay_ns

    def _outage_end(self, release_ns: int) -> int | None:
        """End of the outage (possibly chained) that `release_ns` falls in, or None when the link is up."""
        if self._t0_ns is None:
            return None
        t_ns, end_ns = release_ns - self._t0_ns, None
        for start_ns, stop_ns in self._outages:
            if start_ns <= t_ns < stop_ns:
                t_ns = end_ns = stop_ns
        return None if end_ns is None else end_ns + self._t0_ns

    def push(self, item: T, arrival_ns: int) -> int | None:
        """Schedule `item`, which reached this station at `arrival_ns`.

        Returns its release time in ns, or None if the link dropped it (udp loss).
        """
        arrival_ns = operator.index(arrival_ns)
        self.stats.pushed += 1
        jitter_ns = (
            int(self._rng_jitter.integers(0, self._jitter_ns, endpoint=True)) if self._jitter_ns else 0
        )
        release_ns = arrival_ns + self._delay_at(arrival_ns) + jitter_ns
        if self.cfg.mode == "udp":
            lost = self.cfg.loss > 0.0 and self._rng_loss.random() < self.cfg.loss
            if lost or self._outage_end(release_ns) is not None:
                self.stats.dropped += 1
                return None
            heapq.heappush(self._heap, (release_ns, self._count, item))
        else:
            lost = 0
            if self.cfg.loss > 0.0:
                # numpy's geometric counts trials up to and including the first success.
                lost = min(int(self._rng_loss.geometric(1.0 - self.cfg.loss)) - 1, MAX_RETRANSMISSIONS)
            self.stats.retransmissions += lost
            release_ns += lost * self._timeout_ns
            outage_end_ns = self._outage_end(release_ns)
            if outage_end_ns is not None:
                self.stats.held_by_outage += 1
                release_ns = outage_end_ns
            if self._last_release_ns is not None:
                release_ns = max(release_ns, self._last_release_ns)  # head-of-line blocking
            self._last_release_ns = release_ns
            self._fifo.append((release_ns, item))
        self._count += 1
        return release_ns

    def pop_ready_timed(self, now_ns: int) -> list[tuple[int, T]]:
        """(release_ns, item) for every item released at or before `now_ns`, in release order."""
        now_ns = operator.index(now_ns)
        out: list[tuple[int, T]] = []
        if self.cfg.mode == "udp":
            while self._heap and self._heap[0][0] <= now_ns:
                release_ns, _, item = heapq.heappop(self._heap)
                out.append((release_ns, item))
        else:
            while self._fifo and self._fifo[0][0] <= now_ns:
                out.append(self._fifo.popleft())
        self.stats.delivered += len(out)
        return out

    def pop_ready(self, now_ns: int) -> list[T]:
        """Items released at or before `now_ns`, in release order (tcp: also push order)."""
        return [item for _, item in self.pop_ready_timed(now_ns)]

    def next_release_ns(self) -> int | None:
        """Release time of the next item still held, or None when the link is empty."""
        if self.cfg.mode == "udp":
            return self._heap[0][0] if self._heap else None
        return self._fifo[0][0] if self._fifo else None

    def __len__(self) -> int:
        """Items held (pushed, not dropped, not yet popped)."""
        return len(self._heap) + len(self._fifo)
