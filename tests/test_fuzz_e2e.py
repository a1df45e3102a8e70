"""Issue 5 test 1: ≥ 10^5 generated malformed payloads at every subscriber of a running system.

A real distributed run (router in this process, the three stations as `python -m <role>_station`
processes, as tests/test_faults.py runs them). From its own Zenoh client session the test publishes
payloads generated from a seed on every key a station subscribes to (common.assembly.station_inputs):
master commands and co-pilot commands (→ slave), slave states (→ master), the emergency stop (→ all three).
Each payload is a mutation of a valid encoded message (truncation, bit flips, random bytes, wrong `v`,
NaN/Inf/huge values, wrong shapes or field types, missing/extra fields, another message type, negative seq,
an unknown station id, oversized payloads between MAX_PAYLOAD_BYTES and the Zenoh cap) and is kept only
when the receiver must reject it: `decode` rejects it, or it comes from a station id its stream does not
allow. So the reason each receiving station must count is known before sending, and the test asserts the
stations' `rejected` counts match it reason by reason, that nothing fuzzed executed, that every station
exits 0 and that the slave keeps blending on the real commands throughout.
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


def _base_messages() -> dict[str, object]:
    """One valid message per stream (all with the impossible FUZZ_SEND_NS and OUTSIDE_M positions)."""
    state_m = [[OUTSIDE_M, 0.0, 0.0] for _ in range(3)]
    head = {"epoch": 1, "seq": 10**9, "send_ns": FUZZ_SEND_NS}
    return {
        "master": MasterCommand(station="master", state_m=state_m, n_operators=2, **head),
        "copilot": CopilotCommand(station="copilot", state_m=state_m, **head),
        "slave_state": SlaveState(
            station="slave",
            ee_pos_m=[OUTSIDE_M] * 3,
            ee_vel_m_s=[0.0] * 3,
            force_n=[0.0] * 3,
            joint_pos_rad=[0.0] * 7,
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


def _mutate(rng: np.random.Generator, stream: str, base, others: list) -> bytes:
    """One mutation of a valid encoded message of `stream` (it may be valid by chance; the caller checks)."""
    raw = encode(base)
    d = _fields(base)
    floats = [k for k, v in d.items() if isinstance(v, list)]
    kind = int(rng.integers(14))
    if kind == 0:  # truncation
        return raw[: int(rng.integers(len(raw)))]
    if kind == 1:  # bit flips
        b = bytearray(raw)
        for _ in range(int(rng.integers(1, 9))):
            i = int(rng.integers(len(b)))
            b[i] ^= 1 << int(rng.integers(8))
        return bytes(b)
    if kind == 2:  # random bytes
        return rng.bytes(int(rng.integers(0, 300)))
    if kind == 3:  # wrong schema version
        d["v"] = int(rng.choice([0, SCHEMA_VERSION - 1, SCHEMA_VERSION + 1, -1, 2**31, 255]))
        return _pack(d)
    if kind in (4, 5) and floats:  # NaN/±Inf or huge in a vector field
        name = floats[int(rng.integers(len(floats)))]
        value = (
            float(rng.choice([np.nan, np.inf, -np.inf])) if kind == 4 else float(10 ** rng.uniform(4, 300))
        )
        flat = np.asarray(d[name], dtype=np.float64)
        flat.reshape(-1)[int(rng.integers(flat.size))] = value * (1 if kind == 4 else rng.choice([-1, 1]))
        d[name] = flat.tolist()
        return _pack(d)
    if kind == 6 and floats:  # wrong shape
        name = floats[int(rng.integers(len(floats)))]
        v = d[name]
        d[name] = v[:-1] if rng.random() < 0.5 else [*v, v[0]]
        return _pack(d)
    if kind == 7:  # missing field
        k = [k for k in d if k not in ("type", "v")]  # `v` has a default, dropping it stays valid
        del d[k[int(rng.integers(len(k)))]]
        return _pack(d)
    if kind == 8:  # extra field
        d[f"extra_{int(rng.integers(1000))}"] = float(rng.normal())
        return _pack(d)
    if kind == 9:  # another (valid) message type on this key
        return encode(others[int(rng.integers(len(others)))])
    if kind == 10:  # negative seq
        d["seq"] = -int(rng.integers(1, 2**40))
        return _pack(d)
    if kind == 11:  # unknown station id (decodes; the stream guard must refuse it)
        d["station"] = f"intruder-{int(rng.integers(10**6))}"
        return _pack(d)
    if kind == 12:  # oversized, under the Zenoh cap
        d["reason" if stream == "estop" else "pad"] = "x" * int(
            rng.integers(MAX_PAYLOAD_BYTES + 1, MAX_MESSAGE_BYTES - 4096)
        )
        return _pack(d)
    # wrong field types
    k = [k for k in d if k != "type"]
    d[k[int(rng.integers(len(k)))]] = ["abc", None, True, {"a": 1}][int(rng.integers(4))]
    return _pack(d)


def expected_reason(payload: bytes, stream: str) -> str | None:
    """The reason the receiving inbox rejects `payload` with (decode, then the stream guard's sender check);
    None when it would be accepted."""
    expected, allowed, _ = STREAMS[stream]
    try:
        msg = decode(payload, expected)
    except Rejected as exc:
        return exc.reason
    return "unknown_station" if msg.station not in allowed else None


def generate(seed: int, n: int) -> tuple[list[tuple[str, bytes]], Counter, int]:
    """`n` invalid payloads (stream, bytes) in a seeded order, the reason counts per receiving station, and
    how many generated mutations were valid by chance (excluded)."""
    rng = np.random.default_rng(seed)
    bases = _base_messages()
    names = list(SHARES)
    p = np.array([SHARES[s] for s in names])
    out: list[tuple[str, bytes]] = []
    expected: Counter = Counter()
    excluded = 0
    while len(out) < n:
        stream = names[int(rng.choice(len(names), p=p))]
        others = [m for s, m in bases.items() if s != stream]
        payload = _mutate(rng, stream, bases[stream], others)
        reason = expected_reason(payload, stream)
        if reason is None:
            excluded += 1
            continue
        out.append((stream, payload))
        for station in STREAMS[stream][2]:
            expected[(station, reason)] += 1
    return out, expected, excluded


def test_generator_makes_only_invalid_payloads_of_every_reason():
    """The generator covers the reasons the issue lists; every kept payload is one the receiver rejects."""
    payloads, expected, excluded = generate(SEED, 3000)
    reasons = {r for _, r in expected}
    assert {"oversized", "malformed", "bad_version", "bad_shape", "non_finite", "out_of_range"} <= reasons
    assert {"unknown_station", "wrong_type"} <= reasons
    # Each kept payload through the receiving stations' own Inbox (decode and validation on arrival, the
    # stream guard on release): nothing comes out, and it is counted for the reason the generator expects.
    for stream, payload in payloads:
        msg_type, allowed, _ = STREAMS[stream]
        signals = SignalLog("receiver")
        inbox = Inbox(stream, msg_type, LinkConfig(), signals, allowed)
        inbox.push_payload(payload, 0)
        assert inbox.pop_ready(10**18) == []
        assert dict(signals.rejected) == {expected_reason(payload, stream): 1}, (stream, signals.rejected)
    assert any(len(b) > MAX_PAYLOAD_BYTES for _, b in payloads)
    assert max(len(b) for _, b in payloads) < MAX_MESSAGE_BYTES
    assert generate(SEED, 3000)[0] == payloads, "not deterministic"
    assert excluded > 0, "no mutation was valid by chance: the exclusion check is untested"


def test_fuzzed_payloads_at_every_subscriber_are_all_rejected_and_none_executes(make_run):  # noqa: F811
    t_gen = time.perf_counter()
    payloads, expected, excluded = generate(SEED, N_PAYLOADS)
    gen_s = time.perf_counter() - t_gen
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
            for stream, payload in payloads[i : i + BATCH]:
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
    assert blending.size > 0.9 * (RUN_S - 1.4) / DT_S and (blending == BLEND).all(), "left blend"
    t_e, ee = slave.get("ee")  # on the task throughout (offline this scenario stays within 6.5 mm of it)
    task = task_path(load_scenario(run.scenario))
    after = t_e > run.t0_ns + int(1.2e9)
    ref = np.array([task.position_m((t - run.t0_ns) * 1e-9) for t in t_e[after]])
    off_task_m = np.linalg.norm(ee[after] - ref, axis=1).max()
    assert off_task_m < 0.02, f"the tool left the task by {off_task_m * 1e3:.1f} mm: a fuzzed command ran"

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
        excluded_valid_by_chance=excluded,
        publish_s=(end_ns - start_ns) * 1e-9,
        publish_rate_hz=len(payloads) / ((end_ns - start_ns) * 1e-9),
        generate_s=gen_s,
        run_s=RUN_S,
        **{f"rejected_{r}": n for r, n in sorted(by_reason.items())},
    )
