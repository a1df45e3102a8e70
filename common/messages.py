"""Wire messages: typed, versioned, MessagePack-encoded (schema in docs/messages.md).

Every message is a MessagePack map with a `type` tag, the schema version `v`, and the header of DESIGN.md §2:
`station` id, boot `epoch`, `seq` and `send_ns` (the sender's `time.time_ns()` when it published). Any
MessagePack library in any language can read them. `decode` validates everything a receiver relies on
(types, missing or extra fields, version, shapes, finite and plausible values) and raises `Rejected` with a
short machine-readable reason, which stations count per reason (`metrics.json` → `rejected`).
"""

from __future__ import annotations

import math
from collections import Counter, OrderedDict
from collections.abc import Callable
from typing import ClassVar

import msgspec

SCHEMA_VERSION = 4  # 2: MasterCommand.sample_ns; 3: SlaveState.estop_engaged; 4: below (docs/messages.md)
MAX_PAYLOAD_BYTES = 16 * 1024
MAX_PUBLISH_LAG_NS = 1_000_000_000
"""`send_ns − sample_ns` above this is not a late publish but a wrong clock: rejected."""
MAX_ABS_POSITION_M = 10.0
MAX_OPERATORS = 16  # master operators one MasterCommand may describe
AUTHORITIES = ("blend", "master_only", "copilot_only", "hold", "estop")  # common.safety.Authority values
MAX_DELAY_REPORT_S = 60.0  # a reported link delay beyond this is not a delay but a wrong clock
MAX_ENGAGED = 32  # pilots one SlaveState may name as engaged, each name at most 32 characters
"""Anything farther than this from the robot base is not a command, it is a fault."""


