"""Station step code driven with plain lists (no Zenoh, no clock): what goes in, what comes out."""

from dataclasses import dataclass, field

import msgspec
import numpy as np
import pytest

from common.assembly import copilot_operators, master_operators, station_inputs
from common.control import FixedArbitration, LinearExtrapolation
from common.inbox import Inbox, stamp_and_encode
from common.link import LinkConfig
from common.messages import CopilotCommand, MasterCommand, SlaveState, encode
from common.scenario import scenario_from_dict
from common.signals import SignalLog
from copilot_station.config import CopilotConfig
from copilot_station.station import CopilotStation
from master_station.config import MasterConfig
from master_station.station import MasterStation
from slave_station.config import SlaveConfig, make_arbitration, make_restoration
from slave_station.station import SlaveStation

T0 = 1_000_000_000_000
DT_NS = 10_000_000


def collect():
    out = []
    return out, lambda channel, msg: out.append((channel, msg))


def test_master_features_equal_the_estimators_state_features():
    """The master's one-state feature row is `state_features` of that state (it skips the batch path)."""
    from common.force_estimator import material_one_hot, state_features, state_features_one

    s = scenario_from_dict({})
    st = MasterStation(
        MasterConfig.from_scenario(s), master_operators(s), t0_ns=T0, epoch=1, signals=SignalLog("master")
    )
    rng = np.random.default_rng(3)
    for _ in range(20):
        X = rng.normal(size=(3, 3))
        want = state_features(X[None], material_one_hot(s.task.surface))[0]
        np.testing.assert_array_equal(state_features_one(X, st._material_code), want)


def test_master_publishes_fused_state_and_logs_received_force():
    s = scenario_from_dict({"kalman": {"preset": "consistent"}})
    sig = SignalLog("master")
    st = MasterStation(MasterConfig.from_scenario(s), master_operators(s), t0_ns=T0, epoch=7, signals=sig)
    out, pub = collect()
    for k in range(200):
        st.step(T0 + k * DT_NS, pub)
    assert [c for c, _ in out] == ["command"] * 200
    msgs = [m for _, m in out]
    assert [m.seq for m in msgs] == list(range(200)) and all(m.epoch == 7 for m in msgs)
    assert [m.sample_ns for m in msgs] == [T0 + k * DT_NS for k in range(200)]  # the tick each state is of
    last = np.asarray(msgs[-1].state_m)
    x_ops = np.mean([op.position_m(199 * 0.01) for op in master_operators(s)], axis=0)
    assert np.allclose(last[:, 0], x_ops, atol=1e-3)  # the fused position follows the operators
    assert np.all(sig.signals["force_rendered"].values[-1] == [0.0, 0.0, 0.0])  # nothing received yet
    st.receive(
        SlaveState(
            station="slave",
            epoch=1,
            seq=0,
            send_ns=T0,
            ee_pos_m=[0.5, 0, 0.2],
            ee_vel_m_s=[0, 0, 0],
            force_n=[0, 0, 3.0],
            joint_pos_rad=[0.0] * 7,
        ),
        T0 + 5 * DT_NS,
    )
    st.step(T0 + 200 * DT_NS, pub)
    assert sig.signals["force_received"].values[-1].tolist() == [0.0, 0.0, 3.0]  # the delayed measured force
    assert sig.signals["backward_delay_s"].values[-1].tolist() == [pytest.approx(0.05)]


def test_the_master_takes_delta_at_the_slave_states_sample_time():
    """δ = X_s − X_mc at the state's sample time (SlaveState.sample_ns), not at its later publish."""
    s = scenario_from_dict({})
    st = MasterStation(
        MasterConfig.from_scenario(s), master_operators(s), t0_ns=T0, epoch=1, signals=SignalLog("master")
    )
    out, pub = collect()
    for k in range(100):
        st.step(T0 + k * DT_NS, pub)
    x_mc = {m.sample_ns: np.asarray(m.state_m)[:, 0] for _, m in out}
    sampled, sent = T0 + 40 * DT_NS, T0 + 60 * DT_NS
    ee = [0.5, 0.0, 0.2]
    state = dict(ee_vel_m_s=[0, 0, 0], force_n=[0, 0, 0], joint_pos_rad=[0.0] * 7, ee_pos_m=ee)
    st.receive(SlaveState(station="slave", epoch=1, seq=0, send_ns=sent, sample_ns=sampled, **state), sent)
    np.testing.assert_allclose(st._offset_m, np.asarray(ee) - x_mc[sampled], atol=1e-15)
    st.receive(SlaveState(station="slave", epoch=1, seq=1, send_ns=sent, **state), sent)  # no sample time
    np.testing.assert_allclose(st._offset_m, np.asarray(ee) - x_mc[sent], atol=1e-15)


