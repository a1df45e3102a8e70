"""Zenoh key expressions, all under `teleop/<run_id>/**` (one place, so ACLs and tools agree)."""

from __future__ import annotations

import functools

ROOT = "teleop"


def run_root(run_id: str) -> str:
    if not run_id or any(c in run_id for c in "/*$?#"):
        raise ValueError(f"run_id {run_id!r} must be non-empty and contain none of / * $ ? #")
    return f"{ROOT}/{run_id}"


def master_command(run_id: str, station: str = "master") -> str:
    """Fused master command X_mc (MasterCommand), master → slave over the delayed link."""
    return f"{run_root(run_id)}/master/{station}/command"


def copilot_command(run_id: str, station: str = "copilot") -> str:
    """Co-pilot filtered command X_cpf (CopilotCommand), co-pilot → slave over the LAN."""
    return f"{run_root(run_id)}/copilot/{station}/command"


def slave_state(run_id: str, station: str = "slave") -> str:
    """Slave state and measured force (SlaveState), slave → master over the delayed link."""
    return f"{run_root(run_id)}/slave/{station}/state"


def start(run_id: str) -> str:
    """The run's task-clock origin t0 (StartAnnouncement), published by the master."""
    return f"{run_root(run_id)}/t0"


def estop(run_id: str) -> str:
    """Emergency stop (EmergencyStop): any station may raise it; latched until an explicit reset."""
    return f"{run_root(run_id)}/estop"


def alive(run_id: str, role: str, station: str) -> str:
    """Liveliness token of one station process."""
    return f"{run_root(run_id)}/alive/{role}/{station}"


def alive_all(run_id: str) -> str:
    return f"{run_root(run_id)}/alive/**"


def master_commands(run_id: str) -> str:
    return f"{run_root(run_id)}/master/*/command"


def copilot_commands(run_id: str) -> str:
    return f"{run_root(run_id)}/copilot/*/command"


def slave_states(run_id: str) -> str:
    return f"{run_root(run_id)}/slave/*/state"


@functools.lru_cache(maxsize=4096)
def matches(pattern: str, key: str) -> bool:
    """Whether a concrete key matches a pattern with `*` (one chunk) and `**` (any chunks), as Zenoh does.

    For the offline runner, which routes messages without a Zenoh session.
    """
    p, k = pattern.split("/"), key.split("/")

    def go(i: int, j: int) -> bool:
        if i == len(p):
            return j == len(k)
        if p[i] == "**":
            return any(go(i + 1, jj) for jj in range(j, len(k) + 1))
        return j < len(k) and (p[i] == "*" or p[i] == k[j]) and go(i + 1, j + 1)

    return go(0, 0)
