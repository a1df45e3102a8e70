"""The live-source framework's pure parts: position mapping, the recorded sample, the console's message
checks and the shared-memory hand-over."""

from __future__ import annotations

import json
import math
import multiprocessing

import numpy as np
import pytest

from teleoperators.console.protocol import PageEstop, PageSample, Refused, TokenBucket, parse_frame
from teleoperators.live import (
    LiveOperator,
    MappingConfig,
    Sample,
    initial_state,
    map_position,
    row_sample,
    sample_row,
)
from teleoperators.slot import BlobSlot, SampleSlot

CFG = MappingConfig(
    scale=2.0,
    workspace_min_m=(0.25, -0.4, 0.18),
    workspace_max_m=(0.85, 0.4, 0.70),
    max_speed_m_s=0.25,
    control_dt_s=0.01,
)
STEP_MAX = CFG.max_speed_m_s * CFG.control_dt_s


def _run(state, samples, age_s=0.0):
    out = []
    for s in samples:
        state = map_position(state, s, age_s, CFG)
        out.append(state)
    return state, out


def test_engaging_is_bumpless_and_motion_is_scaled() -> None:
    """The first engaged tick commands where the command already was, wherever the device is; then the
    command moves `scale` times the device's motion from that point."""
    state = initial_state((0.5, 0.0, 0.2), CFG)
    state = map_position(state, Sample(0, (0.9, -0.7, 1.3), enable=True), 0.0, CFG)
    assert state.engaged and state.command_m == (0.5, 0.0, 0.2)
    state, _ = _run(state, [Sample(k, (0.91, -0.7, 1.3), enable=True) for k in range(1, 20)])
    assert state.command_m == pytest.approx((0.52, 0.0, 0.2), abs=1e-12)


def test_every_tick_moves_at_most_max_speed_dt_even_when_the_device_jumps() -> None:
    state = initial_state((0.5, 0.0, 0.3), CFG)
    device = [Sample(0, (0.0, 0.0, 0.0), True)] + [Sample(k, (0.1, 0.05, -0.02), True) for k in range(1, 120)]
    _, states = _run(state, device)
    steps = np.diff(np.array([s.command_m for s in states]), axis=0)
    assert np.linalg.norm(steps, axis=1).max() <= STEP_MAX * (1 + 1e-12)
    assert states[-1].command_m == pytest.approx((0.7, 0.1, 0.26), abs=1e-12)  # reached: 2 × the motion


def test_the_clutch_indexes_and_re_engaging_resumes_from_the_command() -> None:
    """Clutch open: the device moves back, the command stays; closed again, motion continues from there.
    Released and re-engaged elsewhere: no jump either."""
    state = initial_state((0.5, 0.0, 0.3), CFG)
    state, _ = _run(state, [Sample(k, (0.01 * min(k, 5), 0.0, 0.0), True) for k in range(60)])
    held = state.command_m
    assert held == pytest.approx((0.6, 0.0, 0.3), abs=1e-12)
    state, states = _run(
        state, [Sample(30 + k, (0.05 - 0.01 * k, 0.0, 0.0), True, clutch=True) for k in range(6)]
    )
    assert all(s.engaged and s.command_m == held for s in states)
    state, _ = _run(state, [Sample(40 + k, (0.01 * min(k, 3), 0.0, 0.0), True) for k in range(30)])
    assert state.command_m == pytest.approx((0.66, 0.0, 0.3), abs=1e-12)
    state, _ = _run(state, [Sample(80, (0.3, 0.3, 0.3), False)])
    assert not state.engaged and state.command_m == pytest.approx((0.66, 0.0, 0.3), abs=1e-12)
    state = map_position(state, Sample(81, (-0.4, 0.2, 0.1), True), 0.0, CFG)
    assert state.engaged and state.command_m == pytest.approx((0.66, 0.0, 0.3), abs=1e-12)


