"""Tests of the emulated network link (common/link.py, DESIGN.md §5)."""

from __future__ import annotations

import numpy as np
import pytest

from common.link import MAX_RETRANSMISSIONS, Link, LinkConfig, LinkEvent

MS = 1_000_000  # ns
T0 = 1_700_000_000 * 1_000_000_000  # a realistic time.time_ns() value: the link must stay exact at this size


def _push_all(link: Link[int], n: int, spacing_ns: int) -> tuple[np.ndarray, list[int | None]]:
    arrivals = T0 + spacing_ns * np.arange(n, dtype=np.int64)
    releases = [link.push(i, int(a)) for i, a in enumerate(arrivals)]
    return arrivals, releases


def _drain(link: Link[int], until_ns: int, step_ns: int) -> list[tuple[int, int]]:
    """(pop time, item) for everything popped by ticking `now` from T0 in steps."""
    out = []
    for now in range(T0, until_ns + step_ns, step_ns):
        out.extend((now, item) for item in link.pop_ready(now))
    return out


def test_no_jitter_tcp_delivers_in_order_after_exactly_the_delay() -> None:
    link: Link[int] = Link(LinkConfig(delay_s=0.5))
    arrivals, releases = _push_all(link, 200, 10 * MS)
    assert releases == [int(a) + 500 * MS for a in arrivals]
    assert link.pop_ready(T0 + 500 * MS - 1) == []  # one nanosecond early: nothing
    assert link.pop_ready(T0 + 500 * MS) == [0]
    assert link.pop_ready(T0 + 10_000 * MS) == list(range(1, 200))
    assert len(link) == 0 and link.next_release_ns() is None
    assert (link.stats.pushed, link.stats.delivered, link.stats.dropped, link.stats.retransmissions) == (
        200,
        200,
        0,
        0,
    )


def test_tcp_jitter_never_reorders_and_keeps_every_delay_within_the_jitter() -> None:
    d_ns, j_ns = 100 * MS, 50 * MS
    link: Link[int] = Link(LinkConfig(delay_s=0.1, jitter_s=0.05, seed=3))
    arrivals, releases = _push_all(link, 2000, 20 * MS)  # spacing < jitter: some overtake attempts
    rel = np.asarray(releases, dtype=np.int64)
    lat = rel - arrivals
    assert np.all(np.diff(rel) >= 0)
    assert np.all(lat >= d_ns)
    # Without loss, a message held behind its predecessor leaves with it, before its own d + j is up.
    assert np.all(lat <= d_ns + j_ns)
    blocked = np.r_[False, rel[1:] == rel[:-1]]
    assert blocked.sum() > 50  # head-of-line blocking really happened
    assert lat.min() < d_ns + 2 * MS and lat.max() > d_ns + j_ns - 2 * MS  # spans [d, d + j]
    popped = _drain(link, int(rel.max()), 1 * MS)
    assert [item for _, item in popped] == list(range(2000))  # all delivered, in order
    assert all(t >= releases[item] for t, item in popped)


class _ScriptedLosses:
    """Stands in for the link's loss generator: k lost attempts per push, from a script."""

    def __init__(self, losses: list[int]) -> None:
        self._losses = iter(losses)

    def geometric(self, p: float) -> int:
        return next(self._losses) + 1  # numpy counts the successful trial too


def test_a_lost_message_costs_one_timeout_and_holds_the_ones_behind_it() -> None:
    link: Link[int] = Link(LinkConfig(delay_s=0.5, loss=0.1, retransmit_timeout_s=0.2))
    link._rng_loss = _ScriptedLosses([0, 0, 0, 1, 0, 0, 0, 0, 2, 0])  # message 3 lost once, 8 twice
    arrivals, releases = _push_all(link, 10, 60 * MS)
    a = [int(x) for x in arrivals]
    d, rto = 500 * MS, 200 * MS
    assert releases[:3] == [a[0] + d, a[1] + d, a[2] + d]
    assert releases[3] == a[3] + d + rto  # the lost one: one timeout more
    assert releases[4:7] == [a[3] + d + rto] * 3  # arrived within the timeout: held behind it
    assert releases[7] == a[7] + d  # arrived after: on time again
    assert releases[8] == releases[9] == a[8] + d + 2 * rto
    assert link.stats.retransmissions == 3
    assert link.pop_ready(a[3] + d + rto - 1) == [0, 1, 2]
    assert link.pop_ready(a[3] + d + rto) == [3, 4, 5, 6]


