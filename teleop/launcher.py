"""`teleop up`: a Zenoh router and the three stations as separate OS processes on this machine.

The stations are started with exactly the commands the compose file runs (`python -m <station> ...`),
their logs streamed with a station prefix. None is given a t0: the master announces it once every station
it needs is alive (common.runtime.START_MARGIN_S later), so a slow start delays the run instead of
cutting its first seconds.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from common.zenoh_net import wait_for_port

log = logging.getLogger(__name__)

STARTUP_TIMEOUT_S = 120.0
"""The stations' start (exec to t0) may take this long before the launcher gives up on the run."""


class LaunchError(RuntimeError):
    """A station or the router failed; the message says which and how."""


def station_command(
    role: str,
    scenario: Path,
    router: str,
    out: Path,
    run_id: str,
    t0_ns: int | None,
    duration_s: float | None = None,
    secure_dir: Path | None = None,
) -> list[str]:
    """The command line of one station process (the same one docker-compose.yml runs)."""
    cmd = [
        sys.executable,
        "-m",
        f"{role}_station",
        "--scenario",
        str(scenario),
        "--router",
        router,
        "--out",
        str(out),
        "--run-id",
        run_id,
    ]
    if t0_ns is not None:
        cmd += ["--t0-ns", str(t0_ns)]
    if duration_s is not None:
        cmd += ["--duration", str(duration_s)]
    if secure_dir is not None:
        cmd += ["--secure", str(secure_dir)]
    return cmd


def _terminate(signum, frame) -> None:
    raise KeyboardInterrupt


def _stream(prefix: str, pipe) -> None:
    for line in iter(pipe.readline, ""):
        sys.stderr.write(f"{prefix} {line}" if not line.startswith("[") else line)
    pipe.close()


def _spawn(name: str, cmd: list[str], env: dict) -> subprocess.Popen:
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        bufsize=1,
        start_new_session=True,
    )
    threading.Thread(target=_stream, args=(f"[{name}]", proc.stdout), daemon=True).start()
    return proc


def _stop(procs: dict[str, subprocess.Popen], timeout_s: float = 10.0) -> None:
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    deadline = time.monotonic() + timeout_s
    for p in procs.values():
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def launch(
    scenario_path: Path,
    out: Path,
    *,
    router: str,
    run_id: str,
    duration_s: float,
    copilot_enabled: bool,
    start_router: bool = True,
    extra_env: dict | None = None,
    secure_dir: Path | None = None,
) -> None:
    """Run router + stations to the end (or Ctrl-C); raise LaunchError if any process fails.

    With `secure_dir` (from `teleop certs`) the router and stations use the secure profile (TLS, mutual
    authentication, usrpwd, ACL); `router` must then be a tls/ endpoint.
    """
    out.mkdir(parents=True, exist_ok=True)
    if threading.current_thread() is threading.main_thread():
        # A shell starts a background job with SIGINT ignored and Python keeps an inherited SIG_IGN:
        # Ctrl-C or `kill -INT` must still stop the run (and the stations, below).
        signal.signal(signal.SIGINT, signal.default_int_handler)
        # SIGTERM (a supervisor, `Popen.terminate`) stops the run the same way: without this the launcher
        # died at once and left its router (and the stations until their end) running.
        signal.signal(signal.SIGTERM, _terminate)
    env = os.environ | {"PYTHONUNBUFFERED": "1"} | (extra_env or {})
    procs: dict[str, subprocess.Popen] = {}
    router_proc = None
    try:
        if start_router:
            router_cmd = [sys.executable, "-m", "teleop.router", "--listen", router]
            if secure_dir is not None:
                router_cmd += ["--secure", str(secure_dir)]
            router_proc = _spawn("router", router_cmd, env)
            try:
                wait_for_port(router, timeout_s=15.0, alive=router_proc)
            except TimeoutError as exc:
                raise LaunchError(f"the Zenoh router did not start on {router}: {exc}") from None
            if router_proc.poll() is not None:
                raise LaunchError(
                    f"the Zenoh router exited with code {router_proc.returncode} "
                    "(port in use, or a broken secure profile; see its log above)"
                )
        roles = ["slave", "copilot", "master"] if copilot_enabled else ["slave", "master"]
        for role in roles:
            procs[role] = _spawn(
                role,
                station_command(role, scenario_path, router, out, run_id, None, duration_s, secure_dir),
                env,
            )
        deadline = time.time() + STARTUP_TIMEOUT_S + duration_s + 60.0
        while procs:
            for role, p in list(procs.items()):
                code = p.poll()
                if code is None:
                    continue
                del procs[role]
                if code != 0:
                    raise LaunchError(f"station {role} exited with code {code}; see its log above")
            if time.time() > deadline:
                raise LaunchError(f"stations {sorted(procs)} did not finish in time")
            time.sleep(0.1)
    except KeyboardInterrupt:
        log.warning("interrupted: stopping the stations")
        raise
    finally:
        held = None
        if threading.current_thread() is threading.main_thread():  # a second signal must not cut the stop
            held = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            _stop(procs)
            if router_proc is not None:
                _stop({"router": router_proc})
        finally:
            for sig, handler in (held or {}).items():
                signal.signal(sig, handler)