def test_copilot_publishes_its_filtered_state():
    s = scenario_from_dict({"copilot": {"n_operators": 3}, "kalman": {"preset": "consistent"}})
    sig = SignalLog("copilot")
    ops = copilot_operators(s)
    st = CopilotStation(CopilotConfig.from_scenario(s), ops, t0_ns=T0, epoch=1, signals=sig)
    out, pub = collect()
    for k in range(100):
        st.step(T0 + k * DT_NS, pub)
    assert len(out) == 100 and isinstance(out[0][1], CopilotCommand)
    assert np.asarray(out[-1][1].state_m).shape == (3, 3)
    assert {"copilot_1", "copilot_2", "copilot_3"} <= set(sig.signals)
    mean = np.mean([op.position_m(0.99) for op in ops], axis=0)  # three co-pilots fused by one KF
    assert np.allclose(np.asarray(out[-1][1].state_m)[:, 0], mean, atol=1e-3)


@dataclass
class FakeState:
    ee_pos_m: np.ndarray
    ee_vel_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    force_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    joint_pos_rad: np.ndarray = field(default_factory=lambda: np.zeros(7))


class FakeRobot:
    """A perfect Cartesian plant: the tool goes wherever it is commanded."""

    JOINT_NAMES = tuple(f"j{i}" for i in range(7))
    urdf_path = __file__

    def __init__(self):
        self.x = np.array([0.55, 0.0, 0.25])
        self.commanded = []

    def reset(self):
        return FakeState(self.x.copy())

    def command(self, x_target_m):
        self.commanded.append(np.array(x_target_m))
        self.x = np.array(x_target_m)
        return np.zeros(7)

    def step(self):
        return FakeState(self.x.copy())


def command(seq, x, v=0.0, send_ns=T0, station="master", cls=MasterCommand):
    state = [[x, v, 0.0], [0.0, 0.0, 0.0], [0.2, 0.0, 0.0]]
    extra = {"n_operators": 2} if cls is MasterCommand else {}
    return cls(station=station, epoch=1, seq=seq, send_ns=send_ns, state_m=state, **extra)


def slave(restoration=None, arbitration=None):
    cfg = SlaveConfig()
    return SlaveStation(
        cfg,
        FakeRobot(),
        restoration or LinearExtrapolation(),
        arbitration or FixedArbitration(0.5),
        task=None,
        t0_ns=T0,
        epoch=1,
        signals=SignalLog("slave"),
    )


def test_slave_holds_home_until_the_first_master_command():
    st = slave()
    out, pub = collect()
    for k in range(10):
        st.step(T0 + k * DT_NS, pub)
    assert np.allclose(st.robot.x, [0.55, 0.0, 0.25])
    assert all(isinstance(m, SlaveState) for _, m in out) and len(out) == 10


