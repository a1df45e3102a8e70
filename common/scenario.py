"""Scenario files (TOML): loading, defaults and validation (DESIGN.md §7).

The schema is a tree of `msgspec.Struct` types, so msgspec does the type checking and reports the
failing key as a path (`$.link.forward_delay_s`). Unknown keys are errors. Value constraints that types
cannot express (a workspace box whose min exceeds its max, weights outside their bounds) are checked
afterwards and reported the same way: one line naming the key.
"""

from __future__ import annotations

import logging
import math
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import msgspec
from msgspec import Meta

log = logging.getLogger(__name__)

NonNegFloat = Annotated[float, Meta(ge=0.0)]
PosFloat = Annotated[float, Meta(gt=0.0)]
UnitFloat = Annotated[float, Meta(ge=0.0, le=1.0)]
Vec3 = Annotated[tuple[float, float, float], Meta()]

SURFACE_TOP_Z_M = 0.20
"""World height of the contact surface's top face; the robot base stands at the origin."""

DEFAULT_TASK_CENTER_M = (0.55, 0.0, SURFACE_TOP_Z_M - 0.002)
"""Centre of the task path: 0.55 m in front of the base (well inside the iiwa 14's 0.82 m reach with the
tool pointing down) and 2 mm below the surface top, so the pen presses lightly on the material."""


DEFAULT_TREMOR_M = 1e-4
"""A synthetic operator's tremor amplitude when the scenario gives none (a recording carries its own)."""

LIVE_SOURCES = ("console", "gamepad", "keyboard", "spacemouse", "haptic_sim", "omega")
"""Sources a person drives at run time (the live-source framework, teleoperators/)."""
DEVICE_SOURCES = LIVE_SOURCES[1:]
"""Live sources read from a device beside the station (teleoperators/devices.py), not from a page."""

MAX_SCALE = 100.0
"""Largest workspace scaling of a live source (robot metres per device metre)."""


class ScenarioError(ValueError):
    """A scenario file is malformed; the message is one line and names the key."""


