"""Issue 5 test 8: a flood on an allowed key → master command latency p99 against an unflooded baseline.

Two runs of the same scenario in one test (router in this process, stations as `python -m <role>_station`
processes, as tests/test_faults.py runs them): a baseline, then one where this test's own Zenoh client
session publishes on the master command key replays of master commands it captured earlier in that run
(valid payloads, old sequence numbers) alternating with junk bytes: first at a paced rate (phase A), then
as fast as it can (phase B). The master command latency at the slave is its `forward_delay_s` minus the
configured forward delay, compared with the baseline over the same task-time window. Phase A must keep the
latency within a generous bound; phase B only has to stay safe (nothing replayed, nothing stale executed,
blend again after the flood), since its figure shows the slave's single loop thread saturating. Figures
are printed (`pytest -s`).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import zenoh
from harness import sleep_until_ns, wait_running

from common import keys
from common.safety import SafetyLimits
from common.signals import read_signals
from common.zenoh_net import client_config, free_tcp_endpoint, router_config

ROOT = Path(__file__).resolve().parent.parent
BASE_SCENARIO = ROOT / "scenarios" / "triple_pilot.toml"
DURATION_S = 5.5
DT_S = 0.01  # the scenario's control period (100 Hz)
FORWARD_DELAY_S = 0.5  # triple_pilot's [link] forward_delay_s
LIMITS = SafetyLimits()  # triple_pilot sets no [safety]
BLEND = 0.0  # the slave's authority code
PACED_RATE_HZ = 5000.0
PHASES_S = {"paced": (1.0, 2.0), "full": (2.3, 3.3)}  # task time of each flood phase
# Phase A (paced flood): the figure is what the issue asks to report; the bound only catches a collapse.
# Before the per-input backlog cap (common.runtime.MAX_BACKLOG) this measured 15 ms extra p99 in quiet runs,
# 237 ms in one fresh-clone `make test` and 1.3 s on a machine busy with training jobs (the slave's single
# loop shares 2 cores with the flooding client, the router and the other stations); with the cap, 11 ms on
# that busy machine. 0.5 s stays below the 1 s staleness bound, so commands still execute.
EXTRA_P99_BOUND_S = 0.5
RECOVERED_FROM_S = 5.0  # phase B's backlog is cleared by then (measured ≈ 1 s after the flood)
JUNK = b"\x00\xffnot a message"


def flood(pub, replays: list[bytes], end_ns: int, rate_hz: float | None, counts: dict[str, int]) -> None:
    """Replays alternating with junk until `end_ns`, paced to `rate_hz` (None: as fast as possible)."""
    start_ns, k = time.time_ns(), 0
    while (now_ns := time.time_ns()) < end_ns:
        if rate_hz is not None and k >= (now_ns - start_ns) * 1e-9 * rate_hz:
            continue
        if k % 2:
            pub.put(JUNK)
            counts["junk"] += 1
        else:
            pub.put(replays[(k // 2) % len(replays)])
            counts["replays"] += 1
        k += 1
    counts["sent"] += k


def run_stations(tmp_path: Path, name: str, duration_s: float, during) -> tuple[dict, int, object]:
    """One run of the scenario (router in this process, the three stations as processes, started without
    `--t0-ns`: the master makes t0 once all are alive). `during(session, run_id, t0_ns)` runs on this
    test's own client session once every station is running; returns (signals, t0_ns, what it returned)."""
    ep = free_tcp_endpoint()
    run_id = f"flood-{name}"
    out = tmp_path / name
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(BASE_SCENARIO.read_text())
    router = zenoh.open(router_config(ep))
    procs: dict[str, subprocess.Popen] = {}
    logs = {role: tmp_path / f"{name}-{role}.log" for role in ("slave", "copilot", "master")}
    try:
        env = os.environ | {"PYTHONUNBUFFERED": "1"}
        with zenoh.open(client_config(ep)) as s:
            for role in ("slave", "copilot", "master"):
                cmd = [sys.executable, "-m", f"{role}_station", "--scenario", str(scenario), "--router", ep]
                cmd += ["--out", str(out), "--run-id", run_id, "--duration", str(duration_s), "--no-rerun"]
                with logs[role].open("w") as f:
                    procs[role] = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT)
            t0_ns = wait_running(procs, logs)
            result = during(s, run_id, t0_ns)
            for role, p in procs.items():
                p.wait(timeout=duration_s + 60)
                assert p.returncode == 0, f"{name}: {role} exited {p.returncode}:\n{logs[role].read_text()}"
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        router.close()
    return read_signals(out), t0_ns, result


