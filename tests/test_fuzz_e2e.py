"""Issue 5 test 1: ≥ 10^5 generated malformed payloads at every subscriber of a running system.

A real distributed run (router in this process, the three stations as `python -m <role>_station`
processes, as tests/test_faults.py runs them). From its own Zenoh client session the test publishes
payloads generated from a seed on every key a station subscribes to (common.assembly.station_inputs):
master commands and co-pilot commands (→ slave), slave states (→ master), the emergency stop (→ all three).
Each payload is a mutation of a valid encoded message (truncation, bit flips, random bytes, wrong `v`,
NaN/Inf/huge values, wrong shapes or field types, missing/extra fields, another message type, negative seq,
an unknown station id, oversized payloads between MAX_PAYLOAD_BYTES and the Zenoh cap). The reason the
receiver must reject each payload with follows from the mutation applied (MUTATION_REASONS), not from
`decode`: so a loosened validation shows as a payload the stations accept or count otherwise, not as a
smaller fuzz set. Only bit flips have no such oracle: their reason is `decode`'s, the few that stay valid
are left out, and that number is pinned for the seed. The test asserts the stations' `rejected` counts
match reason by reason, that nothing fuzzed executed, that every station exits 0 and that the slave keeps
blending on the real commands throughout.
"""

from __future__ import annotations

import time
from collections import Counter

import msgspec
import numpy as np
import zenoh
from test_faults import BLEND, DT_S, ESTOP, LIMITS, make_run, record_figure  # noqa: F401 (fixture)

from common import keys
from common.assembly import ROLES, task_path
from common.inbox import Inbox
from common.link import LinkConfig
from common.messages import (
    MAX_PAYLOAD_BYTES,
    SCHEMA_VERSION,
    CopilotCommand,
    EmergencyStop,
    MasterCommand,
    Rejected,
    SlaveState,
    decode,
    encode,
)
from common.scenario import load_scenario
from common.signals import SignalLog
from common.zenoh_net import MAX_MESSAGE_BYTES, client_config

SEED = 20261214
N_PAYLOADS = 100_000
RATE_HZ = 10_000.0  # paced so the subscribers keep up (BLOCK congestion control, nothing dropped)
BATCH = 50  # payloads per pacing slot
FUZZ_FROM_S, RUN_S = 0.5, 13.5  # task time the fuzzing starts; run duration (fuzzing ends ≈ 10.5 s)
FUZZ_SEND_NS = 1  # fuzzed messages claim 1970: had one executed, its recorded age would be ≈ 56 years
OUTSIDE_M = 9.9  # positions inside MAX_ABS_POSITION_M but far outside the workspace
EXCLUDED_BIT_FLIPS = {3000: 22, N_PAYLOADS: 638}  # bit flips valid by chance, for SEED and that count

# mutation → the reason every receiver must reject it with (docs/messages.md), independent of `decode`
MUTATION_REASONS = {
    "truncation": "malformed",  # a proper prefix of a MessagePack map is never complete
    "random_bytes": "malformed",
    "bad_version": "bad_version",
    "non_finite": "non_finite",
    "huge": "out_of_range",  # only in range-checked fields (RANGE_CHECKED)
    "bad_shape": "bad_shape",
    "missing_field": "malformed",  # only required fields (not OPTIONAL_FIELDS)
    "extra_field": "malformed",
    "other_type": "wrong_type",
    "negative_seq": "out_of_range",
    "unknown_station": "unknown_station",
    "oversized": "oversized",
    "wrong_field_type": "malformed",  # only values of a type the field does not accept
    "bit_flips": None,  # no oracle: `decode` decides, the valid ones are excluded (pinned count)
}
RANGE_CHECKED = {"state_m", "ee_pos_m"}  # state magnitude and positions; velocities, forces, joints are not
# have defaults: dropping one stays valid (the v4 fields among them)
OPTIONAL_FIELDS = {"v", "sample_ns", "estop_engaged", "reason", "operators_m", "operators_engaged"}
OPTIONAL_FIELDS |= {"final_m", "authority", "engaged", "forward_delay_s"}


def _base_messages() -> dict[str, object]:
    """One valid message per stream (all with the impossible FUZZ_SEND_NS and OUTSIDE_M positions)."""
    state_m = [[OUTSIDE_M, 0.0, 0.0] for _ in range(3)]
    head = {"epoch": 1, "seq": 10**9, "send_ns": FUZZ_SEND_NS}
    return {
        "master": MasterCommand(
            station="master",
            state_m=state_m,
            n_operators=2,
            operators_m=[[OUTSIDE_M, 0.0, 0.0]] * 2,
            operators_engaged=[True, True],
            **head,
        ),
        "copilot": CopilotCommand(station="copilot", state_m=state_m, **head),
        "slave_state": SlaveState(
            station="slave",
            ee_pos_m=[OUTSIDE_M] * 3,
            ee_vel_m_s=[0.0] * 3,
            force_n=[0.0] * 3,
            joint_pos_rad=[0.0] * 7,
            sample_ns=FUZZ_SEND_NS,
            final_m=[OUTSIDE_M] * 3,
            authority="blend",
            engaged=["master/1", "copilot"],
            **head,
        ),
        "estop": EmergencyStop(station="master", engaged=True, reason="fuzz", **head),
    }


