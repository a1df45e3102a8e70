"""Wire messages: round trip, schema, and every rejection reason."""

import math
from collections import Counter

import msgspec
import numpy as np
import pytest

from common import keys
from common.messages import (
    MAX_PAYLOAD_BYTES,
    SCHEMA_VERSION,
    CopilotCommand,
    EmergencyStop,
    MasterCommand,
    Rejected,
    SlaveState,
    StartAnnouncement,
    StreamGuard,
    decode,
    encode,
)


def master(seq=0, epoch=5, station="master", **kw):
    fields = dict(
        station=station,
        epoch=epoch,
        seq=seq,
        send_ns=1_000,
        n_operators=2,
        state_m=[[0.5, 0.1, 0.0], [0.0, 0.0, 0.0], [0.2, 0.0, 0.0]],
    )
    fields.update(kw)
    return MasterCommand(**fields)


def slave_state(**kw):
    fields = dict(
        station="slave",
        epoch=1,
        seq=0,
        send_ns=10,
        ee_pos_m=[0.5, 0, 0.2],
        ee_vel_m_s=[0, 0, 0],
        force_n=[0, 0, 1.5],
        joint_pos_rad=[0.0] * 7,
    )
    fields.update(kw)
    return SlaveState(**fields)


def test_round_trip_every_type():
    msgs = [
        master(),
        CopilotCommand(station="copilot", epoch=1, seq=3, send_ns=9, state_m=[[0.0] * 3] * 3),
        slave_state(),
        StartAnnouncement(station="master", epoch=1, seq=1, send_ns=5, run_id="r", t0_ns=123),
        EmergencyStop(station="copilot", epoch=1, seq=0, send_ns=7, engaged=True, reason="operator button"),
    ]
    for m in msgs:
        assert decode(encode(m)) == m


def test_encoding_is_a_plain_msgpack_map_with_type_and_version():
    raw = msgspec.msgpack.decode(encode(master()))
    assert raw["type"] == "master_command" and raw["v"] == SCHEMA_VERSION == 4
    assert {"station", "epoch", "seq", "send_ns", "state_m", "n_operators", "sample_ns"} <= set(raw)
    assert {"operators_m", "operators_engaged"} <= set(raw)
    raw = msgspec.msgpack.decode(encode(slave_state()))
    assert {"sample_ns", "final_m", "authority", "engaged", "estop_engaged"} <= set(raw)


def test_v4_fields_round_trip_and_are_validated():
    """v4: each master operator's own command beside X_mc; the slave's sample time, executed command X_sc,
    authority and engaged pilots. Each is checked like the rest: shape, finite, range."""
    from common.messages import AUTHORITIES
    from common.safety import Authority

    assert AUTHORITIES == tuple(a.value for a in Authority)
    m = master(operators_m=[[0.5, 0.0, 0.2], [0.51, 0.01, 0.2]], operators_engaged=[True, False])
    st = slave_state(sample_ns=20, final_m=[0.5, 0.0, 0.2], authority="blend", engaged=["master/1"])
    assert decode(encode(m)) == m and decode(encode(st)) == st
    bad = [
        (master(operators_m=[[0.5, 0.0]], operators_engaged=[True]), "bad_shape"),
        (master(operators_m=[[0.5, 0.0, 0.2]], operators_engaged=[]), "bad_shape"),
        (master(operators_m=[[0.5, 0.0, 0.2]] * 17, operators_engaged=[True] * 17), "bad_shape"),
        (master(operators_m=[[math.nan, 0.0, 0.2]], operators_engaged=[True]), "non_finite"),
        (master(operators_m=[[20.0, 0.0, 0.2]], operators_engaged=[True]), "out_of_range"),
        (slave_state(final_m=[0.5, 0.0]), "bad_shape"),
        (slave_state(final_m=[math.inf, 0.0, 0.0]), "non_finite"),
        (slave_state(final_m=[11.0, 0.0, 0.0]), "out_of_range"),
        (slave_state(authority="pilot_x"), "out_of_range"),
        (slave_state(engaged=["x" * 33]), "out_of_range"),
        (slave_state(engaged=["m"] * 33), "out_of_range"),
        (slave_state(sample_ns=-1), "out_of_range"),
        (slave_state(send_ns=10, sample_ns=3_000_000_000), "out_of_range"),
    ]
    for msg, reason in bad:
        with pytest.raises(Rejected) as exc:
            decode(encode(msg))
        assert exc.value.reason == reason, (msg, exc.value.reason)