def run_once(tmp_path: Path, name: str, with_flood: bool) -> tuple[dict, int, dict[str, dict[str, int]]]:
    """One run; returns (signals, t0_ns, per phase: sent, replays, junk)."""

    def during(s, run_id: str, t0_ns: int) -> dict[str, dict[str, int]]:
        counts = {phase: {"sent": 0, "replays": 0, "junk": 0} for phase in PHASES_S}
        captured: list[bytes] = []
        lock = threading.Lock()

        def capture(sample) -> None:
            with lock:
                if len(captured) < 50:
                    captured.append(sample.payload.to_bytes())

        sub = s.declare_subscriber(keys.master_commands(run_id), capture)
        pub = s.declare_publisher(keys.master_command(run_id))
        at = lambda t_s: sleep_until_ns(t0_ns + int(t_s * 1e9))  # noqa: E731
        at(PHASES_S["paced"][0])
        sub.undeclare()
        with lock:
            replays = list(captured)
        assert replays, "captured no master command to replay"
        if with_flood:
            for phase, rate_hz in (("paced", PACED_RATE_HZ), ("full", None)):
                at(PHASES_S[phase][0])
                flood(pub, replays, t0_ns + int(PHASES_S[phase][1] * 1e9), rate_hz, counts[phase])
        return counts

    return run_stations(tmp_path, name, DURATION_S, during)


def extra_latency_s(slave, t0_ns: int, from_s: float, to_s: float, min_samples: int = 11) -> np.ndarray:
    """Latency beyond the link delay of the master commands sent in task time [from_s, to_s)."""
    t_m, age = slave.get("forward_delay_s")
    sent_s = (t_m - np.round(age[:, 0] * 1e9).astype(np.int64) - t0_ns) * 1e-9
    sel = (sent_s >= from_s) & (sent_s < to_s)
    assert sel.sum() >= min_samples, sel.sum()
    return age[sel, 0] - FORWARD_DELAY_S


def test_flood_on_the_master_key_is_rejected_and_latency_reported(tmp_path):
    base, base_t0, _ = run_once(tmp_path, "baseline", with_flood=False)
    flooded, t0_ns, counts = run_once(tmp_path, "flooded", with_flood=True)
    slave = flooded["slave"]

    # Nothing of the flood executed: consumed master commands strictly in send order, none stale.
    t_m, age = slave.get("forward_delay_s")
    sent_ns = t_m - np.round(age[:, 0] * 1e9).astype(np.int64)
    assert (np.diff(sent_ns) > 0).all(), "a replayed master command was executed"
    _, used_age = slave.get("delayed_age_s")
    assert used_age.max() <= LIMITS.stale_after_s, used_age.max()
    rejected = slave.rejected
    junk = sum(c["junk"] for c in counts.values())
    replays = sum(c["replays"] for c in counts.values())
    assert 0 < rejected.get("malformed", 0) <= junk, (rejected, junk)
    # a replay of a command the slave accepted is duplicate_or_replay; of one it never accepted (dropped
    # as overloaded in the flood), out_of_order
    replayed = rejected.get("duplicate_or_replay", 0) + rejected.get("out_of_order", 0)
    assert 0 < rejected.get("duplicate_or_replay", 0) and replayed <= replays, (rejected, replays)
    clean = base["slave"].rejected
    assert clean.get("duplicate_or_replay", 0) == clean.get("out_of_order", 0) == 0, clean
    t_a, auth = slave.get("authority")
    task_s = (t_a - t0_ns) * 1e-9
    # Up to 0.1 s before the end: all stations stop at DURATION_S, and the slave's last tick may already
    # see the master's liveliness gone (seen once under load: the very last sample was co-pilot only).
    after = (task_s >= RECOVERED_FROM_S) & (task_s < DURATION_S - 0.1)
    assert after.sum() > 0.3 / DT_S and (auth[after, 0] == 0.0).all(), "not blending again after the flood"

    rows = []
    for phase, (from_s, to_s) in PHASES_S.items():
        base_extra = extra_latency_s(base["slave"], base_t0, from_s, to_s)
        # phase B saturates the slave's loop: how many real commands still get through is its figure
        # (once 10 of 100 on a quiet machine), not a condition; phase A must keep nearly all of them
        flood_extra = extra_latency_s(slave, t0_ns, from_s, to_s, min_samples=11 if phase == "paced" else 0)
        n_base = len(base_extra)
        p99_base = np.quantile(base_extra, 0.99)
        p50_flood, p99_flood = np.quantile(flood_extra, [0.5, 0.99]) if len(flood_extra) else (np.nan,) * 2
        during = (task_s >= from_s + FORWARD_DELAY_S) & (task_s < to_s + FORWARD_DELAY_S)
        blend = float((auth[during, 0] == 0.0).mean())
        rate = counts[phase]["sent"] / (to_s - from_s)
        rows.append((phase, rate, p99_base, p99_flood, len(flood_extra), n_base, blend))
        print(
            f"\n[flood] {phase}: {counts[phase]['sent']} sent ({rate:.0f}/s, half replays, half junk); "
            f"master command extra latency p50/p99 baseline {np.median(base_extra) * 1e3:.1f}/"
            f"{p99_base * 1e3:.1f} ms, flooded "
            f"{p50_flood * 1e3:.1f}/{p99_flood * 1e3:.1f} ms; "
            f"commands executed {len(flood_extra)} of {n_base} (baseline); blend fraction {blend:.3f}"
        )
    print(f"[flood] rejected at the slave {dict(rejected)}; sent {junk} junk, {replays} replays; 0 executed")
    phase, _, p99_base, p99_flood, n_flood, n_base, blend = rows[0]
    assert p99_flood - p99_base <= EXTRA_P99_BOUND_S, (phase, p99_flood, p99_base)
    assert n_flood >= 0.95 * n_base and blend >= 0.95, (phase, n_flood, n_base, blend)


