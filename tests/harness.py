"""Starting distributed runs in tests from readiness, not from a fixed lead time.

The stations are launched without `--t0-ns`: the master announces t0 once every required station's
liveliness token is up (common.runtime, START_MARGIN_S later), and each station logs `t0 = <ns>; running`
when it has it. A test waits for that line from every station and takes t0 from it, so a busy machine
delays the start of a run, never its phases relative to t0.
"""

from __future__ import annotations

import os
import re
import subprocess
import time
from pathlib import Path

RUNNING_RE = re.compile(r"t0 = (\d+); running")
READY_RE = re.compile(r"ready (-?\d+\.\d+) s after exec: .* alive on .*; waiting for t0")
# Read at import (collection): Rerun's analytics opt-out sets CI=1 in this process once a recording starts.
STRICT = os.environ.get("CI", "").lower() in ("1", "true", "yes")
"""Under CI (.ci/run installs Chromium) a browser test that cannot run fails instead of skipping."""
STARTUP_TIMEOUT_S = 120.0
"""How long a test waits for every station to be running: a functional bound (a station that never
starts), not a timing one."""


def running_t0_ns(log_text: str) -> int | None:
    """The t0 a station's log says it runs from, or None if it is not running yet."""
    m = RUNNING_RE.search(log_text)
    return int(m.group(1)) if m else None


def wait_running(
    procs: dict[str, subprocess.Popen], logs: dict[str, Path], timeout_s: float = STARTUP_TIMEOUT_S
) -> int:
    """Wait until every process in `procs` logs its running line; return their common t0 (ns).

    Fails when a station exits first, logs no readiness line (liveliness declared, waiting for t0) before
    it, when they disagree on t0, or after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    t0s: dict[str, int] = {}
    while len(t0s) < len(procs):
        for name, p in procs.items():
            if name in t0s:
                continue
            text = logs[name].read_text() if logs[name].exists() else ""
            t0 = running_t0_ns(text)
            if t0 is not None:
                ready = READY_RE.search(text)
                assert ready and ready.start() < RUNNING_RE.search(text).start(), f"{name}: no readiness line"
                t0s[name] = t0
            elif p.poll() is not None:
                raise AssertionError(f"{name} exited with {p.returncode} before running:\n{text}")
        if time.monotonic() > deadline:
            missing = sorted(set(procs) - set(t0s))
            raise AssertionError(f"{missing} not running after {timeout_s:.0f} s")
        time.sleep(0.02)
    assert len(set(t0s.values())) == 1, f"stations disagree on t0: {t0s}"
    return next(iter(t0s.values()))


def sleep_until_ns(t_ns: int) -> int:
    """Sleep until the wall clock reaches `t_ns`; the wall clock then (ns)."""
    wait_s = (t_ns - time.time_ns()) * 1e-9
    if wait_s > 0:
        time.sleep(wait_s)
    return time.time_ns()


def need_chromium() -> None:
    """Skip without the system's Chromium, except under CI (`STRICT`), where that fails the test."""
    import pytest

    from teleop.snapshot import chromium_path

    if chromium_path() is None:
        reason = "needs Chromium (apt-get install chromium; .ci/run installs it)"
        if STRICT:
            pytest.fail(f"CI: {reason}")
        pytest.skip(reason)


def need(ok: bool, reason: str) -> None:
    """Skip when a system package a test needs is missing, except under CI (`STRICT`), where it fails."""
    import pytest

    if not ok:
        if STRICT:
            pytest.fail(f"CI: {reason}")
        pytest.skip(reason)
