"""Issue 5 test 9: several hosts on one machine, a network partition, then recovery.

The router and each station run in their own Linux network namespace (iproute2, needs root): the router's
namespace holds a bridge with the router's address, each station's namespace a veth pair whose other end
is a port of that bridge, so stations reach the router over real TCP on `10.199.0.0/24`. The partition is
the master's link set down for 2 s, then up again (`tc netem` is missing from this kernel). Figures are
printed (`pytest -s`).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from harness import sleep_until_ns, wait_running

from common.safety import SafetyLimits
from common.signals import read_signals

ROOT = Path(__file__).resolve().parent.parent
BASE_SCENARIO = ROOT / "scenarios" / "triple_pilot.toml"
SUBNET = "10.199.0"
ROUTER_IP = f"{SUBNET}.1"
ROUTER_EP = f"tcp/{ROUTER_IP}:7447"
ROLES = ("slave", "copilot", "master")
DT_S = 0.01
BLEND, MASTER_ONLY, COPILOT_ONLY, HOLD = 0.0, 1.0, 2.0, 3.0
LIMITS = SafetyLimits()
PARTITION_S = 2.0


def ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True)


def must(*args: str) -> None:
    r = ip(*args)
    assert r.returncode == 0, f"ip {' '.join(args)}: {r.stderr.strip()}"


class Hosts:
    """One namespace per host (`<prefix>r` router, `<prefix>m|c|s` stations), bridged in the router's."""

    def __init__(self) -> None:
        self.prefix = f"tn{os.getpid() % 100000}"
        self.ns = {role: f"{self.prefix}{role[0]}" for role in ("router", *ROLES)}
        self.created: list[str] = []

    def up(self) -> None:
        for ns in self.ns.values():  # left over by a killed earlier run with the same prefix
            ip("netns", "del", ns)
        r = ip("netns", "add", self.ns["router"])
        if r.returncode != 0:
            pytest.skip(f"cannot create a network namespace (`ip netns add`): {r.stderr.strip()}")
        self.created.append(self.ns["router"])
        rns = self.ns["router"]
        must("-n", rns, "link", "set", "lo", "up")
        must("-n", rns, "link", "add", "br0", "type", "bridge")
        must("-n", rns, "addr", "add", f"{ROUTER_IP}/24", "dev", "br0")
        must("-n", rns, "link", "set", "br0", "up")
        for k, role in enumerate(ROLES, start=2):
            ns = self.ns[role]
            must("netns", "add", ns)
            self.created.append(ns)
            host_end, bridge_end = f"{ns}h", f"{ns}b"
            must("link", "add", host_end, "type", "veth", "peer", "name", bridge_end)
            must("link", "set", host_end, "netns", ns)
            must("link", "set", bridge_end, "netns", rns)
            must("-n", rns, "link", "set", bridge_end, "master", "br0")
            must("-n", rns, "link", "set", bridge_end, "up")
            must("-n", ns, "link", "set", "lo", "up")
            must("-n", ns, "addr", "add", f"{SUBNET}.{k}/24", "dev", host_end)
            must("-n", ns, "link", "set", host_end, "up")

    def link(self, role: str, state: str) -> int:
        """Set a station's own link `up` or `down`; the wall clock right after (ns)."""
        ns = self.ns[role]
        must("-n", ns, "link", "set", f"{ns}h", state)
        return time.time_ns()

    def popen(self, host: str, cmd: list[str], log_path: Path) -> subprocess.Popen:
        env = os.environ | {"PYTHONUNBUFFERED": "1"}
        with log_path.open("w") as f:
            return subprocess.Popen(
                ["ip", "netns", "exec", self.ns[host], *cmd],
                cwd=ROOT,
                env=env,
                stdout=f,
                stderr=subprocess.STDOUT,
            )

    def down(self) -> None:
        for ns in reversed(self.created):  # deleting a namespace deletes its veth ends and the bridge
            ip("netns", "del", ns)


@pytest.fixture
def hosts():
    if shutil.which("ip") is None:
        pytest.skip("iproute2 (`ip`) is not installed")
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (`ip netns add`)")
    h = Hosts()
    try:
        h.up()
        yield h
    finally:
        h.down()