# ---------------------------------------------------------------- forged copies on every key

FORGE_RUN_S = 9.0
FORGE_S = (1.5, 7.5)  # task time of the flood: 6 s
FORGE_RATE_HZ = 4000.0  # payloads per second over all keys (the issue: about 3,500)
FORGE_KINDS = ("noise", "empty", "truncated", "flipped", "replay", "nan", "inf", "huge", "unknown_field")
ZEROS_EVERY = 400  # one payload in this many is 2 MB of zeros
ZEROS_BYTES = 2_000_000


def _every_number(obj, value: float):
    """`obj` (decoded MessagePack) with every number, at any depth, replaced by `value`."""
    if isinstance(obj, dict):
        return {k: _every_number(v, value) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_every_number(v, value) for v in obj]
    if isinstance(obj, (int, float)) and not isinstance(obj, bool):
        return value
    return obj


def forge(rng: np.random.Generator, kind: str, genuine: bytes) -> bytes:
    """One bad payload of `kind` made from a genuine one heard on the same key."""
    if kind == "noise":
        return rng.bytes(int(rng.integers(1, 300)))
    if kind == "empty":
        return b""
    if kind == "truncated":
        return genuine[: int(rng.integers(len(genuine)))]
    if kind == "flipped":  # three bytes changed: a copy that may still decode, with another epoch or seq
        b = bytearray(genuine)
        for i in rng.choice(len(b), size=min(3, len(b)), replace=False):
            b[i] ^= int(rng.integers(1, 256))
        return bytes(b)
    if kind == "replay":
        return genuine
    d = msgspec.msgpack.decode(genuine)
    if kind == "unknown_field":
        return msgspec.msgpack.encode(d | {"unknown_field": 1.0})
    value = {"nan": math.nan, "inf": math.inf * float(rng.choice([-1, 1])), "huge": 1e308}[kind]
    return msgspec.msgpack.encode(_every_number(d, value))


