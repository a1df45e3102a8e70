"""Device pilots without hardware: an SDL virtual pad, the keyboard under Xvfb, canned SpaceMouse reports,
and the simulated haptic device closing the loop through a master station.

Each test drives the reader in real time and checks functional facts tick by tick (on the ticks where the
pilot was engaged: a busy machine may starve the reader for a while, which releases the pilot, as it
should), never wall-clock bounds.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
from harness import need

from common.signals import SignalLog
from teleoperators.devices import DeviceError, DeviceFeed, hand_force, require
from teleoperators.live import LiveOperator, MappingConfig

DT_S = 0.01
MAX_SPEED_M_S = 0.25
RATE_M_S = 0.1
LO, HI = (0.25, -0.4, 0.18), (0.85, 0.4, 0.7)


class FakeStation:
    """What a feed needs of a station: its operators, e-stop requests, rendered force, signals."""

    def __init__(self, op: LiveOperator) -> None:
        self.operators = [op]
        self.estops: list[tuple[bool, str]] = []
        self.rendered_force_n = np.zeros(3)
        self.signals = SignalLog("master")

    def request_estop(self, engaged: bool, reason: str) -> None:
        self.estops.append((engaged, reason))


def _operator(source: str, control: str = "rate", rate: float = RATE_M_S) -> LiveOperator:
    cfg = MappingConfig(1.0, LO, HI, MAX_SPEED_M_S, DT_S, control=control, max_rate_m_s=rate)
    return LiveOperator("master_1", cfg, start_m=(0.55, 0.0, 0.3), source=source)


def _ticks(feed: DeviceFeed, op: LiveOperator, n: int, station: FakeStation | None = None):
    """n ticks 10 ms apart in real time; per tick (command, engaged)."""
    out = []
    for _ in range(n):
        now = time.time_ns()
        feed.before_step(now)
        out.append((np.array(op.state.command_m), op.state.engaged))
        feed.after_step(now)
        time.sleep(DT_S)
    return out


def _steps_while_engaged(rows) -> np.ndarray:
    """Per-tick command steps on ticks engaged after an engaged tick."""
    return np.array([b[0] - a[0] for a, b in zip(rows, rows[1:], strict=False) if a[1] and b[1]])


def _sig(log: SignalLog, name: str) -> tuple[np.ndarray, np.ndarray]:
    return log.signals[name].t_ns, log.signals[name].values


def _until(pred, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, "the device never got there"
        time.sleep(0.01)


def test_a_missing_extra_is_a_one_line_error_naming_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "pynput", None)  # as if not installed
    with pytest.raises(DeviceError, match=r'needs the pynput package: pip install -e "\.\[devices\]"'):
        require("keyboard")


def test_hand_force_is_clamped_and_zero_when_disengaged():
    assert hand_force((0, 0, 30.0), True, 12.0) == (0.0, 0.0, 12.0)
    assert hand_force((3.0, 0, 4.0), True, 12.0) == (3.0, 0.0, 4.0)
    assert hand_force((0, 0, 5.0), False, 12.0) == (0.0, 0.0, 0.0)
    assert hand_force((0, 0, float("nan")), True, 12.0) == (0.0, 0.0, 0.0)


# ---------------------------------------------------------------- gamepad (SDL virtual joystick)


@pytest.fixture
def pad(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    from teleoperators.gamepad.driver import GamepadReader

    op = _operator("gamepad")
    station = FakeStation(op)
    reader = GamepadReader("master_1", SimpleNamespace(device_index=0, max_force_n=None))
    reader.start()
    _until(lambda: reader.pg is not None)
    from sdl_virtual import VirtualPad

    vpad = VirtualPad()
    _until(lambda: reader.latest().connected)
    feed = DeviceFeed(station, [op], {"master_1": reader}, {"master_1": reader.max_force_n})
    yield SimpleNamespace(op=op, station=station, reader=reader, vpad=vpad, feed=feed)
    vpad.detach()
    reader.close()


def test_gamepad_sticks_drive_at_the_mapped_rate_only_while_the_deadman_is_held(pad):
    pad.vpad.axis(1, -1.0)  # left stick fully up: +x
    rows = _ticks(pad.feed, pad.op, 20)
    assert not any(e for _, e in rows) and np.array_equal(rows[0][0], rows[-1][0])  # no deadman: nothing
    pad.vpad.button(9, True)  # LB: the deadman
    rows = _ticks(pad.feed, pad.op, 40)
    steps = _steps_while_engaged(rows)
    assert len(steps) >= 10
    np.testing.assert_allclose(steps, np.tile([RATE_M_S * DT_S, 0, 0], (len(steps), 1)), atol=1e-12)
    pad.vpad.button(9, False)
    rows = _ticks(pad.feed, pad.op, 10)
    assert not rows[-1][1] and np.array_equal(rows[-2][0], rows[-1][0])  # released: the command holds


def test_gamepad_full_deflection_on_every_axis_stops_at_the_speed_limit(pad):
    pad.op.cfg = MappingConfig(1.0, LO, HI, MAX_SPEED_M_S, DT_S, control="rate", max_rate_m_s=MAX_SPEED_M_S)
    for axis in (0, 1, 3):
        pad.vpad.axis(axis, -1.0)
    pad.vpad.button(9, True)
    steps = _steps_while_engaged(_ticks(pad.feed, pad.op, 30))
    assert len(steps) >= 10
    np.testing.assert_allclose(np.linalg.norm(steps, axis=1), MAX_SPEED_M_S * DT_S, rtol=1e-9)


def test_gamepad_estop_button_and_unplugging(pad):
    pad.vpad.button(9, True)
    _ticks(pad.feed, pad.op, 5)
    pad.vpad.button(1, True)  # B: e-stop
    _until(lambda: pad.reader.latest().estop_presses == 1)
    _ticks(pad.feed, pad.op, 2)
    assert pad.station.estops == [(True, "gamepad master_1")]
    pad.vpad.detach()
    _until(lambda: not pad.reader.latest().connected)
    rows = _ticks(pad.feed, pad.op, 3)
    assert not any(e for _, e in rows)


def test_gamepad_rumble_follows_the_rendered_force(pad):
    pad.vpad.button(9, True)
    _ticks(pad.feed, pad.op, 5)
    for f in (2.0, 5.0, 8.0, 0.0):
        pad.station.rendered_force_n = np.array([0.0, 0.0, f])
        _ticks(pad.feed, pad.op, 8)
        want = f / 10.0  # full rumble at the gamepad's 10 N
        if want == 0.0:
            assert pad.vpad.recorded_rumbles()[-1] == (0.0, 0.0)
        else:
            _until(lambda w=want: abs(pad.vpad.recorded_rumbles()[-1][0] - w) < 1e-3)
    pad.vpad.button(9, False)  # disengaged: no force at the hand, whatever the station renders
    pad.station.rendered_force_n = np.array([0.0, 0.0, 6.0])
    _ticks(pad.feed, pad.op, 8)
    assert pad.vpad.recorded_rumbles()[-1] == (0.0, 0.0)
    _, forces = _sig(pad.station.signals, "master_1_force")
    assert forces[-1].tolist() == [0.0, 0.0, 0.0]


# ---------------------------------------------------------------- keyboard (pynput under Xvfb)


@pytest.fixture
def xserver(monkeypatch):
    need(shutil.which("Xvfb") is not None and shutil.which("xdotool") is not None,
         "needs Xvfb and xdotool (apt-get install xvfb xdotool; .ci/run installs them)")  # fmt: skip
    display = f":{100 + os.getpid() % 800}"
    x = subprocess.Popen(["Xvfb", display, "-screen", "0", "320x240x24", "-nolisten", "tcp"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    monkeypatch.setenv("DISPLAY", display)
    _until(lambda: subprocess.run(["xdotool", "getmouselocation"], capture_output=True).returncode == 0)
    yield display
    x.terminate()
    x.wait(timeout=10)


def _keys(*args: str) -> None:
    subprocess.run(["xdotool", *args], check=True)


def test_keyboard_keys_drive_the_space_bar_is_the_deadman_and_esc_stops(xserver):
    from teleoperators.keyboard.driver import KeyboardReader

    op = _operator("keyboard")
    station = FakeStation(op)
    reader = KeyboardReader("master_1", SimpleNamespace())
    reader.start()
    try:
        _until(lambda: reader.latest().connected)
        feed = DeviceFeed(station, [op], {"master_1": reader}, {"master_1": 0.0})
        _keys("keydown", "a")  # +y, but no deadman yet
        rows = _ticks(feed, op, 10)
        assert not any(e for _, e in rows)
        _keys("keydown", "space")
        _until(lambda: reader.latest().sample.enable)
        steps = _steps_while_engaged(_ticks(feed, op, 30))
        assert len(steps) >= 10
        np.testing.assert_allclose(steps, np.tile([0, RATE_M_S * DT_S, 0], (len(steps), 1)), atol=1e-12)
        _keys("keydown", "s")  # −x as well: both axes at the rate
        _until(lambda: reader.latest().sample.device_m[0] == -1.0)
        steps = _steps_while_engaged(_ticks(feed, op, 20))
        np.testing.assert_allclose(
            steps[-5:], np.tile([-RATE_M_S * DT_S, RATE_M_S * DT_S, 0], (5, 1)), atol=1e-12
        )
        _keys("keyup", "space")
        _until(lambda: not reader.latest().sample.enable)
        rows = _ticks(feed, op, 3)
        assert not rows[-1][1]
        _keys("keyup", "a", "keyup", "s", "key", "Escape")
        _until(lambda: reader.latest().estop_presses == 1)
        _ticks(feed, op, 2)
        assert station.estops == [(True, "keyboard master_1")]
    finally:
        reader.close()
        _keys("key", "shift")  # pynput's X11 listener ends at the next event after its stop
        reader.listener.join(timeout=10)


# ---------------------------------------------------------------- SpaceMouse (canned HID reports)


class CannedHID:
    """easyhid's device as pyspacemouse uses it, replaying queued reports; `gone` = unplugged."""

    product_string, manufacturer_string, release_number, serial_number = (
        "SpaceNavigator",
        "3Dconnexion",
        1,
        "",
    )

    def __init__(self) -> None:
        self.reports: list[bytes] = []
        self.gone = False

    def open(self) -> None: ...
    def close(self) -> None: ...
    def set_nonblocking(self, value) -> None: ...

    def read(self, n: int) -> bytes:
        if self.gone:
            raise OSError("device disconnected")
        return self.reports.pop(0) if self.reports else b""