def test_the_command_never_leaves_the_safety_workspace() -> None:
    state = initial_state((2.0, -3.0, 0.0), CFG)  # a start outside: clipped in
    lo, hi = np.array(CFG.workspace_min_m), np.array(CFG.workspace_max_m)
    assert np.all(np.array(state.command_m) >= lo) and np.all(np.array(state.command_m) <= hi)
    rng = np.random.default_rng(3)
    walk = np.cumsum(rng.normal(0.0, 0.05, size=(400, 3)), axis=0)
    _, states = _run(state, [Sample(k, tuple(p), True) for k, p in enumerate(walk)])
    cmd = np.array([s.command_m for s in states])
    assert np.all(cmd >= lo) and np.all(cmd <= hi)
    assert np.isclose(cmd, hi).any() or np.isclose(cmd, lo).any()  # the walk does reach the walls


def test_a_late_heartbeat_or_no_sample_releases_the_pilot_at_that_tick() -> None:
    state = initial_state((0.5, 0.0, 0.3), CFG)
    state = map_position(state, Sample(0, (0.0, 0.0, 0.0), True), CFG.heartbeat_timeout_s, CFG)
    assert state.engaged  # exactly the timeout: still fresh
    assert not map_position(state, Sample(1, (0.0, 0.0, 0.0), True), 0.1001, CFG).engaged
    assert not map_position(state, None, -1.0, CFG).engaged


def test_the_recorded_row_reads_back_exactly_and_drives_the_same_command() -> None:
    rng = np.random.default_rng(0)
    samples = [Sample(k, tuple(rng.normal(0, 0.1, 3)), bool(k % 7), bool(k % 11 == 0)) for k in range(200)]
    ages = rng.uniform(0, 0.15, 200)
    live, replay = LiveOperator("m", CFG, (0.5, 0.0, 0.3)), LiveOperator("m", CFG, (0.5, 0.0, 0.3))
    for k, (s, a) in enumerate(zip(samples, ages, strict=True)):
        sample = None if k % 50 == 3 else s
        live.hand_over(sample, a if sample else -1.0)
        row = json.loads(json.dumps(live.last_row))  # as the signals file stores it
        replay.hand_over(*row_sample(row))
        assert np.array_equal(live.position_m(0.0), replay.position_m(0.0))
        assert live.engaged(0.0) == replay.engaged(0.0)
    assert row_sample(sample_row(None, -1.0)) == (None, math.inf)


def _frame(**override) -> str:
    """A page's sample frame with some fields replaced (None: removed); json.dumps writes NaN, Infinity."""
    msg = {
        "type": "sample",
        "seq": 6,
        "t_ms": 1.5e12,
        "x": 0.1,
        "y": -0.2,
        "z": 0,
        "enable": True,
        "drag": False,
    }
    msg.update(override)
    return json.dumps({k: v for k, v in msg.items() if v is not None})


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("x" * 600, "oversized"),
        (_frame(type="sample" + "é" * 300), "oversized"),  # 512 characters or fewer, more bytes
        ("{not json", "malformed"),
        ("[1, 2]", "malformed"),
        (_frame(t_ms=None), "malformed"),
        (_frame(more=1), "malformed"),
        (_frame(seq=1.5), "malformed"),
        (_frame(x=True), "malformed"),
        (_frame(enable=1), "malformed"),
        (_frame(x=math.nan), "non_finite"),
        (_frame(y=math.inf), "non_finite"),
        (_frame(z=1e308), "out_of_range"),
        (_frame(seq=-2), "out_of_range"),
        (_frame(seq=5), "out_of_order"),
        ('{"type": "estop", "engage": "yes"}', "malformed"),
        ('{"type": "drive", "x": 1}', "malformed"),
    ],
)
def test_every_bad_frame_is_refused_with_its_reason(text: str, reason: str) -> None:
    with pytest.raises(Refused) as exc:
        parse_frame(text, last_seq=5, max_bytes=512, range_m=2.0)
    assert exc.value.reason == reason