class Rejected(Exception):
    """A received payload that must not be executed; `reason` is one of REJECT_REASONS."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


class Held(Rejected):
    """Rejected for now: held unconfirmed by a StreamGuard, which counts it (`StreamGuard.counts`)."""


REJECT_REASONS = (
    "oversized",
    "malformed",  # not MessagePack, wrong types, missing or unknown fields, unknown message type
    "bad_version",
    "bad_shape",
    "non_finite",
    "out_of_range",
    "unknown_station",
    "duplicate_or_replay",  # seq accepted before, or older than the replay window, in the same boot epoch
    "out_of_order",  # seq never accepted, below the newest accepted one (overtaken; or a lost one replayed)
    "old_epoch",  # a message from a previous boot of a station that has since restarted
    "unconfirmed_epoch",  # a sender's first messages or a new boot epoch, not yet confirmed by a run
    "unconfirmed_jump",  # a seq more than one ahead of the newest, not yet confirmed by a run
    "wrong_type",  # a valid message on a key that carries another type
    "overloaded",  # dropped unread: the receiver's backlog on that key was full (a flood)
)


class _Msg(msgspec.Struct, tag_field="type", forbid_unknown_fields=True, kw_only=True):
    v: int = SCHEMA_VERSION
    station: str
    epoch: int
    seq: int
    send_ns: int

    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = {}
    POSITION_FIELDS: ClassVar[tuple[str, ...]] = ()


class MasterCommand(_Msg, tag="master_command", kw_only=True):
    """Master station → slave, over the delayed forward link: the fused KF state of X_mc.

    `state_m[axis] = [x m, ẋ m/s, ẍ m/s²]` for axes x, y, z; `sample_ns`: the sender's tick time the state
    belongs to (the sender's clock, like `send_ns`, which the transport stamps later, at publish); 0 = not
    given (receivers then use `send_ns`).
    """

    state_m: list[list[float]]
    n_operators: int  # operators that contributed to this fusion step
    sample_ns: int = 0
    # v4: each master operator's own command this tick (n × [x, y, z] m) and whether it is engaged (its
    # deadman), so the slave sees every opinion, not only their fusion
    operators_m: list[list[float]] = msgspec.field(default_factory=list)
    operators_engaged: list[bool] = msgspec.field(default_factory=list)

    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = {"state_m": (3, 3)}


class CopilotCommand(_Msg, tag="copilot_command", kw_only=True):
    """Co-pilot station → slave, over the LAN: the co-pilot KF state X_cpf, Ẋ_cpf (Remark 1)."""

    state_m: list[list[float]]

    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = {"state_m": (3, 3)}


class SlaveState(_Msg, tag="slave_state", kw_only=True):
    """Slave station → master, over the delayed backward link: measured robot state and force."""

    ee_pos_m: list[float]
    ee_vel_m_s: list[float]
    force_n: list[float]  # force the environment exerts on the tool, world frame, flange F/T sensor
    joint_pos_rad: list[float]
    estop_engaged: bool | None = None  # the slave's latched e-stop, for a stop button (None: not reported)
    # v4: when the state was sampled (the sender's clock; 0 = not given), the command it executed (X_sc,
    # position), who drives (AUTHORITIES; "" = not given) and the pilots it counts as engaged
    sample_ns: int = 0
    final_m: list[float] = msgspec.field(default_factory=list)
    authority: str = ""
    engaged: list[str] = msgspec.field(default_factory=list)
    # v4: the measured delay of the master command in use (its release at the slave − its send_ns; None:
    # none yet), so a remote pilot sees the delay each way
    forward_delay_s: float | None = None

    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = {
        "ee_pos_m": (3,),
        "ee_vel_m_s": (3,),
        "force_n": (3,),
        "joint_pos_rad": (7,),
    }
    POSITION_FIELDS: ClassVar[tuple[str, ...]] = ("ee_pos_m",)


class StartAnnouncement(_Msg, tag="start", kw_only=True):
    """The shared task-clock origin `t0_ns` of a run (DESIGN.md §1)."""

    run_id: str
    t0_ns: int


class EmergencyStop(_Msg, tag="estop", kw_only=True):
    """Any station (or operator) → all, on `teleop/<run>/estop`: `engaged` latches a stop, a message with
    `engaged = false` is the explicit reset."""

    engaged: bool
    reason: str = ""


Message = MasterCommand | CopilotCommand | SlaveState | StartAnnouncement | EmergencyStop

_encoder = msgspec.msgpack.Encoder()
_decoder = msgspec.msgpack.Decoder(Message)


def encode(msg: Message) -> bytes:
    return _encoder.encode(msg)


def _shape(value: object) -> tuple[int, ...]:
    if isinstance(value, list):
        inner = {_shape(v) for v in value}
        if len(inner) > 1:
            return (len(value), -1)
        return (len(value), *(inner.pop() if inner else ()))
    return ()


def _flat_if_shaped(value: list, shape: tuple[int, ...]) -> list[float] | None:
    """The values of a (n,) or (n, m) field as one list, or None if its shape is not `shape`.

    msgspec has already checked the element types (list[float] / list[list[float]]).
    """
    if len(value) != shape[0]:
        return None
    if len(shape) == 1:
        return value
    if any(len(row) != shape[1] for row in value):
        return None
    return [x for row in value for x in row]


def _validate_operators(msg: MasterCommand) -> None:
    """MasterCommand.operators_m / operators_engaged (v4): n × 3 positions and n flags, n ≤ MAX_OPERATORS."""
    n = len(msg.operators_m)
    if n > MAX_OPERATORS or len(msg.operators_engaged) != n or any(len(p) != 3 for p in msg.operators_m):
        shape = (n, *sorted({len(p) for p in msg.operators_m}))
        raise Rejected("bad_shape", f"operators_m {shape} with {len(msg.operators_engaged)} engaged flags")
    flat = [x for p in msg.operators_m for x in p]
    if not all(map(math.isfinite, flat)):
        raise Rejected("non_finite", "operators_m holds NaN or Inf")
    if flat and max(map(abs, flat)) > MAX_ABS_POSITION_M:
        raise Rejected("out_of_range", f"operator position beyond {MAX_ABS_POSITION_M} m")


def _validate_slave_v4(msg: SlaveState) -> None:
    """SlaveState.sample_ns / final_m / authority / engaged (v4)."""
    if msg.final_m:
        if len(msg.final_m) != 3:
            raise Rejected("bad_shape", f"final_m has shape ({len(msg.final_m)},), expected (3,)")
        if not all(map(math.isfinite, msg.final_m)):
            raise Rejected("non_finite", "final_m holds NaN or Inf")
        if max(map(abs, msg.final_m)) > MAX_ABS_POSITION_M:
            raise Rejected("out_of_range", f"final_m beyond {MAX_ABS_POSITION_M} m")
    if msg.authority and msg.authority not in AUTHORITIES:
        raise Rejected("out_of_range", f"authority {msg.authority[:32]!r} is not one of {AUTHORITIES}")
    if len(msg.engaged) > MAX_ENGAGED or any(len(name) > 32 for name in msg.engaged):
        raise Rejected("out_of_range", "engaged names more than 32 pilots, or a name longer than 32")
    if msg.sample_ns < 0 or (msg.sample_ns and abs(msg.send_ns - msg.sample_ns) > MAX_PUBLISH_LAG_NS):
        raise Rejected("out_of_range", "sample_ns negative or more than 1 s from send_ns")
    d = msg.forward_delay_s
    if d is not None and not (math.isfinite(d) and 0.0 <= d <= MAX_DELAY_REPORT_S):
        raise Rejected("out_of_range", f"forward_delay_s not a number in [0, {MAX_DELAY_REPORT_S}] s")


def validate(msg: Message) -> Message:
    """Check version, shapes and values of a decoded message; raise Rejected."""
    if msg.v != SCHEMA_VERSION:
        raise Rejected("bad_version", f"schema v{msg.v}, this build reads v{SCHEMA_VERSION}")
    isfinite = math.isfinite
    for name, shape in msg.SHAPES.items():
        value = getattr(msg, name)
        flat = _flat_if_shaped(value, shape)
        if flat is None:
            raise Rejected("bad_shape", f"{name} has shape {_shape(value)}, expected {shape}")
        if not all(map(isfinite, flat)):
            raise Rejected("non_finite", f"{name} holds NaN or Inf")
        if name == "state_m" and max(map(abs, flat)) > 1e3:
            raise Rejected("out_of_range", "state magnitude above 1e3")
    positions = [getattr(msg, f) for f in msg.POSITION_FIELDS]
    if isinstance(msg, MasterCommand | CopilotCommand):
        positions.append([axis[0] for axis in msg.state_m])
    for p in positions:
        if max(map(abs, p)) > MAX_ABS_POSITION_M:
            raise Rejected("out_of_range", f"position beyond {MAX_ABS_POSITION_M} m")
    if isinstance(msg, MasterCommand):
        _validate_operators(msg)
    if isinstance(msg, SlaveState):
        _validate_slave_v4(msg)
    if isinstance(msg, EmergencyStop) and len(msg.reason) > 200:
        raise Rejected("out_of_range", "estop reason longer than 200 characters")
    if msg.seq < 0 or msg.send_ns <= 0:
        raise Rejected("out_of_range", "negative seq or non-positive send_ns")
    if (
        isinstance(msg, MasterCommand)
        and msg.sample_ns
        and not 0 <= msg.send_ns - msg.sample_ns <= MAX_PUBLISH_LAG_NS
    ):
        raise Rejected("out_of_range", "sample_ns after send_ns or more than 1 s before it")
    if isinstance(msg, MasterCommand) and msg.sample_ns < 0:
        raise Rejected("out_of_range", "negative sample_ns")
    return msg


def decode(payload: bytes, expected: type[_Msg] | None = None) -> Message:
    """Decode and validate one payload; raise Rejected with the reason."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise Rejected("oversized", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        msg = _decoder.decode(payload)
    except msgspec.DecodeError as exc:  # ValidationError is a DecodeError
        raise Rejected("malformed", str(exc).splitlines()[0]) from None
    if expected is not None and not isinstance(msg, expected):
        raise Rejected("wrong_type", f"got {type(msg).__name__}, expected {expected.__name__}")
    return validate(msg)


class StreamGuard:
    """Per-stream ordering checks for one receiver: known senders, boot epochs, sequence numbers.

    Each sender has one *confirmed* stream (boot `epoch`, newest accepted `seq`). Only the next message of
    it, `seq = newest + 1`, is accepted at once; only the newest state is wanted, so nothing at or below the
    newest is ever accepted. Anything else newer (a sender's first messages, a new boot epoch, or a jump
    ahead within the epoch, as after a lost message) is *held unconfirmed* (raises `Held`) until it is the
    newest of a run of held messages of one epoch with consecutive seqs, `confirm_run` long for a new epoch
    and `confirm_jump` for a jump (a run that starts right after the confirmed newest counts the newest):
    then that message is accepted and its stream becomes the confirmed one. The run ends at the arriving
    message, so a held one above it is never what executes. No single message, whatever its epoch or seq (a
    forged one, or a bit flip that still decodes), can therefore make the genuine messages after it look
    old: the genuine stream keeps driving, and a genuine start or restart costs `confirm_run − 1` messages,
    a gap `confirm_jump − 1`. Held messages that no run confirms are counted by reason, `unconfirmed_epoch`
    or `unconfirmed_jump` (`counts()`); those of a confirming run are not, so a clean run counts none.
    At most `MAX_HELD` held messages per sender are remembered (the oldest arrival goes first): a flood of
    unconfirmed ones bounds memory, and can delay a confirmation only by pushing a genuine run's first
    member out before its last arrives.

    `fail_safe(msg)` True: the message is accepted before any ordering check, whatever its epoch or seq,
    without moving the stream (an emergency stop that engages: a stop is always safe to execute, and no
    stream state, forged or skewed by a sender's clock, may drop one); it is remembered as a run member, so
    a stop and its reset form a run. A reset is not fail-safe: it needs its confirmed stream.

    Below the newest, a bitmap of which of the last `REPLAY_WINDOW` seqs were accepted (like IPsec's
    anti-replay window, RFC 4303 §3.4.3, though that one accepts unseen seqs inside the window, and these
    messages are not authenticated) tells the reasons apart: a `seq` accepted before, or older than the
    window, is `duplicate_or_replay`; one never accepted is `out_of_order`, usually a message that a newer
    one overtook, possibly a replay of one that was lost or dropped. The window spans 1024 sends, 10 s at
    100 Hz and 1 s at 1 kHz.
    """

    REPLAY_WINDOW = 1024
    CONFIRM_RUN = 3  # a new epoch: restarts are rare, so the longer run costs little
    CONFIRM_JUMP = 2  # a jump ahead: every lost message makes one, so the shorter run costs a lossy link less
    MAX_HELD = 256
    _WINDOW_MASK = (1 << REPLAY_WINDOW) - 1

    def __init__(
        self,
        allowed_stations: set[str] | None = None,
        *,
        confirm_run: int = CONFIRM_RUN,
        confirm_jump: int | None = None,
        fail_safe: Callable[[Message], bool] | None = None,
    ) -> None:
        confirm_jump = min(self.CONFIRM_JUMP, confirm_run) if confirm_jump is None else confirm_jump
        if confirm_run < 1 or confirm_jump < 1:
            raise ValueError(f"confirm_run and confirm_jump must be >= 1, got {confirm_run}, {confirm_jump}")
        self.allowed_stations = allowed_stations
        self.confirm_run = confirm_run
        self.confirm_jump = confirm_jump
        self.fail_safe = fail_safe
        # station -> (epoch, newest accepted seq, bit i set = seq (newest − i) was accepted)
        self._last: dict[str, tuple[int, int, int]] = {}
        # station -> held (epoch, seq) -> (reason, message), in arrival order; reason None: it executed
        self._held: dict[str, OrderedDict[tuple[int, int], tuple[str | None, Message]]] = {}
        self._counts: Counter[str] = Counter()

    def check(self, msg: Message) -> Message:
        """`msg` if it may be executed; else raise Rejected with the reason (Held: held unconfirmed)."""
        station = msg.station
        if self.allowed_stations is not None and station not in self.allowed_stations:
            raise Rejected("unknown_station", f"station {station!r} is not a sender on this stream")
        if self.fail_safe is not None and self.fail_safe(msg):
            self._note_fail_safe(msg)  # executed whatever its epoch or seq; a member of its reset's run
            return msg
        last = self._last.get(station)
        reason = "unconfirmed_epoch"
        if last is not None:
            epoch, seq, window = last
            if msg.epoch < epoch:
                raise Rejected("old_epoch", f"{station} epoch {msg.epoch} < {epoch}")
            if msg.epoch == epoch:
                behind = seq - msg.seq
                if behind >= 0:
                    if behind >= self.REPLAY_WINDOW or window >> behind & 1:
                        raise Rejected("duplicate_or_replay", f"{station} seq {msg.seq} <= {seq}")
                    raise Rejected("out_of_order", f"{station} seq {msg.seq} < {seq}, not seen before")
                if behind == -1:  # the next one: in sequence
                    self._last[station] = (epoch, msg.seq, ((window << 1) | 1) & self._WINDOW_MASK)
                    held = self._held.get(station)
                    if held and (epoch, msg.seq) in held:  # a forged copy of this seq, held as a jump
                        self._discard(held.pop((epoch, msg.seq))[0])
                    return msg
                reason = "unconfirmed_jump"
        return self._hold(msg, reason)

    def _note_fail_safe(self, msg: Message) -> None:
        """Remember an executed fail-safe message among the held ones (not counted) where it is newer than
        the confirmed stream, so that it and its reset can form a run."""
        last = self._last.get(msg.station)
        if last is not None and (msg.epoch, msg.seq) <= last[:2]:
            return
        held = self._held.setdefault(msg.station, OrderedDict())
        if (msg.epoch, msg.seq) not in held:
            held[(msg.epoch, msg.seq)] = (None, msg)
            self._evict(held)

    def _evict(self, held: OrderedDict) -> None:
        while len(held) > self.MAX_HELD:  # the oldest arrival goes first
            self._discard(held.popitem(last=False)[1][0])

    def _hold(self, msg: Message, reason: str) -> Message:
        """Hold an unconfirmed message. It is accepted only as the newest of a run of consecutive held seqs
        of its epoch, `confirm_run` long for a new epoch and `confirm_jump` for a jump ahead (a run that
        starts right after the confirmed newest counts the newest). The run ends at `msg`: a held message
        above it, forged or not, is never what executes."""
        station, epoch, seq = msg.station, msg.epoch, msg.seq
        held = self._held.setdefault(station, OrderedDict())
        fresh = (epoch, seq) not in held
        if fresh:
            held[(epoch, seq)] = (reason, msg)
            self._counts[reason] += 1
            self._evict(held)
        last = self._last.get(station)
        after = last[1] + 1 if last is not None and last[0] == epoch else None
        need = (self.confirm_run if reason == "unconfirmed_epoch" else self.confirm_jump) - 1
        lo = seq
        while seq - lo < need and (epoch, lo - 1) in held:
            lo -= 1
        if lo == after:  # the run continues the confirmed stream: its newest is a member
            need -= 1
        if seq - lo < need:
            if not fresh:  # this seq is held already (a copy): one of the two is not genuine
                raise Rejected("duplicate_or_replay", f"{station} epoch {epoch} seq {seq} is held")
            raise Held(reason, f"{station} epoch {epoch} seq {seq}: not confirmed yet")
        # Confirmed: this epoch's stream from now on, `msg` its newest.
        while seq - lo < self.REPLAY_WINDOW - 1 and (epoch, lo - 1) in held:
            lo -= 1  # held below the run and contiguous with it: received, and never to execute
        window = (1 << (seq - lo + 1)) - 1
        if after is not None and seq - last[1] < self.REPLAY_WINDOW:
            window |= last[2] << (seq - last[1])  # a jump within the epoch keeps what was accepted
        self._last[station] = (epoch, seq, window & self._WINDOW_MASK)
        for k in [k for k in held if k[0] < epoch or (k[0] == epoch and k[1] <= seq)]:
            r, _ = held.pop(k)
            if k[0] != epoch or k[1] < lo:
                self._discard(r)  # passed by the confirmed stream: never executes
            elif r is not None:  # a member of the confirming run: it was a genuine message after all
                self._counts[r] -= 1
                if lo == after and k[1] < seq:  # ... which a newer one overtook (a reordering link)
                    self._counts["out_of_order"] += 1
        return msg

    def _discard(self, reason: str | None) -> None:
        """A held message leaves unconfirmed (pushed out, or its epoch or seq passed): it never executes."""
        if reason is not None:
            self._counts[reason] -= 1
            self._counts[f"{reason}_discarded"] += 1

    def counts(self) -> dict[str, int]:
        """What this guard counts itself, by reason: messages never confirmed (`unconfirmed_epoch`,
        `unconfirmed_jump`: those held now, which a run may still confirm and then no longer counts, and
        those that left the held set unconfirmed), and the members of a run that a newer one overtook
        (`out_of_order`, as a reordered message below the newest is)."""
        c = self._counts
        out = {r: c[r] + c[f"{r}_discarded"] for r in ("unconfirmed_epoch", "unconfirmed_jump")}
        out["out_of_order"] = c["out_of_order"]
        return {r: n for r, n in out.items() if n}


def state_array(msg: MasterCommand | CopilotCommand):  # -> np.ndarray (3, 3)
    import numpy as np

    return np.asarray(msg.state_m, dtype=np.float64)
