"""Where a run came from: git commit, package versions, model file hashes (reads files; no network)."""

from __future__ import annotations

import hashlib
import os
import subprocess
from importlib import metadata
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
MODELS_DIR = Path(os.environ.get("TELEOP_MODELS_DIR", REPO_ROOT / "models"))
"""Where the shipped models live (`TELEOP_MODELS_DIR` overrides, e.g. in a container)."""


def repo_path(path: str | Path) -> Path:
    """A path a scenario names (a model, a recording): as given if absolute, else from the repo root, so it
    is the same file whatever directory a station runs in."""
    p = Path(path)
    return p if p.is_absolute() else REPO_ROOT / p


PACKAGES = ("eclipse-zenoh", "numpy", "scipy", "torch", "pybullet", "filterpy", "rerun-sdk", "msgspec")


def git_sha() -> str:
    """HEAD of the checkout (`TELEOP_GIT_SHA` overrides, e.g. in a container without .git)."""
    env = os.environ.get("TELEOP_GIT_SHA")
    if env:
        return env
    try:
        out = subprocess.run(
            ["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        )
        sha = out.stdout.strip()
        if out.returncode != 0 or not sha:
            return "unknown"
        dirty = subprocess.run(
            ["git", "-C", str(REPO_ROOT), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def package_versions() -> dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def sha256_file(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