def test_good_frames_parse() -> None:
    got = parse_frame(_frame(), last_seq=5, max_bytes=512, range_m=2.0)
    assert got == PageSample(6, 1.5e12, (0.1, -0.2, 0.0), True, False)
    estop = parse_frame('{"type": "estop", "engage": false}', last_seq=5, max_bytes=512, range_m=2.0)
    assert estop == PageEstop(False)


def test_the_token_bucket_allows_its_rate_and_burst_only() -> None:
    bucket = TokenBucket(rate_hz=100.0, burst=10)
    assert sum(bucket.take(0.0) for _ in range(50)) == 10  # a burst at once
    taken = sum(bucket.take(k * 1e-4) for k in range(1, 10001))  # 10,000 a second for 1 s
    assert taken == pytest.approx(100, abs=2)


def _write_forever(path, stop) -> None:
    writer = SampleSlot(path)
    k = 0
    while not stop.is_set():
        k += 1
        writer.write(k, k, (float(k), float(k), float(k)), bool(k % 2), False, True, k, bool(k % 3))


def test_the_slot_never_hands_over_a_torn_sample(tmp_path) -> None:
    """A writer process (as the console's server is) rewrites the slot as fast as it can with x = y = z =
    seq; every read in this process is whole."""
    SampleSlot(tmp_path / "s", create=True)
    reader = SampleSlot(tmp_path / "s")
    ctx = multiprocessing.get_context("fork")
    stop = ctx.Event()
    proc = ctx.Process(target=_write_forever, args=(tmp_path / "s", stop))
    proc.start()
    try:
        seen = set()
        while len(seen) < 5000:
            r = reader.read()
            if r.seq == -1:  # the writer has not written yet
                continue
            assert r.seq == r.recv_ns == r.estop_requests and r.device_m == (r.seq,) * 3
            assert r.seq < 0 or r.enable == bool(r.seq % 2)
            seen.add(r.seq)
    finally:
        stop.set()
        proc.join(10)
    views = BlobSlot(tmp_path / "v", create=True)
    views.write(b'{"a": 1}')
    assert BlobSlot(tmp_path / "v").read() == (2, b'{"a": 1}')
    with pytest.raises(ValueError, match="exceed"):
        views.write(b"x" * 20000)


def test_each_console_press_is_a_new_estop_epoch_that_confirms_after_a_command_line_reset() -> None:
    """`teleop estop --as master` sends as "master" with its own (newer) epoch; a console press after it must
    not be refused as an old epoch: each press is a new epoch (its first tick), and its repeats confirm it."""
    from common.assembly import estop_engages
    from common.messages import EmergencyStop, Rejected, StreamGuard
    from common.pilot_view import ESTOP_REPEATS, EstopButton

    guard = StreamGuard({"master", "copilot", "slave"}, confirm_run=2, fail_safe=estop_engages)
    button, out = EstopButton("master"), []
    publish = lambda _channel, msg: out.append(msg)  # noqa: E731

    def executed(msgs) -> list[bool]:
        """What the guard lets through, in order (held, unconfirmed or old messages are not)."""
        done = []
        for m in msgs:
            try:
                done.append(guard.check(m).engaged)
            except Rejected:
                pass
        return done

    button.press(True, "console")
    for k in range(ESTOP_REPEATS):
        button.send_due(publish, 1_000 + k)
    assert [(m.epoch, m.seq, m.engaged) for m in out] == [(1_000, k, True) for k in range(ESTOP_REPEATS)]
    cli = [EmergencyStop(station="master", epoch=5_000, seq=k, send_ns=0, engaged=False) for k in range(3)]
    out.clear()
    button.press(False, "console")
    for k in range(ESTOP_REPEATS):
        button.send_due(publish, 9_000 + k)
    assert {m.epoch for m in out} == {9_000}
    assert executed(cli) == [False, False], "the command line's reset confirms at its second message"
    assert executed(out) == [False, False], "the console's reset after the command line's was refused"