def tamper(msg, **changes):
    raw = msgspec.msgpack.decode(encode(msg))
    raw.update(changes)
    return msgspec.msgpack.encode(raw)


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"\xc1garbage", "malformed"),
        (tamper(master(), v=1), "bad_version"),
        (tamper(master(), sample_ns=-1), "out_of_range"),
        (tamper(master(), sample_ns=10**19), "out_of_range"),
        (tamper(master(), send_ns=5 * 10**9, sample_ns=10**9), "out_of_range"),  # published 4 s later
        (tamper(master(), extra_field=1), "malformed"),
        (tamper(master(), type="teleport"), "malformed"),
        (tamper(master(), seq="one"), "malformed"),
        (tamper(master(), state_m=[[0.0, 0.0, 0.0]] * 2), "bad_shape"),
        (tamper(master(), state_m=[[0.0, 0.0]] * 3), "bad_shape"),
        (tamper(master(), state_m=[[math.nan, 0.0, 0.0]] + [[0.0] * 3] * 2), "non_finite"),
        (tamper(master(), state_m=[[math.inf, 0.0, 0.0]] + [[0.0] * 3] * 2), "non_finite"),
        (tamper(master(), state_m=[[50.0, 0.0, 0.0]] + [[0.0] * 3] * 2), "out_of_range"),
        (tamper(master(), send_ns=0), "out_of_range"),
        (tamper(slave_state(), joint_pos_rad=[0.0] * 6), "bad_shape"),
        (b"\x00" * (MAX_PAYLOAD_BYTES + 1), "oversized"),
    ],
)
def test_rejections(payload, reason):
    with pytest.raises(Rejected) as exc:
        decode(payload)
    assert exc.value.reason == reason


def test_missing_field_rejected():
    raw = msgspec.msgpack.decode(encode(master()))
    del raw["state_m"]
    with pytest.raises(Rejected, match="malformed"):
        decode(msgspec.msgpack.encode(raw))


def test_wrong_type_on_a_stream():
    with pytest.raises(Rejected) as exc:
        decode(encode(slave_state()), MasterCommand)
    assert exc.value.reason == "wrong_type"


def _reason(g: StreamGuard, msg) -> str:
    with pytest.raises(Rejected) as exc:
        g.check(msg)
    return exc.value.reason


def test_stream_guard_sequence_epoch_and_station():
    """A stream is confirmed by three consecutive seqs; then each next seq is accepted at once; duplicates,
    older epochs and unknown stations are rejected; a restart is confirmed the same way."""
    g = StreamGuard({"master"})
    assert [_reason(g, master(seq=s)) for s in (0, 1)] == ["unconfirmed_epoch"] * 2
    assert g.counts() == {"unconfirmed_epoch": 2}
    g.check(master(seq=2))  # completes the run 0, 1, 2: its members are no longer counted
    assert g.counts() == {}
    g.check(master(seq=3))
    for bad, reason in [
        (master(seq=3), "duplicate_or_replay"),
        (master(seq=0), "duplicate_or_replay"),  # held, then part of the confirming run
        (master(seq=9, epoch=4), "old_epoch"),
        (master(station="mallory"), "unknown_station"),
    ]:
        assert _reason(g, bad) == reason
    # a restarted master: a new epoch, confirmed by its own run; the old boot's messages are then old
    assert [_reason(g, master(seq=s, epoch=6)) for s in (0, 1)] == ["unconfirmed_epoch"] * 2
    g.check(master(seq=4))  # until then the old stream still drives
    g.check(master(seq=2, epoch=6))
    g.check(master(seq=3, epoch=6))
    assert _reason(g, master(seq=5, epoch=5)) == "old_epoch"


def test_stream_guard_confirms_a_gap_by_a_run_and_keeps_its_window():
    """A lost message: the seq after the gap is held as `unconfirmed_jump` until a run of two (CONFIRM_JUMP)
    confirms the jump. Below the newest, a seq accepted before is `duplicate_or_replay`, one never accepted
    `out_of_order` (inside the window), and the window survives the jump."""
    g = StreamGuard({"master"})
    for seq in (10, 11, 12, 13):
        try:
            g.check(master(seq=seq))
        except Rejected:
            pass
    assert _reason(g, master(seq=15)) == "unconfirmed_jump"  # 14 was lost
    assert g.check(master(seq=16)).seq == 16 and g.counts() == {}  # the run 15, 16 confirms the jump
    g.check(master(seq=17))
    dup, late = "duplicate_or_replay", "out_of_order"
    assert [_reason(g, master(seq=s)) for s in (17, 16, 15, 14, 13, 12, 11, 9)] == [dup] * 3 + [late] + [
        dup
    ] * 3 + [late]
    W = StreamGuard.REPLAY_WINDOW
    for seq in range(18, 13 + W):  # 13 is now W − 1 behind: the window's last bit, still remembered
        g.check(master(seq=seq))
    assert _reason(g, master(seq=13)) == dup and g._last["master"][2].bit_length() <= W
    assert _reason(g, master(seq=14)) == late
    g.check(master(seq=13 + W))  # 13 is W behind, past the window: it cannot tell, and says replay
    assert [_reason(g, master(seq=s)) for s in (13, 14)] == [dup, late]
    g.check(master(seq=14 + W))
    assert _reason(g, master(seq=14)) == dup