def test_slave_restores_blends_and_tracks():
    st = slave()
    out, pub = collect()
    t_start = T0 + 100 * DT_NS
    for k in range(300):  # a fresh master command every tick, moving at 0.02 m/s; the co-pilot at rest
        now = t_start + k * DT_NS
        st.receive(command(k, 0.50 + 0.02 * k * 0.01, v=0.02, send_ns=now - 500_000_000), now)  # 0.5 s ago
        st.receive(command(k, 0.60, station="copilot", cls=CopilotCommand, send_ns=now), now)
        st.step(now, pub)
    sig = st.signals.signals
    final = sig["final"].values[0]
    # linear extrapolation: 0.50 + 0.02·0.5 = 0.51; Eq. 13 with w = 0.5: 0.5·0.60 + 0.5·0.51
    assert final[0] == pytest.approx(0.555)
    assert sig["weight"].values[0].tolist() == [0.5, 0.5, 0.5]
    assert sig["forward_delay_s"].values[0].tolist() == [pytest.approx(0.5)]
    assert (np.asarray(sig["authority"].values)[:, 0] == 0.0).all()  # blending throughout
    # and tracks: the tool, starting at home 5 mm away, is on the moving final command (0.01 m/s)
    assert sig["ee"].values[-1][0] == pytest.approx(sig["final"].values[-1][0], abs=1e-3)
    assert sig["final"].values[-1][0] == pytest.approx(0.555 + 0.5 * 0.02 * 2.99)


def test_slave_limits_speed_and_workspace():
    st = slave(arbitration=FixedArbitration(0.0))
    out, pub = collect()
    for k in range(1, 400):  # a fresh command every tick, far outside the box
        now = T0 + k * DT_NS
        st.receive(command(k, 2.0, send_ns=now - 500_000_000), now)
        st.step(now, pub)
    steps = np.diff(np.asarray(st.robot.commanded), axis=0)
    assert np.max(np.linalg.norm(steps, axis=1)) <= 0.25 * 0.01 + 1e-12
    assert st.robot.x[0] == pytest.approx(SlaveConfig().workspace_max_m[0])


def test_strategy_factories():
    for mode in ("none", "linear_extrapolation"):
        assert make_restoration(SlaveConfig(restoration=mode)).name == mode
    for mode, w in (("fixed", 0.5), ("master_only", 0.0), ("copilot_only", 1.0)):
        a = make_arbitration(SlaveConfig(arbitration=mode))
        assert a.name == mode and np.allclose(a.weights(None), w)
    for mode in ("ddpg", "ddpg_age", "history_lstsq"):  # the shipped models load
        assert make_restoration(SlaveConfig(restoration=mode)).name == mode
    for mode in ("ddpg", "unknown_target"):
        assert make_arbitration(SlaveConfig(arbitration=mode)).name == mode
    with pytest.raises(ValueError, match="nowhere.npz"):  # a missing model names its file
        make_restoration(SlaveConfig(restoration="ddpg_age", restoration_model="/nowhere.npz"))
    with pytest.raises(ValueError, match="not available"):
        make_restoration(SlaveConfig(restoration="quantum"))


def test_control_logic_cannot_see_the_configured_delay():
    """Station configs built from scenarios that differ only in the link are identical."""
    a = scenario_from_dict({"link": {"forward_delay_s": 0.1, "backward_delay_s": 0.1}})
    b = scenario_from_dict({"link": {"forward_delay_s": 0.9, "backward_delay_s": 0.7, "jitter_s": 0.05}})
    for cfg in (MasterConfig, CopilotConfig, SlaveConfig):
        assert cfg.from_scenario(a) == cfg.from_scenario(b)
        assert not any("delay" in f or "jitter" in f for f in cfg.__dataclass_fields__)


def test_inbox_decodes_delays_orders_and_counts_rejections():
    sig = SignalLog("slave")
    inbox = Inbox("master", MasterCommand, LinkConfig(delay_s=0.5), sig, allowed_stations={"master"})
    for seq in range(5):
        inbox.push_payload(stamp_and_encode(command(seq, 0.5), T0 + seq * DT_NS), T0 + seq * DT_NS)
    inbox.push_payload(b"junk", T0)
    inbox.push_payload(encode(command(0, 0.5, station="mallory")), T0)
    inbox.push_payload(encode(command(1, 0.5)), T0 + 5 * DT_NS)  # a replay of seq 1
    assert inbox.pop_ready(T0 + 499_999_999) == []
    got = inbox.pop_ready(T0 + 600_000_000)
    assert [m.seq for m in got] == [2, 3, 4]  # 0, 1, 2 confirm the stream (StreamGuard.CONFIRM_RUN)
    assert dict(sig.rejected) == {"malformed": 1, "unknown_station": 1, "duplicate_or_replay": 1}