def _translation(x: int, y: int, z: int) -> bytes:
    """A SpaceNavigator translation report (channel 1): HID x, y, z as int16, full scale ±350."""
    return bytes([1]) + np.array([x, y, z], dtype="<i2").tobytes()


@pytest.mark.parametrize("control", ["rate", "position"])
def test_spacemouse_reports_drive_the_command_with_deadman_and_clutch(control):
    pytest.importorskip("easyhid", reason="needs hidapi (apt-get install libhidapi-libusb0)")
    from pyspacemouse.api import _create_and_open_device
    from pyspacemouse.loader import get_device_specs
    from pyspacemouse.types import AxisConvention

    from teleoperators.spacemouse.config import POSITION_RANGE_M
    from teleoperators.spacemouse.driver import SpaceMouseReader

    hid = CannedHID()

    def opener():  # pyspacemouse's own device class over the canned reports, in ROS's axis convention
        spec = get_device_specs()["SpaceNavigator"]
        return _create_and_open_device(spec=spec, hid_device=hid, axis_convention=AxisConvention.ROS)

    op = _operator("spacemouse", control=control)
    station = FakeStation(op)
    reader = SpaceMouseReader("master_1", SimpleNamespace(control_mode=control, device_index=0), opener)
    reader.start()
    try:
        _until(lambda: reader.latest().connected)
        feed = DeviceFeed(station, [op], {"master_1": reader}, {"master_1": 0.0})
        hid.reports += [bytes([3, 0b01, 0])]  # left button: the deadman
        _until(lambda: reader.latest().sample.enable)
        start = _ticks(feed, op, 5)[-1][0]
        hid.reports += [_translation(0, -350, 0)]  # pushed fully away from the user: +x (ROS)
        _until(lambda: reader.latest().sample.device_m[0] > 0)
        rows = _ticks(feed, op, 30)
        if control == "rate":
            steps = _steps_while_engaged(rows)
            np.testing.assert_allclose(steps[-10:], np.tile([RATE_M_S * DT_S, 0, 0], (10, 1)), atol=1e-12)
        else:  # the cap's full deflection stands for POSITION_RANGE_M: reached at the speed limit
            np.testing.assert_allclose(rows[-1][0], start + [POSITION_RANGE_M, 0, 0], atol=1e-12)
        hid.reports += [bytes([3, 0b11, 0])]  # clutch as well: the command holds
        _until(lambda: reader.latest().sample.clutch)
        rows = _ticks(feed, op, 10)
        assert rows[-1][1] and np.array_equal(rows[-2][0], rows[-1][0])
        hid.gone = True  # unplugged
        _until(lambda: not reader.latest().connected)
        assert not _ticks(feed, op, 2)[-1][1]
    finally:
        reader.close()