def test_random_losses_follow_the_same_rules() -> None:
    d, rto = 500 * MS, 200 * MS
    link: Link[int] = Link(LinkConfig(delay_s=0.5, loss=0.5, retransmit_timeout_s=0.2, seed=1))
    arrivals, releases = _push_all(link, 500, 10 * MS)
    rel = np.asarray(releases, dtype=np.int64)
    extra = rel - arrivals - d
    assert np.all(np.diff(rel) >= 0) and np.all(extra >= 0)
    first_lost = int(np.argmax(extra > 0))
    assert extra[first_lost] % rto == 0 and extra[first_lost] > 0  # whole timeouts, nothing blocked it
    # Every release is either whole timeouts after its own arrival + d, or the previous one (blocked).
    own = extra % rto == 0
    blocked = np.r_[False, rel[1:] == rel[:-1]]
    assert np.all(own | blocked)
    behind = arrivals[first_lost + 1 :] + d < rel[first_lost]
    assert behind[0] and np.all(rel[first_lost + 1 : first_lost + 1 + behind.sum()] >= rel[first_lost])


@pytest.mark.parametrize("loss", [0.05, 0.3, 0.6])
def test_retransmission_rate_matches_the_geometric_mean(loss: float) -> None:
    n = 20_000
    link: Link[int] = Link(LinkConfig(delay_s=0.1, loss=loss, seed=11))
    _push_all(link, n, 1 * MS)
    expected = loss / (1.0 - loss)
    sd = np.sqrt(loss) / (1.0 - loss) / np.sqrt(n)  # standard error of the mean lost attempts
    assert abs(link.stats.retransmissions / n - expected) < 5 * sd
    assert link.stats.dropped == 0 and len(link) == n


def test_retransmissions_are_capped() -> None:
    link: Link[int] = Link(LinkConfig(loss=0.1))
    link._rng_loss = _ScriptedLosses([10 * MAX_RETRANSMISSIONS])
    release = link.push(0, 0)
    assert release == MAX_RETRANSMISSIONS * 200 * MS
    assert link.stats.retransmissions == MAX_RETRANSMISSIONS


def test_udp_drops_about_the_loss_fraction_and_delivers_the_rest_on_time() -> None:
    n, loss = 20_000, 0.2
    link: Link[int] = Link(LinkConfig(delay_s=0.05, loss=loss, mode="udp", seed=5))
    arrivals, releases = _push_all(link, n, 1 * MS)
    dropped = [r is None for r in releases]
    assert sum(dropped) == link.stats.dropped
    sd = np.sqrt(loss * (1 - loss) / n)
    assert abs(link.stats.dropped / n - loss) < 5 * sd
    kept = [i for i in range(n) if not dropped[i]]
    assert all(releases[i] == int(arrivals[i]) + 50 * MS for i in kept)  # lost ones do not delay others
    assert link.stats.retransmissions == 0
    assert link.pop_ready(T0 + 10**12) == kept
    assert link.stats.delivered == len(kept)


def test_udp_jitter_reorders_and_pops_by_release_time() -> None:
    link: Link[int] = Link(LinkConfig(delay_s=0.05, jitter_s=0.05, mode="udp", seed=2))
    _, releases = _push_all(link, 1000, 1 * MS)
    assert all(r is not None for r in releases)
    assert any(b < a for a, b in zip(releases, releases[1:], strict=False))  # later pushes overtake
    popped = _drain(link, max(releases), 1 * MS)
    items = [item for _, item in popped]
    assert sorted(items) == list(range(1000)) and items != list(range(1000))
    assert all(t >= releases[item] for t, item in popped)  # never before its release
    order = [releases[i] for i in items]
    assert order == sorted(order)


def test_udp_ties_release_in_push_order() -> None:
    link: Link[str] = Link(LinkConfig(delay_s=0.01, mode="udp"))
    for item in "abcde":
        link.push(item, 1000)
    assert link.pop_ready(1000 + 10 * MS) == list("abcde")


@pytest.mark.parametrize("mode", ["tcp", "udp"])
def test_next_release_and_len(mode: str) -> None:
    link: Link[str] = Link(LinkConfig(delay_s=0.1, mode=mode))
    assert link.next_release_ns() is None and len(link) == 0
    link.push("late", 50 * MS)
    link.push("early" if mode == "udp" else "second", 0 if mode == "udp" else 60 * MS)
    assert len(link) == 2
    if mode == "udp":
        assert link.next_release_ns() == 100 * MS
        assert link.pop_ready(100 * MS) == ["early"]
        assert link.next_release_ns() == 150 * MS
    else:
        assert link.next_release_ns() == 150 * MS
        assert link.pop_ready(150 * MS) == ["late"]
        assert link.next_release_ns() == 160 * MS
    assert len(link) == 1
    link.pop_ready(10**12)
    assert link.next_release_ns() is None and len(link) == 0