def test_slave_inputs_follow_the_scenario():
    s = scenario_from_dict({"copilot": {"enabled": False}})
    assert [i.name for _, i in station_inputs("slave", s, "r", SignalLog("slave"))] == ["master", "estop"]
    s2 = msgspec.structs.replace(s, copilot=msgspec.structs.replace(s.copilot, enabled=True))
    names = [i.name for _, i in station_inputs("slave", s2, "r", SignalLog("slave"))]
    assert names == ["master", "copilot", "estop"]
    for role in ("master", "copilot"):
        assert "estop" in [i.name for _, i in station_inputs(role, s2, "r", SignalLog(role))]


def slave_state_msg(seq, send_ns, fz=3.0):
    return SlaveState(
        station="slave",
        epoch=1,
        seq=seq,
        send_ns=send_ns,
        ee_pos_m=[0.55, 0.1, 0.2],
        ee_vel_m_s=[0, 0, 0],
        force_n=[0, 0, fz],
        joint_pos_rad=[0.0] * 7,
    )


def test_master_deadman_drops_a_released_operator_and_all_released_stops_commands():
    from common.operators import Deadman

    s = scenario_from_dict({"kalman": {"preset": "consistent"}})
    ops = master_operators(s)
    dead = [Deadman(((1.0, 1.0),)), Deadman(((1.5, 1.0),))]  # both released during 1.5–2.0 s
    st = MasterStation(
        MasterConfig.from_scenario(
            s,
        ),
        ops,
        t0_ns=T0,
        epoch=1,
        signals=SignalLog("m"),
        deadmen=dead,
    )
    out, pub = collect()
    for k in range(300):
        st.step(T0 + k * DT_NS, pub)
    assert len(out) == 300 - 50  # nothing sent while both were released (50 ticks)
    n_ops = [m.n_operators for _, m in out]
    assert n_ops[:100] == [2] * 100 and n_ops[100] == 1  # from 1.0 s only operator 2 is engaged


def test_master_renders_zero_force_when_the_stream_stops_or_the_slave_is_gone():
    s = scenario_from_dict({"kalman": {"preset": "consistent"}})
    from dataclasses import replace

    mc = replace(MasterConfig.from_scenario(s), force_source="direct_reflection")
    sig = SignalLog("m")
    st = MasterStation(mc, master_operators(s), t0_ns=T0, epoch=1, signals=sig)
    out, pub = collect()
    now = T0
    for k in range(10):  # a healthy stream: one state per tick
        now = T0 + k * DT_NS
        st.receive(slave_state_msg(k, now - 500_000_000), now)
        st.step(now, pub)
    assert sig.signals["force_rendered"].values[-1].tolist() == [0.0, 0.0, 3.0]
    for k in range(10, 60):  # the stream stops; after 300 ms the rendered force is zero, not the last value
        st.step(T0 + k * DT_NS, pub)
    rendered = [v[2] for v in sig.signals["force_rendered"].values[10:]]
    assert rendered[0] == 3.0 and rendered[-1] == 0.0
    assert 29 <= sum(r == 3.0 for r in rendered) <= 31  # zeroed 300 ms after the last state, not before
    n_before = len(out)
    st.presence("slave", "slave", False, T0 + 60 * DT_NS)
    st.receive(slave_state_msg(60, T0 + 60 * DT_NS), T0 + 60 * DT_NS)
    st.step(T0 + 61 * DT_NS, pub)
    assert len(out) == n_before  # slave gone: no commands streamed
    assert sig.signals["force_rendered"].values[-1].tolist() == [0.0, 0.0, 0.0]
    st.presence("slave", "slave", True, T0 + 62 * DT_NS)
    st.step(T0 + 62 * DT_NS, pub)
    assert len(out) == n_before + 1  # resumes once it is back


def fresh_master(st, k, x=0.5, v=0.0):
    now = T0 + k * DT_NS
    st.receive(command(k, x, v=v, send_ns=now - 500_000_000), now)
    return now