def _confirmed_guard(**kw) -> StreamGuard:
    g = StreamGuard({"master"}, **kw)
    for seq in range(3):
        try:
            g.check(master(seq=seq))
        except Rejected:
            pass
    return g


def test_no_single_message_locks_a_stream():
    """After one forged message of any epoch and seq (one or two ahead of the genuine stream, far ahead,
    2**62, a newer or far newer epoch, a one-byte flip of the genuine epoch or seq), every genuine
    in-sequence message is still accepted, and the forged one is not."""
    rng = np.random.default_rng(7)
    held = Counter()
    for trial in range(3000):
        g = _confirmed_guard()
        flip = int(rng.integers(1, 256)) << (8 * int(rng.integers(0, 8)))
        forged = [
            master(seq=4),  # two ahead of the newest, one ahead of the genuine one about to arrive
            master(seq=3 + int(rng.integers(2, 1 << 20))),
            master(seq=2**62),
            master(seq=3, epoch=5 + int(rng.integers(1, 2**40))),
            master(seq=2 ^ flip),
            master(seq=2, epoch=5 ^ flip),
        ][trial % 6]
        try:
            g.check(forged)
            pytest.fail(f"forged {forged.epoch}/{forged.seq} accepted")
        except Rejected as exc:
            held[exc.reason] += 1
            reason = exc.reason
        for seq in range(3, 20):
            g.check(master(seq=seq))  # the genuine stream: raises if one is rejected
        if reason.startswith("unconfirmed"):
            assert g.counts() == {reason: 1}, (reason, g.counts())
    assert held["unconfirmed_jump"] > 1000 and held["unconfirmed_epoch"] > 500, held


def test_flipped_copies_of_the_genuine_stream_never_reject_a_genuine_message():
    """A flood's 3-byte-flipped copies of each genuine message (after it, as a flooder must send them),
    several per message: not one genuine message is rejected, and every flipped copy that executes is
    one whose epoch and seq are the genuine next ones (which no receiver can tell from genuine)."""
    rng = np.random.default_rng(11)
    g = _confirmed_guard()
    copies = Counter()
    for seq in range(3, 3000):
        genuine = master(seq=seq, send_ns=10**18 + seq)
        g.check(genuine)
        raw = bytearray(encode(genuine))
        for _ in range(5):
            bad = bytearray(raw)
            for i in rng.integers(0, len(bad), 3):
                bad[i] ^= int(rng.integers(1, 256))
            try:
                msg = g.check(decode(bytes(bad), MasterCommand))
            except Rejected as exc:
                copies[exc.reason] += 1
                continue
            assert (msg.epoch, msg.seq) == (5, seq + 1), (msg.epoch, msg.seq)
            copies["executed"] += 1
    # enough copies decode to test the guard (the rest fail decoding: v4's longer messages make it ~95 %)
    reached = ("duplicate_or_replay", "out_of_order", "old_epoch", "unconfirmed_epoch", "unconfirmed_jump")
    assert sum(copies[r] for r in reached) > 500, copies


def test_a_flood_of_unconfirmed_messages_is_bounded_and_a_genuine_restart_still_confirms():
    """Ten times MAX_HELD unconfirmed messages keep MAX_HELD of them; a genuine run still confirms."""
    g = StreamGuard({"master"})
    for k in range(10 * StreamGuard.MAX_HELD):
        with pytest.raises(Rejected):
            g.check(master(seq=k * 7, epoch=10 + k))
    assert len(g._held["master"]) == StreamGuard.MAX_HELD
    for seq in range(2):  # a genuine restart's first messages, after the flood
        assert _reason(g, master(seq=seq, epoch=10**6)) == "unconfirmed_epoch"
    g.check(master(seq=2, epoch=10**6))
    assert g._last["master"][:2] == (10**6, 2)