def test_tcp_arrivals_out_of_order_still_deliver_in_push_order() -> None:
    link: Link[str] = Link(LinkConfig(delay_s=0.1))
    assert link.push("a", 50 * MS) == 150 * MS
    assert link.push("b", 0) == 150 * MS  # cannot overtake "a"
    assert link.pop_ready(150 * MS) == ["a", "b"]


@pytest.mark.parametrize("mode", ["tcp", "udp"])
def test_a_seed_fixes_the_schedule(mode: str) -> None:
    def schedule(seed: int) -> list[int | None]:
        link: Link[int] = Link(LinkConfig(delay_s=0.1, jitter_s=0.03, loss=0.2, mode=mode, seed=seed))
        return _push_all(link, 500, 2 * MS)[1]

    assert schedule(7) == schedule(7)
    assert schedule(7) != schedule(8)


def test_loss_does_not_change_the_jitter_draws() -> None:
    def latencies(loss: float) -> np.ndarray:
        link: Link[int] = Link(LinkConfig(delay_s=0.1, jitter_s=0.03, loss=loss, mode="udp", seed=4))
        arrivals, releases = _push_all(link, 300, 1000 * MS)  # far apart: no interaction
        return np.array([np.nan if r is None else r - a for a, r in zip(arrivals, releases, strict=True)])

    lossless, lossy = latencies(0.0), latencies(0.3)
    kept = ~np.isnan(lossy)
    assert 0 < kept.sum() < 300
    np.testing.assert_array_equal(lossless[kept], lossy[kept])


def test_float_times_are_rejected() -> None:
    link: Link[int] = Link(LinkConfig())
    with pytest.raises(TypeError):
        link.push(0, 1.5)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"delay_s": -0.1}, "delay_s"),
        ({"delay_s": float("nan")}, "delay_s"),
        ({"jitter_s": -1e-3}, "jitter_s"),
        ({"loss": -0.1}, "loss"),
        ({"loss": 1.0}, "loss"),
        ({"retransmit_timeout_s": 0.0}, "retransmit_timeout_s"),
        ({"retransmit_timeout_s": -0.2}, "retransmit_timeout_s"),
        ({"mode": "quic"}, "mode"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
    ],
)
def test_invalid_configs_are_rejected_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        LinkConfig(**kwargs)


# ---------------------------------------------------------------- scheduled faults (outage, delay step)


def _scheduled(mode: str, *events: LinkEvent, delay_s: float = 0.5) -> Link[int]:
    link: Link[int] = Link(LinkConfig(delay_s=delay_s, mode=mode, events=events))
    link.set_t0_ns(T0)
    return link


def test_tcp_outage_holds_items_and_releases_them_in_order_at_its_end() -> None:
    link = _scheduled("tcp", LinkEvent(at_s=1.0, kind="outage", duration_s=2.0))
    arrivals, releases = _push_all(link, 400, 10 * MS)  # arrivals 0 .. 3.99 s, releases 0.5 .. 4.49 s
    rel = np.array(releases, dtype=np.int64) - T0
    inside = (arrivals - T0 + 500 * MS >= 1000 * MS) & (arrivals - T0 + 500 * MS < 3000 * MS)
    assert inside.sum() == 200 and link.stats.held_by_outage == 200
    assert (rel[inside] == 3000 * MS).all()  # held to the end of the outage
    np.testing.assert_array_equal(rel[~inside], arrivals[~inside] - T0 + 500 * MS)  # others untouched
    popped = _drain(link, T0 + 5000 * MS, 1 * MS)
    assert [item for _, item in popped] == list(range(400))  # every item, in push order
    pop_t = np.array([t for t, _ in popped]) - T0
    assert not ((pop_t >= 1000 * MS) & (pop_t < 3000 * MS)).any(), "delivered during the outage"
    assert link.stats.dropped == 0