# ---------------------------------------------------------------- haptic (simulated device, a real master)


def test_the_simulated_haptic_device_closes_the_loop_through_a_master():
    """The device's handle drives a master (position control); the force the device receives is the
    master's rendered force, clamped to the device, zero once the pilot lets go or the force stream stops."""
    from common.assembly import master_operators
    from common.messages import SlaveState
    from common.scenario import scenario_from_dict
    from master_station.config import MasterConfig
    from master_station.station import MasterStation
    from teleoperators.devices import start_devices

    s = scenario_from_dict({
        "masters": [{"source": "haptic_sim"}], "copilot": {"enabled": False}, "task": {"target": False},
        "arbitration": {"mode": "master_only"},
    })  # fmt: skip
    cfg = MasterConfig.from_scenario(s)
    cfg = type(cfg)(**{**cfg.__dict__, "force_source": "direct_reflection"})  # a force we choose
    t0 = time.time_ns()
    station = MasterStation(cfg, master_operators(s), t0_ns=t0, epoch=1, signals=SignalLog("master"))
    feed = start_devices(station, s, list(s.masters))
    device = feed.readers["master_1"].device
    device.hand_m = lambda t: (0.02 * min(t, 1.0), 0.0, 0.0)  # the hand moves 2 cm along x over 1 s
    published = []

    def tick(force_z: float | None, k: int) -> None:
        now = time.time_ns()
        if force_z is not None:  # a slave state with the contact force, as the backward link delivers
            rest = {"ee_pos_m": [0.55, 0, 0.2], "ee_vel_m_s": [0, 0, 0], "joint_pos_rad": [0.0] * 7}
            ids = {"station": "slave", "epoch": 1, "seq": k, "send_ns": now, "sample_ns": now}
            st = SlaveState(**ids, force_n=[0, 0, force_z], **rest)
            station.receive(st, now)
        feed.before_step(now)
        station.step(now, lambda ch, m: published.append(m))
        feed.after_step(now)
        time.sleep(DT_S)

    try:
        _until(lambda: feed.readers["master_1"].latest().connected)
        for k in range(150):  # 1.5 s, the force ramps to 20 N (beyond the device's 12 N)
            tick(min(20.0, 0.2 * k), k)
        t, rendered = _sig(station.signals, "force_rendered")
        _, to_hand = _sig(station.signals, "master_1_force")
        engaged = _sig(station.signals, "engaged")[1][:, 0] > 0
        want = np.array([hand_force(f, e, 12.0) for f, e in zip(rendered, engaged, strict=True)])
        np.testing.assert_allclose(to_hand, want, atol=1e-12)
        assert to_hand[:, 2].max() == 12.0 and rendered[:, 2].max() > 12.0
        _until(lambda: device.received() and device.received()[-1][1] == tuple(to_hand[-1]))
        got = {f for _, f in device.received()}
        assert {tuple(f) for f in to_hand[engaged]} - got <= {
            tuple(to_hand[engaged][0])
        }  # each sent, bar a first
        # the handle (pushed back by the force it renders) drove the command: x moved with the hand
        x = np.array([m.state_m[0][0] for m in published])
        assert x[-1] - x[0] > 0.015
        device.deadman = False  # the pilot lets go: zero at the next tick
        _until(lambda: not feed.readers["master_1"].latest().sample.enable)
        tick(20.0, 200)
        assert _sig(station.signals, "master_1_force")[1][-1].tolist() == [0.0, 0.0, 0.0]
        device.deadman = True
        _until(lambda: feed.readers["master_1"].latest().sample.enable)
        tick(5.0, 201)
        assert _sig(station.signals, "master_1_force")[1][-1][2] == 5.0
        for k in range(40):  # no slave state for 0.4 s: the force stream is stale, the master renders 0
            tick(None, 300 + k)
        assert _sig(station.signals, "master_1_force")[1][-1].tolist() == [0.0, 0.0, 0.0]
    finally:
        feed.close()


