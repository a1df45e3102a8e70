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
MAX_RETRANSMISSIONS = 50
"""Cap on the lost attempts of one tcp item (the probability of reaching it is loss**50)."""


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


@dataclass
class LinkStats:
    """Counters since the link was created."""

    pushed: int = 0
    delivered: int = 0
    dropped: int = 0
    retransmissions: int = 0
    """Total lost attempts over all tcp items (each cost one retransmit timeout)."""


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

    def push(self, item: T, arrival_ns: int) -> int | None:
        """Schedule `item`, which reached this station at `arrival_ns`.

        Returns its release time in ns, or None if the link dropped it (udp loss).
        """
        arrival_ns = operator.index(arrival_ns)
        self.stats.pushed += 1
        jitter_ns = (
            int(self._rng_jitter.integers(0, self._jitter_ns, endpoint=True)) if self._jitter_ns else 0
        )
        release_ns = arrival_ns + self._delay_ns + jitter_ns
        if self.cfg.mode == "udp":
            if self.cfg.loss > 0.0 and self._rng_loss.random() < self.cfg.loss:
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