def test_master_force_stream_age_counts_from_the_latest_release():
    """Slave states are received at their release time; one handed over after a later-released one (a short
    udp link) does not make the force stream look older than it is."""
    from dataclasses import replace

    s = scenario_from_dict({"kalman": {"preset": "consistent"}})
    mc = replace(MasterConfig.from_scenario(s), force_source="direct_reflection")
    sig = SignalLog("m")
    st = MasterStation(mc, master_operators(s), t0_ns=T0, epoch=1, signals=sig)
    _, pub = collect()
    st.step(T0, pub)
    latest_ns = T0 + int(mc.force_stream_timeout_ms * 1e6) + 5 * DT_NS
    st.receive(slave_state_msg(1, T0), latest_ns)
    st.receive(slave_state_msg(0, T0), T0 + DT_NS)  # released earlier, handed over after
    st.step(latest_ns + DT_NS, pub)  # a period after the latest release, beyond the timeout after the other
    assert sig.signals["force_rendered"].values[-1].tolist() == [0.0, 0.0, 3.0]


def test_slave_holds_when_commands_stop_and_reacquires_without_a_jump():
    st = slave(arbitration=FixedArbitration(0.0))
    out, pub = collect()
    for k in range(100):  # the master commands a point at x = 0.5
        st.step(fresh_master(st, k, x=0.5), pub)
    x_run = st.robot.x.copy()
    assert x_run[0] == pytest.approx(0.5, abs=1e-3)
    held = []
    for k in range(100, 150):  # commands stop: after the 200 ms watchdog the slave holds
        st.step(T0 + k * DT_NS, pub)
        held.append(st.robot.x.copy())
    auth = st.signals.signals["authority"].values
    assert auth[-1][0] == 3.0  # HOLD
    assert np.allclose(held[-1], held[-15], atol=1e-9)  # stopped, and keeps its position
    assert np.linalg.norm(held[-1] - x_run) < 2e-3  # near where it was
    xs = []
    for k in range(150, 400):  # commands resume 5 cm away: approached at the re-acquisition speed
        st.step(fresh_master(st, k, x=0.55), pub)
        xs.append(st.robot.x.copy())
    steps = np.linalg.norm(np.diff(np.asarray(xs), axis=0), axis=1)
    assert np.max(steps) <= 0.05 * 0.01 + 1e-9
    assert st.robot.x[0] == pytest.approx(0.55, abs=1e-3)


def test_slave_catches_up_with_a_moving_command_after_a_hold():
    """The command moves at 0.07 m/s, faster than the 0.05 m/s re-acquisition speed (the task's circle
    moves at 0.063 m/s): after a hold the robot approaches at that speed relative to the command, catches
    up, and tracks again (with a fixed 0.05 m/s cap it fell further behind for the rest of the run)."""
    st = slave(arbitration=FixedArbitration(0.0))
    out, pub = collect()
    v = 0.07
    x_at = lambda k: 0.30 + v * k * 0.01  # noqa: E731
    for k in range(100):
        st.step(fresh_master(st, k, x=x_at(k), v=v), pub)
    for k in range(100, 150):  # commands stop: the watchdog holds
        st.step(T0 + k * DT_NS, pub)
    assert st.signals.signals["authority"].values[-1][0] == 3.0  # HOLD
    xs = []
    for k in range(150, 500):
        st.step(fresh_master(st, k, x=x_at(k), v=v), pub)
        xs.append(st.robot.x.copy())
    steps = np.linalg.norm(np.diff(np.asarray(xs), axis=0), axis=1)
    assert np.max(steps) <= (v + 0.05) * 0.01 + 1e-9  # never faster than the command plus the approach
    final = st.signals.signals["final"].values[-1][0]  # restored: x + v·0.5 s (linear extrapolation)
    assert not st.safety.governor.reacquiring
    assert st.robot.x[0] == pytest.approx(final, abs=1e-3)