# stream → (expected type, allowed senders, receiving stations), as common.assembly.station_inputs wires them
STREAMS = {
    "master": (MasterCommand, {"master"}, ("slave",)),
    "copilot": (CopilotCommand, {"copilot"}, ("slave",)),
    "slave_state": (SlaveState, {"slave"}, ("master",)),
    "estop": (EmergencyStop, set(ROLES), ROLES),
}
SHARES = {"master": 0.3, "copilot": 0.3, "slave_state": 0.25, "estop": 0.15}


def _fields(msg) -> dict:
    return msgspec.to_builtins(msg)


def _pack(d: dict) -> bytes:
    return msgspec.msgpack.encode(d)


def _float_leaves(v: list) -> bool:
    """A (nested) list of floats: the fields NaN, Inf and shape mutations apply to (not bools, not names)."""
    leaves = [x for row in v for x in (row if isinstance(row, list) else [row])]
    return bool(leaves) and all(isinstance(x, float) for x in leaves)


def _mutate(rng: np.random.Generator, stream: str, base, others: list) -> tuple[bytes, str]:
    """One mutation of a valid encoded message of `stream`: the payload and the mutation's name."""
    raw = encode(base)
    d = _fields(base)
    floats = [k for k, v in d.items() if isinstance(v, list) and _float_leaves(v)]
    ranged = [k for k in floats if k in RANGE_CHECKED]
    kind = int(rng.integers(14))
    if kind == 0:
        return raw[: int(rng.integers(len(raw)))], "truncation"
    if kind == 1:
        b = bytearray(raw)
        for _ in range(int(rng.integers(1, 9))):
            i = int(rng.integers(len(b)))
            b[i] ^= 1 << int(rng.integers(8))
        return bytes(b), "bit_flips"
    if kind == 2:
        return rng.bytes(int(rng.integers(0, 300))), "random_bytes"
    if kind == 3:
        d["v"] = int(rng.choice([0, SCHEMA_VERSION - 1, SCHEMA_VERSION + 1, -1, 2**31, 255]))
        return _pack(d), "bad_version"
    if (kind == 4 and floats) or (kind == 5 and ranged):  # NaN/±Inf in a vector field, huge in a ranged one
        fields = floats if kind == 4 else ranged
        name = fields[int(rng.integers(len(fields)))]
        value = (
            float(rng.choice([np.nan, np.inf, -np.inf])) if kind == 4 else float(10 ** rng.uniform(4, 300))
        )
        flat = np.asarray(d[name], dtype=np.float64)
        flat.reshape(-1)[int(rng.integers(flat.size))] = value * (1 if kind == 4 else rng.choice([-1, 1]))
        d[name] = flat.tolist()
        return _pack(d), "non_finite" if kind == 4 else "huge"
    if kind == 6 and floats:
        name = floats[int(rng.integers(len(floats)))]
        v = d[name]
        d[name] = v[:-1] if rng.random() < 0.5 else [*v, v[0]]
        return _pack(d), "bad_shape"
    if kind == 7:
        k = [k for k in d if k != "type" and k not in OPTIONAL_FIELDS]
        del d[k[int(rng.integers(len(k)))]]
        return _pack(d), "missing_field"
    if kind == 8:
        d[f"extra_{int(rng.integers(1000))}"] = float(rng.normal())
        return _pack(d), "extra_field"
    if kind == 9:
        return encode(others[int(rng.integers(len(others)))]), "other_type"
    if kind == 10:
        d["seq"] = -int(rng.integers(1, 2**40))
        return _pack(d), "negative_seq"
    if kind == 11:  # decodes; the stream guard must refuse it
        d["station"] = f"intruder-{int(rng.integers(10**6))}"
        return _pack(d), "unknown_station"
    if kind == 12:  # under the Zenoh cap
        d["reason" if stream == "estop" else "pad"] = "x" * int(
            rng.integers(MAX_PAYLOAD_BYTES + 1, MAX_MESSAGE_BYTES - 4096)
        )
        return _pack(d), "oversized"
    # a value of a type the field does not accept (to msgspec a bool is no int; estop_engaged: bool | None,
    # forward_delay_s: float | None, which takes an int too)
    k = [k for k in d if k != "type"]
    name = k[int(rng.integers(len(k)))]
    optional = {"estop_engaged": {bool, type(None)}, "forward_delay_s": {float, int, type(None)}}
    accepted = {type(d[name])} | optional.get(name, set())
    wrong = [v for v in ("abc", None, True, {"a": 1}) if type(v) not in accepted]
    d[name] = wrong[int(rng.integers(len(wrong)))]
    return _pack(d), "wrong_field_type"