# ---------------------------------------------------------------- a device session, recorded and replayed

HAPTIC_SCENARIO = """
name = "haptic_test"
duration_s = 4.0
[[masters]]
source = "haptic_sim"
[[masters]]
tremor_m = 1e-4
[copilot]
enabled = false
[task]
target = false
[arbitration]
mode = "master_only"
"""


def test_a_device_session_is_recorded_per_tick_and_replays_bit_for_bit(tmp_path):
    """`teleop up` with the simulated haptic device as master 1 (its hand circles); `teleop experiment
    RUN_DIR` hands the recorded samples through the same mapping: X_mc and the pilot's command are equal."""
    from common.signals import read_signals
    from common.zenoh_net import free_tcp_endpoint

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    scenario, out = tmp_path / "haptic.toml", tmp_path / "run"
    scenario.write_text(HAPTIC_SCENARIO)
    cmd = [sys.executable, "-m", "teleop.cli", "up", str(scenario), "--out", str(out), "--run-id", "haptic"]
    res = subprocess.run([*cmd, "--router", free_tcp_endpoint()], cwd=root, capture_output=True, text=True,
                         timeout=600)  # fmt: skip
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    live = read_signals(out)["master"]
    _, rows = live.get("master_1_sample")
    assert (rows[:, 5] == 1.0).mean() > 0.5  # the simulated hand held the deadman on most ticks
    assert np.ptp(live.get("master_1")[1][:, 0]) > 0.01  # and its circle moved the command
    assert live.meta["devices"]["master_1"]["error"] is None
    rep = [sys.executable, "-m", "teleop.cli", "experiment", str(out), "--out", str(tmp_path / "r")]
    rep += ["--no-rerun", "--no-plots"]
    res = subprocess.run(rep, cwd=root, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    replay = read_signals(tmp_path / "r")["master"]
    for name in ("master_fused", "master_1", "engaged"):
        (ta, va), (tb, vb) = live.get(name), replay.get(name)
        assert np.array_equal(ta, tb) and np.array_equal(va, vb), name
