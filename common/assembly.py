"""Build the pure pieces (task path, operators, filters, link settings) from a validated Scenario."""

from __future__ import annotations

from common.link import LinkConfig, LinkEvent
from common.operators import (
    Deadman,
    Operator,
    OperatorSpec,
    ReplayOperator,
    SubjectiveError,
    SyntheticOperator,
    read_csv,
)
from common.provenance import repo_path
from common.scenario import DEFAULT_TREMOR_M, OperatorConfig, Scenario, ScenarioError
from common.task import RecordedPath, RestPoint, TaskPath


def task_path(s: Scenario) -> TaskPath | RecordedPath:
    """The task's path: its shape, the recording in `path_csv` (reads the file), or for shape "none" the
    task centre alone (no target; where live pilots start)."""
    t = s.task
    if t.shape == "recorded":
        return RecordedPath(*read_replay_csv(t.path_csv, "$.task.path_csv"))
    if t.shape == "none":
        return RestPoint(tuple(t.center_m))
    return TaskPath.from_config(t)


def read_replay_csv(csv: str, where: str):
    """(t_s, xyz_m) of a recording a scenario names (relative to the repo root, as the models are); a
    missing, unreadable or malformed file is a ScenarioError naming `where` and the file. Reads it."""
    path = repo_path(csv)
    try:
        return read_csv(path)
    except FileNotFoundError:
        raise ScenarioError(f"{where}: recording not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{where}: cannot read {path}: {exc}") from None
    except ValueError as exc:
        raise ScenarioError(f"{where}: {exc}") from None


def _errors(cfg: OperatorConfig) -> tuple[SubjectiveError, ...]:
    return tuple(
        SubjectiveError(start_s=e.start_s, duration_s=e.duration_s, amplitude_m=e.amplitude_m, axis=e.axis)
        for e in cfg.errors
    )


def live_operator(cfg: OperatorConfig, s: Scenario, name: str) -> Operator:
    """A live pilot: position control inside the safety workspace, starting on the task path's start."""
    from teleoperators.live import LiveOperator, MappingConfig

    mapping = MappingConfig(
        scale=cfg.scale,
        workspace_min_m=s.safety.workspace_min_m,
        workspace_max_m=s.safety.workspace_max_m,
        max_speed_m_s=s.safety.max_ee_speed_m_s,
        control_dt_s=s.control_dt_s,
        control=cfg.control_mode,
        max_rate_m_s=cfg.max_rate_m_s,
    )
    return LiveOperator(name, mapping, start_m=task_path(s).position_m(0.0), source=cfg.kind)


def make_operator(
    cfg: OperatorConfig,
    task: TaskPath,
    seed: int,
    attentive_to: tuple[SubjectiveError, ...] = (),
    *,
    scenario: Scenario | None = None,
    name: str = "",
) -> Operator:
    """The operator `cfg.kind` names: synthetic, a replayed recording, or a live pilot (needs `scenario`)."""
    if cfg.live:
        if scenario is None:
            raise ValueError("a live pilot needs the scenario (its safety workspace and rate)")
        return live_operator(cfg, scenario, name)
    if cfg.replay_csv:  # relative to the repo root, as the models are
        return ReplayOperator(*read_replay_csv(cfg.replay_csv, "replay_csv"))
    tremor_m = DEFAULT_TREMOR_M if cfg.tremor_m is None else cfg.tremor_m
    spec = OperatorSpec(
        seed=seed, tremor_m=tremor_m, lag_s=cfg.lag_s, drift_m=cfg.drift_m, errors=_errors(cfg)
    )
    return SyntheticOperator(task, spec, attentive_to=attentive_to)


def deadman(cfg: OperatorConfig) -> Deadman:
    return Deadman(tuple((w.start_s, w.duration_s) for w in cfg.disengaged))


def master_deadmen(s: Scenario) -> list[Deadman]:
    return [deadman(m) for m in s.masters]


def master_operators(s: Scenario) -> list[Operator]:
    task = task_path(s)
    return [
        make_operator(m, task, s.master_seed(k), scenario=s, name=f"master_{k + 1}")
        for k, m in enumerate(s.masters)
    ]


def copilot_operator(s: Scenario, k: int = 0) -> Operator:
    """Co-pilot k (from 0); an attentive one knows the masters' error windows (paper §III-A).

    Several co-pilots (`[copilot] n_operators`) share the settings and differ by seed (own seed + k).
    """
    watch: tuple[SubjectiveError, ...] = ()
    if s.copilot.attentive:
        watch = tuple(e for m in s.masters for e in _errors(m))
    return make_operator(
        s.copilot, task_path(s), s.copilot_seed() + k, attentive_to=watch, scenario=s, name=f"copilot_{k + 1}"
    )