def decoded_reason(payload: bytes, stream: str) -> str | None:
    """The reason the receiving inbox rejects `payload` with (decode, then the stream guard's sender check);
    None when it would be accepted. The oracle for bit flips only."""
    expected, allowed, _ = STREAMS[stream]
    try:
        msg = decode(payload, expected)
    except Rejected as exc:
        return exc.reason
    return "unknown_station" if msg.station not in allowed else None


def generate(seed: int, n: int) -> tuple[list[tuple[str, bytes, str]], Counter, Counter]:
    """`n` invalid payloads (stream, bytes, expected reason) in a seeded order, the reason counts per
    receiving station, and the mutations per name (`excluded_bit_flips`: bit flips valid by chance, left
    out)."""
    rng = np.random.default_rng(seed)
    bases = _base_messages()
    names = list(SHARES)
    p = np.array([SHARES[s] for s in names])
    out: list[tuple[str, bytes, str]] = []
    expected: Counter = Counter()
    mutations: Counter = Counter()
    while len(out) < n:
        stream = names[int(rng.choice(len(names), p=p))]
        others = [m for s, m in bases.items() if s != stream]
        payload, mutation = _mutate(rng, stream, bases[stream], others)
        reason = MUTATION_REASONS[mutation] or decoded_reason(payload, stream)
        if reason is None:
            mutations["excluded_bit_flips"] += 1
            continue
        mutations[mutation] += 1
        out.append((stream, payload, reason))
        for station in STREAMS[stream][2]:
            expected[(station, reason)] += 1
    return out, expected, mutations


def test_generator_makes_only_invalid_payloads_of_every_reason():
    """The generator covers the reasons the issue lists; every payload is rejected by the receiver for the
    reason its mutation implies."""
    payloads, expected, mutations = generate(SEED, 3000)
    reasons = {r for _, r in expected}
    assert {"oversized", "malformed", "bad_version", "bad_shape", "non_finite", "out_of_range"} <= reasons
    assert {"unknown_station", "wrong_type"} <= reasons
    # Each kept payload through the receiving stations' own Inbox (decode and validation on arrival, the
    # stream guard on release): nothing comes out, and it is counted for the reason the generator expects.
    wrong = Counter()
    for stream, payload, reason in payloads:
        msg_type, allowed, _ = STREAMS[stream]
        signals = SignalLog("receiver")
        inbox = Inbox(stream, msg_type, LinkConfig(), signals, allowed)
        inbox.push_payload(payload, 0)
        if inbox.pop_ready(10**18) != [] or dict(signals.rejected) != {reason: 1}:
            wrong[(stream, reason, tuple(signals.rejected) or "accepted")] += 1
    assert not wrong, f"payloads not rejected for the reason their mutation implies: {dict(wrong)}"
    assert set(mutations) == set(MUTATION_REASONS) | {"excluded_bit_flips"}, mutations
    assert any(len(b) > MAX_PAYLOAD_BYTES for _, b, _ in payloads)
    assert max(len(b) for _, b, _ in payloads) < MAX_MESSAGE_BYTES
    assert generate(SEED, 3000)[0] == payloads, "not deterministic"
    # Only bit flips are ever left out, and for this seed exactly this many (a looser decode accepts more).
    assert mutations["excluded_bit_flips"] == EXCLUDED_BIT_FLIPS[3000], mutations