def test_udp_outage_drops_what_it_would_deliver_during_the_outage() -> None:
    link = _scheduled("udp", LinkEvent(at_s=1.0, kind="outage", duration_s=2.0))
    arrivals, releases = _push_all(link, 400, 10 * MS)
    release_t = arrivals - T0 + 500 * MS
    inside = (release_t >= 1000 * MS) & (release_t < 3000 * MS)
    assert all(r is None for r, i in zip(releases, inside, strict=True) if i)
    assert all(r == a + 500 * MS for r, a, i in zip(releases, arrivals, inside, strict=True) if not i)
    assert link.stats.dropped == 200 and link.stats.held_by_outage == 0
    assert link.pop_ready(T0 + 10_000 * MS) == [k for k in range(400) if not inside[k]]


def test_delay_step_up_applies_from_its_time_and_tcp_keeps_order_when_it_drops() -> None:
    link = _scheduled(
        "tcp",
        LinkEvent(at_s=1.0, kind="delay", delay_s=2.0),
        LinkEvent(at_s=2.0, kind="delay", delay_s=0.5),
    )
    arrivals, releases = _push_all(link, 300, 10 * MS)  # arrivals 0 .. 2.99 s
    t = arrivals - T0
    lat = np.array(releases, dtype=np.int64) - arrivals
    assert (lat[t < 1000 * MS] == 500 * MS).all()
    assert (lat[(t >= 1000 * MS) & (t < 2000 * MS)] == 2000 * MS).all()
    # After the drop back to 0.5 s the fast items queue behind the last slow one (released at 3.99 s) ...
    after = t >= 2000 * MS
    np.testing.assert_array_equal(lat[after], np.maximum(500 * MS, 3990 * MS - t[after]))
    # ... so nothing is reordered.
    assert (np.diff(np.array(releases)) >= 0).all()
    assert [item for _, item in _drain(link, T0 + 5000 * MS, 1 * MS)] == list(range(300))


def test_udp_delay_drop_lets_fast_items_overtake() -> None:
    link = _scheduled("udp", LinkEvent(at_s=1.0, kind="delay", delay_s=0.1))
    _push_all(link, 200, 10 * MS)
    items = link.pop_ready(T0 + 10_000 * MS)
    assert sorted(items) == list(range(200)) and items != list(range(200))


def test_events_wait_for_t0_and_count_from_it() -> None:
    cfg = LinkConfig(delay_s=0.5, events=(LinkEvent(at_s=1.0, kind="delay", delay_s=2.0),))
    unset: Link[int] = Link(cfg)
    assert unset.push(0, T0 + 5000 * MS) == T0 + 5500 * MS  # no t0 yet: the events do not apply
    link: Link[int] = Link(cfg)
    link.set_t0_ns(T0 + 1000 * MS)
    assert link.push(0, T0 + 1999 * MS) == T0 + 2499 * MS
    assert link.push(1, T0 + 2000 * MS) == T0 + 4000 * MS


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"at_s": 0.0, "kind": "cut"}, "kind"),
        ({"at_s": -1.0, "kind": "delay"}, "at_s"),
        ({"at_s": 1.0, "kind": "outage"}, "duration_s"),
        ({"at_s": 1.0, "kind": "delay", "delay_s": float("inf")}, "delay_s"),
    ],
)
def test_invalid_events_are_rejected_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        LinkEvent(**kwargs)


def test_scenario_link_events_reach_the_forward_and_backward_links() -> None:
    from common.assembly import backward_link, forward_link
    from common.scenario import ScenarioError, scenario_from_dict

    events = [
        {"at_s": 2.0, "kind": "outage", "duration_s": 2.0, "direction": "forward"},
        {"at_s": 5.0, "kind": "delay", "delay_s": 2.0},
    ]
    s = scenario_from_dict({"link": {"events": events}})
    assert forward_link(s).events == (
        LinkEvent(at_s=2.0, kind="outage", duration_s=2.0),
        LinkEvent(at_s=5.0, kind="delay", delay_s=2.0),
    )
    assert backward_link(s).events == (LinkEvent(at_s=5.0, kind="delay", delay_s=2.0),)
    for bad, key in (
        ({"at_s": 1.0, "kind": "outage"}, "duration_s"),
        ({"at_s": 1.0, "kind": "delay"}, "delay_s"),
        ({"at_s": 1.0, "kind": "cut"}, "kind"),
        ({"at_s": -1.0, "kind": "delay", "delay_s": 1.0}, "at_s"),
        ({"at_s": 1.0, "kind": "delay", "delay_s": 1.0, "extra": 1}, "extra"),
    ):
        with pytest.raises(ScenarioError, match=key) as exc:
            scenario_from_dict({"link": {"events": [bad]}})
        assert "\n" not in str(exc.value) and "$.link.events[0]" in str(exc.value), str(exc.value)
