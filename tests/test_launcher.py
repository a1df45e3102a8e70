"""`teleop up` supervision: a dying station fails the run with its name; Ctrl-C stops everything cleanly."""

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.zenoh_net import free_tcp_endpoint

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "triple_pilot.toml"


class Up:
    """`teleop up` in the background, its merged output collected line by line."""

    def __init__(self, out: Path, run_id: str) -> None:
        self.run_id = run_id
        self.router = free_tcp_endpoint()
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "teleop.cli",
                "up",
                str(SCENARIO),
                "--out",
                str(out),
                "--duration",
                "60",
                "--router",
                self.router,
                "--run-id",
                run_id,
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)

    def wait_for(self, text: str, count: int = 1, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while sum(text in line for line in self.lines) < count:
            if time.monotonic() > deadline or self.proc.poll() is not None:
                pytest.fail(f"never saw {text!r} x{count}:\n" + "".join(self.lines))
            time.sleep(0.1)

    def router_pids(self) -> list[int]:
        out = subprocess.run(["pgrep", "-f", f"teleop.router --listen {self.router}"], capture_output=True)
        return [int(p) for p in out.stdout.split()]

    def station_pids(self) -> dict[str, int]:
        out = subprocess.run(
            ["pgrep", "-af", "--", f"--run-id {self.run_id}"], capture_output=True, text=True
        ).stdout
        pids = {}
        for line in out.splitlines():
            pid, cmd = line.split(" ", 1)
            for role in ("master", "copilot", "slave"):
                if f"-m {role}_station" in cmd:
                    pids[role] = int(pid)
        return pids


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_a_dying_station_fails_the_run_and_stops_the_others(tmp_path):
    up = Up(tmp_path / "run", "dies")
    up.wait_for("running 60.0 s", count=3)
    pids = up.station_pids()
    assert set(pids) == {"master", "copilot", "slave"}, pids
    parts = tmp_path / "run" / "signals" / "slave.parts"
    deadline = time.monotonic() + 30
    while not (parts.is_dir() and any(parts.glob("*.json"))):  # the loop has run a second at least
        assert time.monotonic() < deadline, "the slave never wrote a signal segment"
        time.sleep(0.1)
    time.sleep(2.5)
    on_disk = len(list(parts.glob("*.json")))  # whole 1 s segments written before the kill
    subprocess.run(["kill", "-KILL", str(pids["slave"])], check=True)
    code = up.proc.wait(timeout=30)
    output = "".join(up.lines)
    assert code == 1, output
    assert "station slave exited with code -9" in output
    time.sleep(0.5)
    assert not any(alive(p) for p in pids.values()), "stations left running"
    # what the killed slave recorded up to about a second before the kill still loads
    from common.rerun_log import verify_recording
    from common.signals import read_signals

    sig = read_signals(tmp_path / "run")
    slave = sig["slave"]
    assert slave.meta.get("recovered_from_segments", 0) >= 1
    # ... at least every tick of the segments on disk before it (segment k ends at t0 + k + 1 s)
    last_tick_ns = slave.get("final")[0][-1]
    covered_ns = int(slave.meta["t0_ns"]) + on_disk * 10**9 - 2 * 10**7  # minus two 100 Hz ticks
    assert on_disk >= 2 and last_tick_ns >= covered_ns, (on_disk, (covered_ns - last_tick_ns) * 1e-9)
    verify_recording(tmp_path / "run" / "rerun" / "slave.rrd", check_footers=False)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_stops_all_stations_cleanly(tmp_path, sig):
    """Ctrl-C, or SIGTERM from a supervisor (`Popen.terminate`): every station and the router stop."""
    up = Up(tmp_path / "run", f"stop{int(sig)}")
    up.wait_for("running 60.0 s", count=3)
    pids = up.station_pids()
    router = up.router_pids()
    assert len(router) == 1, router
    time.sleep(1.0)
    up.proc.send_signal(sig)
    try:
        code = up.proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        up.proc.kill()
        pytest.fail("teleop up did not stop within 60 s of SIGINT:\n" + "".join(up.lines))
    assert code == 130, "".join(up.lines)
    for role in ("master", "copilot", "slave"):  # each station wrote its signals on the way out
        assert (tmp_path / "run" / "signals" / f"{role}.json").exists(), role
    assert not any(alive(p) for p in pids.values())
    assert not alive(router[0]), "the router was left running"