def test_fuzzed_payloads_at_every_subscriber_are_all_rejected_and_none_executes(make_run):  # noqa: F811
    t_gen = time.perf_counter()
    payloads, expected, mutations = generate(SEED, N_PAYLOADS)
    gen_s = time.perf_counter() - t_gen
    assert mutations["excluded_bit_flips"] == EXCLUDED_BIT_FLIPS[N_PAYLOADS], mutations
    run = make_run("fuzz-e2e", duration_s=RUN_S)
    key_of = {
        "master": keys.master_command(run.run_id),
        "copilot": keys.copilot_command(run.run_id),
        "slave_state": keys.slave_state(run.run_id),
        "estop": keys.estop(run.run_id),
    }
    sent: Counter = Counter()
    with zenoh.open(client_config(run.ep)) as s:
        pubs = {
            name: s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
            for name, k in key_of.items()
        }
        run.check_started()
        start_ns = run.at(FUZZ_FROM_S)
        for i in range(0, len(payloads), BATCH):
            slot_ns = start_ns + int(i / RATE_HZ * 1e9)
            wait_s = (slot_ns - time.time_ns()) * 1e-9
            if wait_s > 0:
                time.sleep(wait_s)
            for stream, payload, _ in payloads[i : i + BATCH]:
                pubs[stream].put(payload)
                sent[stream] += 1
        end_ns = time.time_ns()
        fuzz_end_s = (end_ns - run.t0_ns) * 1e-9
        assert fuzz_end_s < RUN_S - 1.5, f"fuzzing ran until {fuzz_end_s:.1f} s (too slow to be counted)"
        sig = run.finish()  # every station exits 0: none crashed
    counted = Counter({(st, r): n for st in ROLES for r, n in sig[st].rejected.items()})
    for st in ROLES:
        got = {r: n for (s_, r), n in counted.items() if s_ == st}
        want = {r: n for (s_, r), n in expected.items() if s_ == st}
        # Exact: the run has no faults, so real traffic is never rejected; BLOCK drops nothing on the way.
        # Only a station whose loop fell MAX_BACKLOG messages behind (a loaded machine) sheds arrivals
        # undecoded, counted as `overloaded` (real traffic among them): then each reason may be short by
        # at most that many in all.
        overloaded = got.pop("overloaded", 0)
        if overloaded == 0:
            assert got == want, (st, got, want)
        else:
            assert set(got) <= set(want) and all(got.get(r, 0) <= n for r, n in want.items()), (st, got, want)
            assert 0 <= sum(want.values()) - sum(got.values()) <= overloaded, (st, got, want, overloaded)
            assert overloaded <= 0.1 * sum(want.values()), (st, overloaded)  # shedding stays the exception

    slave = sig["slave"]
    for name in ("forward_delay_s", "copilot_delay_s"):  # every consumed command's age
        t, age = slave.get(name)
        assert len(t) > 500 and age.max() < 2 * LIMITS.stale_after_s, (name, age.max())
    t_a, auth = slave.get("authority")
    code = auth[:, 0]
    assert not (code == ESTOP).any(), "a fuzzed emergency stop executed"
    blending = code[(t_a > run.t0_ns + int(1.2e9)) & (t_a < run.t0_ns + int((RUN_S - 0.2) * 1e9))]
    # it kept stepping (half its ticks: a loaded machine misses some) and never left blend
    assert blending.size > 0.5 * (RUN_S - 1.4) / DT_S and (blending == BLEND).all(), "left blend"
    # A fuzzed command that ran would be in what the slave chose to execute, X_sc: on the task throughout
    # once started (offline within 6.5 mm). The tool itself lags X_sc when a starved loop misses ticks
    # (a fresh clone beside a busy core missed 485 of 1351 and trailed the approach by 46 mm at 1.2 s, its
    # X_sc on the task), so the tool is held to the task in the median, X_sc at every tick.
    task = task_path(load_scenario(run.scenario))

    def off_task_m(name: str) -> np.ndarray:
        t, v = slave.get(name)
        keep = t > run.t0_ns + int(2.0e9)
        ref = np.array([task.position_m((k - run.t0_ns) * 1e-9) for k in t[keep]])
        return np.linalg.norm(v[keep].reshape(int(keep.sum()), 3, -1)[:, :, 0] - ref, axis=1)

    final_off, ee_off = off_task_m("final").max(), float(np.median(off_task_m("ee")))
    assert final_off < 0.02, f"X_sc left the task by {final_off * 1e3:.1f} mm: a fuzzed command ran"
    assert ee_off < 0.01, f"the tool was {ee_off * 1e3:.1f} mm off the task in the median"

    receptions = sum(expected.values())
    by_reason = Counter()
    for (_, r), n in counted.items():
        by_reason[r] += n
    print(f"\n[fuzz] sent per key {dict(sent)}; rejected per station and reason {dict(counted)}")
    record_figure(
        "fuzz e2e",
        f"{len(payloads)} seeded malformed payloads on the 4 subscribed keys at {RATE_HZ:.0f}/s",
        "0 crashes, 0 executed, all counted by reason; blend throughout",
        sent=len(payloads),
        receptions_expected=receptions,
        rejected_counted=sum(counted.values()),
        uncounted=receptions - sum(counted.values()),
        excluded_valid_by_chance=mutations["excluded_bit_flips"],
        publish_s=(end_ns - start_ns) * 1e-9,
        publish_rate_hz=len(payloads) / ((end_ns - start_ns) * 1e-9),
        generate_s=gen_s,
        run_s=RUN_S,
        **{f"rejected_{r}": n for r, n in sorted(by_reason.items())},
    )