def forged_flood(s, t0_ns: int) -> dict:
    """From FORGE_S[0] to FORGE_S[1]: on every key heard under teleop/** (from the other sessions), bad
    copies of what was last heard on it, FORGE_KINDS in turn and now and then 2 MB of zeros, paced to
    FORGE_RATE_HZ. Returns what was sent, per key and per kind."""
    heard: dict[str, list[bytes]] = {}
    lock = threading.Lock()

    def on_sample(sample) -> None:
        with lock:
            ring = heard.setdefault(str(sample.key_expr), [])
            ring.append(sample.payload.to_bytes())
            del ring[:-16]

    sub = s.declare_subscriber("teleop/**", on_sample, allowed_origin=zenoh.Locality.REMOTE)
    rng = np.random.default_rng(20261222)
    per_key: dict[str, int] = {}
    per_kind = dict.fromkeys((*FORGE_KINDS, "zeros_2mb"), 0)
    start_ns = sleep_until_ns(t0_ns + int(FORGE_S[0] * 1e9))
    end_ns = t0_ns + int(FORGE_S[1] * 1e9)
    k = 0
    while (now_ns := time.time_ns()) < end_ns:
        if k >= (now_ns - start_ns) * 1e-9 * FORGE_RATE_HZ:
            time.sleep(0.0005)
            continue
        with lock:
            keys_heard = sorted(heard)
            key = keys_heard[k % len(keys_heard)]
            genuine = heard[key][int(rng.integers(len(heard[key])))]
        if k % ZEROS_EVERY == ZEROS_EVERY - 1:
            kind, payload = "zeros_2mb", bytes(ZEROS_BYTES)
        else:
            kind = FORGE_KINDS[(k // len(keys_heard)) % len(FORGE_KINDS)]
            payload = forge(rng, kind, genuine)
        s.put(key, payload)
        per_key[key] = per_key.get(key, 0) + 1
        per_kind[kind] += 1
        k += 1
    sub.undeclare()
    return {
        "sent": k,
        "seconds": (time.time_ns() - start_ns) * 1e-9,
        "per_key": per_key,
        "per_kind": per_kind,
    }


def test_forged_copies_on_every_key_change_nothing(tmp_path):
    """Issue 17: a client on the router floods every key it hears under teleop/** with random noise, empty,
    truncated and 3-byte-changed copies of genuine messages, verbatim replays, copies with every number
    NaN, ±Inf or 1e308, copies with an unknown field and now and then 2 MB of zeros, 4,000 payloads/s for
    6 s. No single one may drive the slave: its final command stays within 1.2× the clean run's error +
    2 mm, and it blends on every tick (its other modes are fail-overs and holds)."""
    from common.metrics import compute_metrics

    clean, clean_t0, _ = run_stations(tmp_path, "clean", FORGE_RUN_S, lambda s, run_id, t0: None)
    flooded, t0_ns, sent = run_stations(
        tmp_path, "forged", FORGE_RUN_S, lambda s, run_id, t0: forged_flood(s, t0)
    )
    rate = sent["sent"] / sent["seconds"]
    # The forger paces itself at FORGE_RATE_HZ from one Python process; beside a busy core it reached
    # 3,264/s in a fresh clone's run. Its rate is the machine's, not the stations' behaviour: what must
    # hold is that the flood lasted the window and was far above the genuine traffic (each forged key
    # carries 100 Hz of genuine messages; 2,500/s over its keys is several times that on each).
    assert rate >= 2500 and sent["seconds"] >= 5.9, sent
    receivers = {  # each genuine stream's key, and the station that subscribes to it
        keys.master_command("flood-forged"): "slave",
        keys.copilot_command("flood-forged"): "slave",
        keys.slave_state("flood-forged"): "master",
    }
    for key in receivers:
        assert sent["per_key"].get(key, 0) > 0.2 * sent["sent"], (key, sent["per_key"])

    err = {}
    for name, sig in (("clean", clean), ("forged", flooded)):
        err[name] = compute_metrics(sig)["rmse_x"]["final_vs_ref"]
    slave = flooded["slave"]
    t_a, auth = slave.get("authority")
    code = auth[:, 0]
    first_blend = int(np.flatnonzero(code == BLEND)[0])
    # Up to 0.1 s before the end: every station stops at the run's end, and the slave's last ticks may
    # already see the master's liveliness gone.
    judged = code[first_blend : int(np.searchsorted(t_a, t0_ns + int((FORGE_RUN_S - 0.1) * 1e9)))]
    flood_ticks = int(((t_a >= t0_ns + int(FORGE_S[0] * 1e9)) & (t_a < t0_ns + int(FORGE_S[1] * 1e9))).sum())
    rejected = {role: dict(flooded[role].rejected) for role in ("master", "copilot", "slave")}
    print(
        f"\n[forged flood] {sent['sent']} payloads in {sent['seconds']:.2f} s ({rate:.0f}/s) on"
        f" {len(sent['per_key'])} keys {sent['per_key']}, per kind {sent['per_kind']}; rejected {rejected};"
        f" final_vs_ref x RMSE clean {err['clean'] * 1e3:.2f} mm, flooded {err['forged'] * 1e3:.2f} mm;"
        f" slave ticks judged {judged.size} (during the flood {flood_ticks}), not in blend"
        f" {int((judged != BLEND).sum())}"
    )
    # the slave kept stepping through the flood (half its ticks: a loaded machine misses some, a locked
    # stream or a stalled loop misses them all)
    assert flood_ticks >= 0.5 * (FORGE_S[1] - FORGE_S[0]) / DT_S, flood_ticks
    assert (judged == BLEND).all(), f"left blend on {int((judged != BLEND).sum())} of {judged.size} ticks"
    assert err["forged"] <= 1.2 * err["clean"] + 0.002, err
    # copies that decoded with another epoch or a seq ahead were held, never executed, and counted (the
    # slave hears twice the master's share; runs here counted 18-29 at the slave, 0-11 at the master)
    held = sum(
        rejected[r].get(k, 0) for r in ("slave", "master") for k in ("unconfirmed_epoch", "unconfirmed_jump")
    )
    assert held > 0, rejected
    # the receivers counted the flood, by reason: at least everything undecodable or out of range
    for role in ("slave", "master"):
        to_it = sum(n for key, n in sent["per_key"].items() if receivers.get(key) == role)
        assert sum(rejected[role].values()) >= 0.5 * to_it, (role, to_it, rejected[role])