class _Base(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    pass


class SubjectiveErrorConfig(_Base):
    """A scheduled operator mistake: a smooth excursion of `amplitude_m` on `axis` (DESIGN.md §4)."""

    start_s: NonNegFloat
    duration_s: PosFloat
    amplitude_m: float
    axis: Literal["x", "y", "z"] = "x"


class WindowConfig(_Base):
    """A time window of the task, seconds from t0."""

    start_s: NonNegFloat
    duration_s: PosFloat


class OperatorConfig(_Base):
    """One operator (a master, or the co-pilot): synthetic, a replayed recording, or a live pilot."""

    # "synthetic" (a simulated human on the task path), "replay" (`replay_csv`), or a live pilot: "console"
    # (the browser console, teleoperators/console), "gamepad", "keyboard", "spacemouse", "haptic_sim" (the
    # simulated haptic device), "omega" (Force Dimension, untested); unset: "replay" when replay_csv is
    # given, else "synthetic"
    source: (
        Literal["synthetic", "replay", "console", "gamepad", "keyboard", "spacemouse", "haptic_sim", "omega"]
        | None
    ) = None
    scale: PosFloat = 1.0  # live sources: robot metres per device metre (workspace scaling)
    # live devices: "position" (device displacement → command) or "rate" (deflection → velocity); None: the
    # device's own (position: console, haptic; rate: gamepad, keyboard, spacemouse)
    control: Literal["position", "rate"] | None = None
    max_rate_m_s: PosFloat = 0.1  # rate control: full deflection commands this speed (≤ max_ee_speed_m_s)
    device_index: Annotated[int, Meta(ge=0)] = 0  # which gamepad / SpaceMouse, when several are connected
    max_force_n: PosFloat | None = None  # force to the hand is clamped to this; None: the device's maximum
    seed: int | None = None  # None: derived from the scenario seed
    tremor_m: NonNegFloat | None = None  # physiological tremor amplitude, 8–12 Hz; None: DEFAULT_TREMOR_M
    lag_s: NonNegFloat = 0.0  # reaction lag
    drift_m: NonNegFloat = 0.0  # slow drift amplitude
    errors: tuple[SubjectiveErrorConfig, ...] = ()
    replay_csv: str | None = None  # a recorded trajectory (t_s,x_m,y_m,z_m; relative to the repo root)
    disengaged: tuple[WindowConfig, ...] = ()  # windows with the enable (deadman) switch released

    @property
    def kind(self) -> str:
        """The source, resolved: `source`, else "replay" with a `replay_csv`, else "synthetic"."""
        return self.source or ("replay" if self.replay_csv else "synthetic")

    @property
    def live(self) -> bool:
        return self.kind in LIVE_SOURCES

    @property
    def control_mode(self) -> str:
        """`control`, else the device's own."""
        return self.control or ("rate" if self.kind in ("gamepad", "keyboard", "spacemouse") else "position")


class CopilotConfig(OperatorConfig, frozen=True, kw_only=True):
    """The co-pilot at the slave side (paper §III-A)."""

    enabled: bool = True
    attentive: bool = False  # suppresses its own errors while a master is in error
    n_operators: Annotated[int, Meta(ge=1, le=64)] = 1  # co-pilots at the slave side, fused by one KF


class TaskConfig(_Base):
    """The task reference path X_ref, drawn in the horizontal plane over the surface."""

    # "recorded": the target is the path in `path_csv` (t_s,x_m,y_m,z_m); "none": there is no target
    shape: Literal["circle", "figure8", "line", "recorded", "none"] = "circle"
    path_csv: str | None = None  # shape "recorded": the target path (relative to the repo root)
    center_m: Vec3 = DEFAULT_TASK_CENTER_M
    radius_m: PosFloat = 0.10
    period_s: PosFloat = 10.0
    surface: Literal["hard_silicon", "soft_silicon", "sponge", "none"] = "soft_silicon"
    # The pen lifts and presses periodically, z = center_m[2] + lift_m (1 − cos 2πt/lift_period_s) / 2: with
    # the default centre 2 mm into the surface it presses at most 2 mm and lifts 3 mm clear, in contact
    # ~43 % of the time, so force feedback has contact to make and break (lift_m = 0: a flat path).
    lift_m: NonNegFloat = 0.005
    lift_period_s: PosFloat = 5.0
    # false: a free task, the path is nobody's target (live pilots explore): no console draws it, the slave
    # is given no target, and the *_vs_ref metrics are null (synthetic operators still draw the path)
    target: bool = True

    @property
    def has_target(self) -> bool:
        """The task has a target the slave may be given and the metrics compare with."""
        return self.target and self.shape != "none"


class LinkEventSettings(_Base):
    """A scheduled link fault (`[[link.events]]`), `at_s` seconds after t0 (common/link.py)."""

    at_s: NonNegFloat
    kind: Literal["outage", "delay"]
    duration_s: NonNegFloat = 0.0  # outage: nothing delivered for this long (tcp holds, udp drops)
    delay_s: NonNegFloat | None = None  # delay: the one-way delay from at_s on
    direction: Literal["forward", "backward", "both"] = "both"  # master → slave, slave → master, or both

    def __post_init__(self) -> None:
        if self.kind == "outage" and self.duration_s <= 0.0:
            raise ValueError(f"duration_s: an outage needs a duration > 0, got {self.duration_s}")
        if self.kind == "delay" and self.delay_s is None:
            raise ValueError("delay_s: a delay event needs delay_s")
        if self.kind == "outage" and self.delay_s is not None:
            raise ValueError("delay_s: only a delay event takes delay_s")


class LinkSettings(_Base):
    """The emulated master↔slave link (DESIGN.md §5). Only the link layer and metrics read this."""

    forward_delay_s: NonNegFloat = 0.5
    backward_delay_s: NonNegFloat = 0.5
    jitter_s: NonNegFloat = 0.0
    loss: Annotated[float, Meta(ge=0.0, lt=1.0)] = 0.0
    retransmit_timeout_s: PosFloat = 0.2
    mode: Literal["tcp", "udp"] = "tcp"
    seed: int | None = None
    events: tuple[LinkEventSettings, ...] = ()  # scheduled outages and delay steps


class ConsoleSettings(_Base):
    """Where a station serves its live pilots' browser consoles (teleoperators/console)."""

    host: str = "127.0.0.1"  # beyond loopback only with the secure profile
    port: Annotated[int, Meta(ge=0, le=65535)] = (
        8780  # the master station's; the co-pilot station's is +1; 0: any
    )


class KalmanConfig(_Base):
    preset: Literal["paper", "consistent"] = "paper"


class RestorationConfig(_Base):
    """How the slave restores the delayed master command X_d into X_mf."""

    mode: Literal["none", "linear_extrapolation", "ddpg", "ddpg_age", "history_lstsq", "scored_blend"] = (
        "scored_blend"
    )
    model: str | None = None  # learned modes: model file (.npz, relative to the repo root); None = shipped


class ArbitrationConfig(_Base):
    """How the slave blends co-pilot and restored master commands, Eq. 13."""

    # None: "ddpg" (the paper's, reads the task target) where the task has a target, else "consensus"
    mode: Literal["fixed", "master_only", "copilot_only", "ddpg", "unknown_target", "consensus"] | None = None
    weight_bounds: tuple[UnitFloat, UnitFloat] = (0.0, 1.0)
    initial_copilot_weight: UnitFloat = 0.5
    fixed_copilot_weight: UnitFloat = 0.5
    max_weight_rate_per_s: PosFloat = 5.0  # rate limiter on the applied weight (sweep: docs/results.md)
    model: str | None = None  # mode "ddpg": model file (.npz, relative to the repo root); None = shipped


class SafetyConfig(_Base):
    """Limits enforced at the slave."""

    workspace_min_m: Vec3 = (0.25, -0.40, SURFACE_TOP_Z_M - 0.02)
    workspace_max_m: Vec3 = (0.85, 0.40, 0.70)
    max_ee_speed_m_s: PosFloat = 0.25  # ISO 10218-1 reduced speed
    # A command older than stale_after_s (by its own send_ns) is never executed. It must exceed the link's
    # delay plus jitter (a 0.1 s Servo-style value would hold forever on a 0.5 s link); 1.0 s suits the
    # shipped 0.5 s scenarios, and `common.safety.derive_stale_after_s` derives one from measured ages.
    stale_after_s: PosFloat = 1.0
    watchdog_timeout_ms: PosFloat = 200.0  # no fresh command for this long → hold
    copilot_takeover: bool = True  # masters gone → the co-pilot alone may drive
    max_force_n: PosFloat = 30.0  # above this contact force the tool presses no further
    hold_decel_m_s2: PosFloat = 2.0  # deceleration to standstill when holding
    max_ee_accel_m_s2: PosFloat = 2.5  # bound on the tool acceleration of speed-limited moves
    reacquire_speed_m_s: PosFloat = 0.05  # first approach speed after a hold (MotionGovernor)


class Scenario(_Base):
    """A whole run: task, operators, link, filters and strategies."""

    name: str = ""
    duration_s: PosFloat = 20.0
    control_rate_hz: Annotated[float, Meta(gt=0.0, le=2000.0)] = 100.0
    seed: int = 0
    warmup_s: NonNegFloat = 1.0
    task: TaskConfig = msgspec.field(default_factory=TaskConfig)
    link: LinkSettings = msgspec.field(default_factory=LinkSettings)
    masters: Annotated[tuple[OperatorConfig, ...], Meta(min_length=1, max_length=64)] = (
        OperatorConfig(),
        OperatorConfig(),
    )
    copilot: CopilotConfig = msgspec.field(default_factory=CopilotConfig)
    kalman: KalmanConfig = msgspec.field(default_factory=KalmanConfig)
    restoration: RestorationConfig = msgspec.field(default_factory=RestorationConfig)
    arbitration: ArbitrationConfig = msgspec.field(default_factory=ArbitrationConfig)
    safety: SafetyConfig = msgspec.field(default_factory=SafetyConfig)
    console: ConsoleSettings = msgspec.field(default_factory=ConsoleSettings)

    @property
    def control_dt_s(self) -> float:
        return 1.0 / self.control_rate_hz

    @property
    def arbitration_mode(self) -> str:
        """The arbitration mode; unset: "ddpg" (the paper's, reads the target) with a target, else
        "consensus" (never reads it)."""
        if self.arbitration.mode is not None:
            return self.arbitration.mode
        return "ddpg" if self.task.has_target else "consensus"

    def master_seed(self, k: int) -> int:
        """Seed of master k (from 0): its own, else derived from the scenario seed."""
        own = self.masters[k].seed
        return own if own is not None else 1000 * self.seed + 1 + k

    def copilot_seed(self) -> int:
        return self.copilot.seed if self.copilot.seed is not None else 1000 * self.seed + 500

    def link_seed(self) -> int:
        return self.link.seed if self.link.seed is not None else 1000 * self.seed + 900

    def to_dict(self) -> dict:
        """Every key resolved (defaults filled in), as plain JSON-able data."""
        return msgspec.to_builtins(self)


def _check_values(s: Scenario) -> None:
    lo, hi = s.arbitration.weight_bounds
    if lo > hi:
        raise ScenarioError(f"$.arbitration.weight_bounds: lower bound {lo} exceeds upper bound {hi}")
    for key in ("initial_copilot_weight", "fixed_copilot_weight"):
        w = getattr(s.arbitration, key)
        if not lo <= w <= hi:
            raise ScenarioError(f"$.arbitration.{key}: {w} lies outside weight_bounds [{lo}, {hi}]")
    if not s.task.has_target and s.arbitration.mode == "ddpg":
        why = 'shape is "none"' if s.task.shape == "none" else "target is false"
        raise ScenarioError(
            f'$.arbitration.mode: "ddpg" reads the task target, and [task] {why} '
            '(use "consensus", "unknown_target", "fixed", "master_only" or "copilot_only")'
        )
    if s.task.shape == "recorded" and not s.task.path_csv:
        raise ScenarioError('$.task.path_csv: shape "recorded" needs path_csv (a t_s,x_m,y_m,z_m file)')
    if s.task.path_csv and s.task.shape != "recorded":
        raise ScenarioError(f'$.task.path_csv: only shape "recorded" takes a path, not {s.task.shape!r}')
    if s.task.shape == "none":
        ops = [*s.masters] + ([s.copilot] if s.copilot.enabled else [])
        if any(op.kind == "synthetic" for op in ops):
            raise ScenarioError(
                '$.task.shape: "none" leaves synthetic operators no path to draw '
                "(give them a shape and set target = false, or replay or live sources)"
            )
    for key in ("max_ee_speed_m_s", "max_ee_accel_m_s2", "reacquire_speed_m_s", "hold_decel_m_s2"):
        if not math.isfinite(getattr(s.safety, key)):
            raise ScenarioError(f"$.safety.{key}: must be finite, got {getattr(s.safety, key)}")
    if s.warmup_s >= s.duration_s:
        raise ScenarioError(f"$.warmup_s: {s.warmup_s} must be shorter than duration_s {s.duration_s}")
    for axis, (a, b) in enumerate(zip(s.safety.workspace_min_m, s.safety.workspace_max_m, strict=True)):
        if a >= b:
            raise ScenarioError(f"$.safety.workspace_min_m[{axis}]: {a} is not below workspace_max_m {b}")
    for k, m in enumerate((*s.masters, s.copilot)):
        where = f"$.masters[{k}]" if k < len(s.masters) else "$.copilot"
        if m.source == "replay" and not m.replay_csv:
            raise ScenarioError(f'{where}.source: "replay" needs replay_csv (a t_s,x_m,y_m,z_m file)')
        if m.replay_csv and m.source not in (None, "replay"):
            raise ScenarioError(f'{where}.replay_csv: only a "replay" source takes it, not {m.source!r}')
        if not (math.isfinite(m.scale) and m.scale <= MAX_SCALE):
            raise ScenarioError(f"{where}.scale: {m.scale} is not a finite number in (0, {MAX_SCALE}]")
        if m.live and (m.errors or m.disengaged):
            raise ScenarioError(f"{where}: a live pilot makes its own errors and holds its own enable switch")
        if m.kind in ("gamepad", "keyboard") and m.control == "position":
            raise ScenarioError(f"{where}.control: a {m.kind} is a rate device (sticks and keys spring back)")
        if m.live and m.kind != "console" and m.max_rate_m_s > s.safety.max_ee_speed_m_s:
            raise ScenarioError(
                f"{where}.max_rate_m_s: {m.max_rate_m_s} exceeds [safety] max_ee_speed_m_s "
                f"{s.safety.max_ee_speed_m_s}"
            )
        if m.live and (m.tremor_m is not None or m.lag_s or m.drift_m):
            raise ScenarioError(f"{where}: a live pilot's tremor, lag and drift are its own; remove them")
        if m.kind == "replay":
            # (the enable switch, `disengaged`, may stand beside it: a t,x,y,z recording does not carry one)
            given = [k for k in ("tremor_m", "lag_s", "drift_m", "errors") if getattr(m, k)]
            given += ["tremor_m"] if m.tremor_m == 0.0 else []
            if given:
                raise ScenarioError(
                    f"{where}.{given[0]}: conflicts with replay_csv, whose recording already carries the "
                    "pilot's tremor, lag, drift and errors"
                )
        for j, e in enumerate(m.errors):
            if abs(e.amplitude_m) > 1.0:
                raise ScenarioError(f"{where}.errors[{j}].amplitude_m: |{e.amplitude_m}| exceeds 1 m")


def scenario_warnings(s: Scenario) -> list[str]:
    """Settings that are valid but defeat themselves: the operator's safety bounds against the link."""
    out = []
    link, safety = s.link, s.safety
    delays_s = [link.forward_delay_s] + [
        e.delay_s for e in link.events if e.kind == "delay" and e.direction in ("forward", "both")
    ]
    if safety.stale_after_s <= min(delays_s):
        out.append(
            f"safety.stale_after_s {safety.stale_after_s} s does not exceed the forward delay "
            f"({min(delays_s)} s): every master command will be stale and the slave holds"
        )
    elif safety.stale_after_s <= max(delays_s) + link.jitter_s:
        out.append(
            f"safety.stale_after_s {safety.stale_after_s} s does not exceed the largest forward delay plus "
            f"jitter ({max(delays_s) + link.jitter_s} s): some master commands will be stale"
        )
    gap_ms = (link.retransmit_timeout_s + s.control_dt_s) * 1e3
    if link.mode == "tcp" and link.loss > 0 and safety.watchdog_timeout_ms <= gap_ms:
        out.append(
            f"safety.watchdog_timeout_ms {safety.watchdog_timeout_ms} does not exceed one retransmission "
            f"plus a period ({gap_ms:.0f} ms): each lost message trips it"
        )
    return out


def scenario_from_dict(data: dict, *, name: str = "scenario") -> Scenario:
    """Validate a parsed scenario mapping; raise ScenarioError naming the offending key."""
    try:
        s = msgspec.convert(data, Scenario)
    except msgspec.ValidationError as exc:
        raise ScenarioError(str(exc).replace("\n", " ")) from None
    if not s.name:
        s = msgspec.structs.replace(s, name=name)
    if s.arbitration.mode is None:  # written out, so a run's resolved scenario names the mode it ran
        s = msgspec.structs.replace(
            s, arbitration=msgspec.structs.replace(s.arbitration, mode=s.arbitration_mode)
        )
    _check_values(s)
    return s


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file; `name` defaults to the file stem."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ScenarioError(f"scenario file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    try:
        s = scenario_from_dict(data, name=path.stem)
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from None
    check_recordings(s, path)
    for text in scenario_warnings(s):
        log.warning("%s: %s", path, text)
    return s


def check_recordings(s: Scenario, source: str | Path = "scenario") -> None:
    """Each recording the scenario names (replay_csv, [task] path_csv) is readable, strictly increasing in
    time and covers the whole run; ScenarioError (one line naming the key) if not. Reads the files."""
    from common.assembly import read_replay_csv

    named = [(f"$.masters[{k}].replay_csv", m.replay_csv) for k, m in enumerate(s.masters)]
    named += [("$.copilot.replay_csv", s.copilot.replay_csv if s.copilot.enabled else None)]
    named += [("$.task.path_csv", s.task.path_csv)]
    for where, csv in named:
        if not csv:
            continue
        try:
            t, _ = read_replay_csv(csv, where)
        except ScenarioError as exc:
            raise ScenarioError(f"{source}: {exc}") from None
        if t[0] > 0.0 or t[-1] < s.duration_s:
            raise ScenarioError(
                f"{source}: {where}: the recording covers {t[0]:g}–{t[-1]:g} s, the run 0–{s.duration_s:g} s "
                "(shorten duration_s or give a longer recording)"
            )