def copilot_deadmen(s: Scenario) -> list[Deadman]:
    return [deadman(s.copilot)] * s.copilot.n_operators


def copilot_operators(s: Scenario) -> list[Operator]:
    return [copilot_operator(s, k) for k in range(s.copilot.n_operators)]


def forward_link(s: Scenario) -> LinkConfig:
    """Master → slave link (only the link layer and the metrics may read the delay)."""
    return _link(s, s.link.forward_delay_s, salt=1, direction="forward")


def backward_link(s: Scenario) -> LinkConfig:
    """Slave → master link."""
    return _link(s, s.link.backward_delay_s, salt=2, direction="backward")


def lan_link(s: Scenario) -> LinkConfig:
    """Co-pilot → slave: LAN, no injected delay."""
    return LinkConfig(delay_s=0.0, seed=s.link_seed() + 3)


def slave_lan_link(s: Scenario) -> LinkConfig:
    """Slave → co-pilot (its console's view of the robot beside it): LAN, no injected delay."""
    return LinkConfig(delay_s=0.0, seed=s.link_seed() + 4)


def _link(s: Scenario, delay_s: float, salt: int, direction: str) -> LinkConfig:
    events = tuple(
        LinkEvent(at_s=e.at_s, kind=e.kind, duration_s=e.duration_s, delay_s=e.delay_s or 0.0)
        for e in s.link.events
        if e.direction in (direction, "both")
    )
    return LinkConfig(
        delay_s=delay_s,
        jitter_s=s.link.jitter_s,
        loss=s.link.loss,
        retransmit_timeout_s=s.link.retransmit_timeout_s,
        mode=s.link.mode,
        seed=s.link_seed() + salt,
        events=events,
    )


# ---------------------------------------------------------------- station wiring (keys, inboxes)

ROLES = ("master", "copilot", "slave")


def estop_engages(msg) -> bool:
    """An emergency stop that engages (always safe to execute, confirmed or not)."""
    return bool(msg.engaged)


def station_inputs(role: str, s: Scenario, run_id: str, signals) -> list[tuple[str, object]]:
    """(key expression, Inbox) pairs a station subscribes to, each with its link emulation."""
    from common import keys
    from common.inbox import Inbox
    from common.link import LinkConfig
    from common.messages import CopilotCommand, EmergencyStop, MasterCommand, SlaveState, StreamGuard

    # Every station hears the emergency stop, assumed to travel on its own low-latency safety channel
    # (no emulated delay); any station may raise it. A stop engages at once, even from a sender not yet
    # confirmed; a reset counts only on a confirmed stream: two in-sequence messages of its sender (a stop
    # and its reset, or `teleop estop`'s three repeats).
    estop_guard = StreamGuard(set(ROLES), confirm_run=2, fail_safe=estop_engages)
    estop = (keys.estop(run_id), Inbox("estop", EmergencyStop, LinkConfig(), signals, guard=estop_guard))
    if role == "master":
        return [
            (
                keys.slave_states(run_id),
                Inbox("slave_state", SlaveState, backward_link(s), signals, {"slave"}),
            ),
            estop,
        ]
    if role == "slave":
        inputs = [
            (
                keys.master_commands(run_id),
                Inbox("master", MasterCommand, forward_link(s), signals, {"master"}),
            )
        ]
        if s.copilot.enabled:
            inputs.append(
                (
                    keys.copilot_commands(run_id),
                    Inbox("copilot", CopilotCommand, lan_link(s), signals, {"copilot"}),
                )
            )
        return [*inputs, estop]
    if role == "copilot":
        if s.copilot.live:  # a live co-pilot's console shows the slave, over the LAN
            state = Inbox("slave_state", SlaveState, slave_lan_link(s), signals, {"slave"})
            return [(keys.slave_states(run_id), state), estop]
        return [estop]
    raise ValueError(f"unknown role {role!r}; expected one of {ROLES}")


def station_outputs(role: str, run_id: str) -> dict[str, str]:
    """Publish channel → key expression for a station."""
    from common import keys

    return {
        "master": {"command": keys.master_command(run_id), "estop": keys.estop(run_id)},
        "copilot": {"command": keys.copilot_command(run_id), "estop": keys.estop(run_id)},
        "slave": {"state": keys.slave_state(run_id), "estop": keys.estop(run_id)},
    }[role]