def test_a_fail_safe_message_is_accepted_unconfirmed_without_moving_the_stream():
    """The emergency stop's guard (common.assembly): an engaging stop from an unconfirmed sender executes at
    once; a reset needs its sender's stream confirmed by two in-sequence messages."""
    from common.assembly import estop_engages

    g = StreamGuard({"master"}, confirm_run=2, fail_safe=estop_engages)

    def stop(seq: int, engaged: bool, epoch: int = 9) -> EmergencyStop:
        return EmergencyStop(station="master", epoch=epoch, seq=seq, send_ns=1, engaged=engaged)

    assert _reason(g, stop(0, False)) == "unconfirmed_epoch"  # a lone reset is not executed
    g.check(stop(5, True))  # a stop always is, and moves nothing
    assert "master" not in g._last
    g.check(stop(6, False))  # stop, then its reset: two in sequence, confirmed
    assert _reason(g, stop(10, False)) == "unconfirmed_jump"
    g.check(stop(7, True))
    g.check(stop(2**62, True))  # a forged stop far ahead stops the robot, but locks nothing
    g.check(stop(8, False))
    # No stream state drops a stop: forged resets confirming a far newer epoch (or a sender whose clock runs
    # ahead), a replay of an accepted seq, a copy of a held one: every engaging stop still executes.
    assert _reason(g, stop(0, False, epoch=2**62)) == "unconfirmed_epoch"
    assert not g.check(stop(1, False, epoch=2**62)).engaged  # a run of two: that forged epoch is the stream
    for late in (stop(9, True), stop(8, True), stop(1, True, epoch=2**62), stop(5, True, epoch=2**62)):
        assert g.check(late).engaged, late


def test_a_forged_message_above_a_confirming_run_never_executes():
    """A run ends at the arriving message: a forged one held just above it, at a start, a restart or a gap,
    is never what executes, and the genuine message of that seq executes in its place."""
    forged = {"n_operators": 99}
    for before, gap in (([], []), ([0, 1, 2], [5])):  # a sender's start; a gap (5 lost) in a confirmed stream
        g = StreamGuard({"master"})
        for seq in before:
            try:
                g.check(master(seq=seq))
            except Rejected:
                pass
        first = before[-1] + 1 if before else 0
        genuine = [q for q in range(first, first + 6) if q not in gap]
        out = []
        for k, seq in enumerate(genuine):
            if k == 1:  # a forged copy two ahead arrives early
                try:
                    g.check(master(seq=genuine[k + 1], **forged))
                except Rejected:
                    pass
            try:
                out.append(g.check(master(seq=seq)))
            except Rejected:
                pass
        assert out and all(m.n_operators == 2 for m in out), [(m.seq, m.n_operators) for m in out]
        assert out[-1].seq == genuine[-1]


def test_a_lossy_jittery_udp_link_keeps_the_stream_within_the_watchdog():
    """Every lost or overtaken message makes a jump that a run of CONFIRM_JUMP confirms: with 20 % loss and
    30 ms of jitter at 100 Hz for 30 s, commands still execute at least every 200 ms (the default watchdog),
    and at least 70 % of the ones the confirm-at-once guard of before would have executed."""
    from common.link import Link, LinkConfig

    executed = {}
    for confirm in (1, None):
        link = Link(LinkConfig(delay_s=0.5, jitter_s=0.03, loss=0.2, mode="udp", seed=3))
        g = StreamGuard({"master"}) if confirm is None else StreamGuard({"master"}, confirm_run=1)
        t = []
        for k in range(3000):
            now_ns = k * 10_000_000
            link.push(master(seq=k, epoch=1), now_ns)
            for m in link.pop_ready(now_ns):
                try:
                    g.check(m)
                    t.append(now_ns)
                except Rejected:
                    pass
        executed[confirm] = np.asarray(t)
    ours = executed[None]
    assert np.diff(ours[ours > 1e9]).max() < 200e6, np.diff(ours).max() / 1e6
    assert len(ours) >= 0.7 * len(executed[1]), (len(ours), len(executed[1]))


def test_key_expressions_live_under_teleop_and_match():
    ks = [
        keys.master_command("r"),
        keys.copilot_command("r"),
        keys.slave_state("r"),
        keys.start("r"),
        keys.alive("r", "slave", "slave"),
    ]
    assert all(k.startswith("teleop/r/") for k in ks)
    assert keys.matches(keys.master_commands("r"), keys.master_command("r"))
    assert not keys.matches(keys.master_commands("r"), keys.copilot_command("r"))
    assert keys.matches(keys.alive_all("r"), keys.alive("r", "slave", "slave"))
    with pytest.raises(ValueError):
        keys.run_root("a/b")