def test_slave_holds_once_the_last_command_is_stale_before_the_watchdog():
    """Commands arrive 0.95 s old (stale_after 1 s), then stop: the slave holds once the last one is over
    1 s old, ~50 ms later, well before the 200 ms watchdog."""
    st = slave(arbitration=FixedArbitration(0.0))
    out, pub = collect()
    for k in range(50):
        now = T0 + k * DT_NS
        st.receive(command(k, 0.5, send_ns=now - 950_000_000), now)
        st.step(now, pub)
    for k in range(50, 70):
        st.step(T0 + k * DT_NS, pub)
    code = np.asarray(st.signals.signals["authority"].values)[:, 0]
    assert (code[:50] == 1.0).all()  # MASTER_ONLY while commands come
    hold = 50 + int(np.flatnonzero(code[50:] == 3.0)[0])  # HOLD
    assert (code[hold:] == 3.0).all()
    assert 3 <= hold - 49 <= 10  # ~5 ticks after the last command; the watchdog alone takes 20


class SurfaceRobot(FakeRobot):
    """FakeRobot over a surface at z = 0.23 m that pushes back at 1000 N/m of penetration."""

    def step(self):
        return FakeState(self.x.copy(), force_n=np.array([0.0, 0.0, 1000.0 * max(0.0, 0.23 - self.x[2])]))


def test_slave_presses_no_further_once_the_robot_force_exceeds_max_force_n():
    """A master command 3 cm into the surface with [safety] max_force_n = 10: the tool stops descending
    about 1 cm in (10 N), at most a tick's travel further, and still slides to the commanded x."""
    s = scenario_from_dict({"safety": {"max_force_n": 10.0}})
    st = SlaveStation(
        SlaveConfig.from_scenario(s),
        SurfaceRobot(),
        LinearExtrapolation(),
        FixedArbitration(0.0),
        task=None,
        t0_ns=T0,
        epoch=1,
        signals=SignalLog("slave"),
    )
    out, pub = collect()
    for k in range(150):
        st.step(fresh_master(st, k, x=0.5), pub)  # command z = 0.20 m
    force = np.asarray(st.signals.signals["force_measured"].values)[:, 2]
    assert force.max() > 10.0  # the limit was reached
    assert force.max() <= 10.0 + 1000.0 * 0.25 * 0.01 + 1e-9  # and passed by at most one tick's travel
    assert st.robot.x[2] >= 0.22 - 0.25 * 0.01 - 1e-9  # not the commanded 0.20
    assert st.robot.x[0] == pytest.approx(0.5, abs=1e-3)


def test_stale_commands_are_rejected_and_counted():
    st = slave()
    out, pub = collect()
    now = T0 + 10 * DT_NS
    st.receive(command(0, 0.6, send_ns=now - 3_000_000_000), now)  # sent 3 s ago (stale_after_s = 1 s)
    st.step(now, pub)
    assert st.latest_master is None and st.signals.rejected["stale"] == 1
    assert np.allclose(st.robot.x, [0.55, 0.0, 0.25])  # nothing executed


def test_estop_holds_until_reset_and_failover_to_copilot():
    from common.messages import EmergencyStop

    st = slave(arbitration=FixedArbitration(0.5))
    out, pub = collect()
    for k in range(50):
        fresh_master(st, k, x=0.5)
        now = T0 + k * DT_NS
        st.receive(command(k, 0.6, send_ns=now, station="copilot", cls=CopilotCommand), now)
        st.step(now, pub)
    assert st.signals.signals["authority"].values[-1][0] == 0.0  # BLEND
    st.receive(EmergencyStop(station="copilot", epoch=1, seq=0, send_ns=T0, engaged=True), T0 + 50 * DT_NS)
    for k in range(50, 80):  # e-stop: hold although fresh commands keep coming
        fresh_master(st, k, x=0.5)
        st.step(T0 + k * DT_NS, pub)
    assert st.signals.signals["authority"].values[-1][0] == 4.0  # ESTOP
    x_stop = st.robot.x.copy()
    st.receive(EmergencyStop(station="master", epoch=1, seq=0, send_ns=T0, engaged=False), T0 + 80 * DT_NS)
    st.presence("master", "master", False, T0 + 80 * DT_NS)  # and the master station is gone
    for k in range(80, 300):
        now = T0 + k * DT_NS
        st.receive(command(k, 0.6, send_ns=now, station="copilot", cls=CopilotCommand), now)
        st.step(now, pub)
    assert st.signals.signals["authority"].values[-1][0] == 2.0  # COPILOT_ONLY
    assert st.robot.x[0] == pytest.approx(0.6, abs=1e-3) and not np.allclose(st.robot.x, x_stop)