def first_at(t_ns: np.ndarray, ok: np.ndarray, after_ns: int) -> int:
    idx = np.flatnonzero((t_ns >= after_ns) & ok)
    assert idx.size, "the expected state never occurred"
    return int(t_ns[idx[0]])


def test_partition_of_the_master_host_holds_then_recovers(hosts, tmp_path):
    """Master link down 2 s → the slave stops blending (hold or co-pilot-only) within watchdog + one tick of
    the last master command, stays out of blend during the partition, and blends again once the link is up."""
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(BASE_SCENARIO.read_text())
    duration_s = 7.0
    procs: dict[str, subprocess.Popen] = {}
    logs = {name: tmp_path / f"{name}.log" for name in ("router", *ROLES)}
    try:
        procs["router"] = hosts.popen(
            "router", [sys.executable, "-m", "teleop.router", "--listen", ROUTER_EP], logs["router"]
        )
        for role in ROLES:
            cmd = [
                sys.executable,
                "-m",
                f"{role}_station",
                "--scenario",
                str(scenario),
                "--router",
                ROUTER_EP,
            ]
            cmd += ["--out", str(tmp_path / "run"), "--run-id", "netns"]
            cmd += ["--duration", str(duration_s), "--no-rerun"]
            procs[role] = hosts.popen(role, cmd, logs[role])
        # the master makes t0 once all are alive; phases count from the t0 they log when running
        t0_ns = wait_running({r: procs[r] for r in ROLES}, logs)

        def at(t_s: float) -> int:
            return sleep_until_ns(t0_ns + int(t_s * 1e9))

        at(2.0)
        down_ns = hosts.link("master", "down")
        at(2.0 + PARTITION_S)
        up_ns = hosts.link("master", "up")
        for role in ROLES:
            try:
                procs[role].wait(timeout=duration_s + 30)
            except subprocess.TimeoutExpired:
                procs[role].kill()
                procs[role].wait()
            assert procs[role].returncode == 0, (
                f"{role} exited {procs[role].returncode}:\n{logs[role].read_text()}"
            )
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()

    slave = read_signals(tmp_path / "run")["slave"]
    t_a, auth = slave.get("authority")
    code = auth[:, 0]
    assert (code[(t_a > t0_ns + 1.2e9) & (t_a < down_ns)] == BLEND).all(), "not blending before the partition"
    t_m, age = slave.get("forward_delay_s")
    sent_ns = t_m - np.round(age[:, 0] * 1e9).astype(np.int64)
    before_up = t_m < up_ns
    last_master_ns = int(t_m[before_up][-1])  # consumed one link delay after it was sent
    last_sent_ns = int(sent_ns[before_up][-1])
    assert last_sent_ns <= down_ns + int(0.05e9), "master commands sent over a downed link arrived"
    out_ns = first_at(t_a, code != BLEND, down_ns)
    out_after_last_s = (out_ns - last_master_ns) * 1e-9
    assert out_after_last_s <= LIMITS.watchdog_timeout_ms * 1e-3 + DT_S + 0.05, out_after_last_s
    during = (t_a >= out_ns) & (t_a < up_ns)
    assert np.isin(code[during], (HOLD, COPILOT_ONLY)).all(), "master authority during the partition"
    t_p, present = slave.get("master_present")
    gone_ns = first_at(t_p, present[:, 0] == 0.0, down_ns)
    back_ns = first_at(t_p, present[:, 0] == 1.0, up_ns)
    blend_ns = first_at(t_a, code == BLEND, up_ns)
    blend_after_up_s = (blend_ns - up_ns) * 1e-9
    assert blend_after_up_s <= 2.0 + LIMITS.stale_after_s, blend_after_up_s
    assert (code[t_a >= blend_ns + int(0.5e9)] == BLEND).all(), "did not stay in blend after the partition"
    mode = {HOLD: "hold", COPILOT_ONLY: "copilot_only"}[float(code[t_a == out_ns][0])]
    print(
        f"\n[netns partition] master link down {PARTITION_S} s: {mode} "
        f"{(out_ns - down_ns) * 1e-9:.3f} s after link down "
        f"({out_after_last_s:.3f} s after the last master command); "
        f"master liveliness gone {(gone_ns - down_ns) * 1e-9:.3f} s after down, "
        f"back {(back_ns - up_ns) * 1e-9:.3f} s after up; blend {blend_after_up_s:.3f} s after link up"
    )