class _RecordingRestoration(LinearExtrapolation):
    """Linear extrapolation that notes which master commands it was shown."""

    def __init__(self) -> None:
        self.seen: list[int] = []

    def observe(self, msg) -> None:
        self.seen.append(msg.seq)


def test_slave_shows_the_restoration_accepted_master_commands_only():
    """Fresh master commands reach the restoration; stale ones and co-pilot commands do not. (Replays and
    reordered seqs never reach `receive`: the input adapter's StreamGuard drops them, common/messages.py.)"""
    rest = _RecordingRestoration()
    st = slave(restoration=rest)
    now = T0 + 100 * DT_NS
    st.receive(command(3, 0.5, send_ns=now - 500_000_000), now)
    st.receive(command(4, 0.5, send_ns=now - 3_000_000_000), now)  # 3 s old: stale, not used
    st.receive(command(5, 0.6, station="copilot", cls=CopilotCommand, send_ns=now), now)
    st.receive(command(6, 0.5, send_ns=now - 450_000_000), now)
    assert rest.seen == [3, 6]


def _reference_kf(s, n_obs):
    from common.kalman import FusionKalman, make_preset

    return FusionKalman(make_preset(s.kalman.preset, s.control_dt_s), n_obs, s.control_dt_s)


def _steps_match_reference(station, ops, ref, n_ticks: int) -> list:
    """Step `station` n_ticks at 100 Hz; each published state must equal `ref` fed every operator's
    position at that tick. Returns what was published."""
    out, pub = collect()
    for k in range(n_ticks):
        station.step(T0 + k * DT_NS, pub)
        want = ref.step(np.array([op.position_m(k * 0.01) for op in ops]))
        np.testing.assert_allclose(np.asarray(out[-1][1].state_m), want, rtol=0, atol=1e-12)
    return out


def test_master_fuses_every_operator_not_one():
    """Masters with opposite 3 cm / 2 cm errors: the command is the KF over both operators' positions (equal
    noise: near their mean), far from either operator alone."""
    err = {"start_s": 0.2, "duration_s": 2.0, "axis": "x"}
    s = scenario_from_dict(
        {
            "kalman": {"preset": "consistent"},
            "masters": [{"errors": [err | {"amplitude_m": a}]} for a in (0.03, -0.02)],
        }
    )
    ops = master_operators(s)
    st = MasterStation(MasterConfig.from_scenario(s), ops, t0_ns=T0, epoch=1, signals=SignalLog("m"))
    out = _steps_match_reference(st, ops, _reference_kf(s, 2), 130)
    z = np.array([op.position_m(1.29) for op in ops])[:, 0]  # near the errors' peak
    fused = np.asarray(out[-1][1].state_m)[0, 0]
    assert abs(fused - z.mean()) < 1e-3
    assert min(abs(fused - z)) > 0.02


def test_copilot_fuses_every_operator_not_one():
    """Three co-pilots whose 3 cm drifts differ by seed: the command is the KF over all three (near their
    mean), far from any one of them."""
    s = scenario_from_dict(
        {"copilot": {"n_operators": 3, "drift_m": 0.03}, "kalman": {"preset": "consistent"}}
    )
    ops = copilot_operators(s)
    st = CopilotStation(CopilotConfig.from_scenario(s), ops, t0_ns=T0, epoch=1, signals=SignalLog("c"))
    out = _steps_match_reference(st, ops, _reference_kf(s, 3), 200)
    z = np.array([op.position_m(1.99) for op in ops])
    fused = np.asarray(out[-1][1].state_m)[:, 0]
    assert np.linalg.norm(fused - z.mean(axis=0)) < 1e-3
    assert min(np.linalg.norm(fused - z, axis=1)) > 5e-3
