"""Rerun recording of one teleoperation run, shared by all stations.

Every station process opens a `RunLog` with the same application id (`"teleop"`) and recording id (the run id)
and saves to its own file `<run_dir>/rerun/<station>.rrd`; after the run `merge_recordings` joins them into
`<run_dir>/recording.rrd`, one recording the viewer shows as a whole, and `verify_recording` checks a file
with `rerun rrd verify`. Rerun is imported only inside this module's functions, so importing it is cheap and a
disabled `RunLog` (no file, no viewer) never loads the SDK.

Timelines: `time` is a timestamp on the shared clock (`time.time_ns()`, ns since the Unix epoch) and
`task_time` a duration since the task start `t0` once `set_t0_ns` was called.

Cost: `rr.log` takes ~30 µs per call in rerun-sdk 0.41, too slow for ~25 signals per tick of a 1 kHz loop.
Scalars, points and joint transforms are therefore kept in plain arrays (`array.array`) and sent as one Arrow
record batch per group of entities (`RecordingStream.send_record_batch`) every `flush_ticks` calls of
`set_time_ns`, or sooner when a live viewer is attached and the shared clock has moved on by `flush_period_s`
(and on `flush`/`close`). Every send makes one chunk per entity in the file, and small chunks cost ~1 kB each,
so file-only logging waits for full batches. Path line strips are buffered the same way; text logs and the
URDF are rare, queued with their time and logged with the next batch through `rr.log` (in worker mode as a
message of their own, which the outbox bound never drops: losing the URDF would lose the robot).

Front and back: `RunLog` is the front, which buffers on the caller's thread and never touches Rerun; at a
flush it hands one `_Batch` of raw columns to a back that owns the stream and builds the Arrow batches and
joint transforms (4-9 ms a flush on the slave). The default back (`_Back`) runs in the same thread, as the
offline runner and the tests use it. With `worker=True` (the station processes) the same `_Back` runs in a
worker process (`_worker_main`, started by `subprocess` in the constructor): each batch goes pickled down a
non-blocking pipe, bytes the pipe does not take wait in a bounded outbox for the next calls, whole batches
beyond the bound are dropped and counted (`dropped_batches`), and a worker that dies, or does not start,
stops the recording, not the station. `close` has one deadline for all of it (WORKER_CLOSE_TIMEOUT_S, within
the ~10 s a launcher or `docker stop` gives a station) and kills a worker that would not finish. The
station process then never imports rerun or pyarrow (in `teleop.rerun_flush_bench` 34 against 128 MB RSS;
`teleop bench` measures each station beside its worker, docs/benchmarks.md), and a batch costs the loop
thread ~1.0-1.1 ms (p50, the sending tick's ~0.55-0.6 ms plus the following ticks that feed the 64 kB pipe)
instead of 6-7 ms (slave-like load on this 2-vCPU machine, measured by `teleop.rerun_flush_bench`). A worker
thread instead would share the GIL with the loop (tried: +44 µs on the loop's median step). The worker mode
needs POSIX (pass_fds, non-blocking pipes); elsewhere `worker=True` runs the back in-process.

Robot: the URDF goes through Rerun's built-in URDF importer (`log_file_from_path`, static, under
`world/robot`), which since Rerun 0.28 names one transform frame per link and logs the joint origins to
`/tf_static`. A joint moves by logging a `Transform3D` whose `parent_frame`/`child_frame` are those link
frames (the entity path no longer matters); `rerun.urdf.UrdfTree` computes exactly that from the joint value
(origin composed with the motion about the axis), so we use it instead of our own kinematics.

Usage analytics: the viewer and the `rerun` CLI of rerun 0.41 report anonymous usage unless opted out; its
pipeline (`re_analytics/src/native/pipeline.rs`) stays off when the `CI` environment variable is set (to any
value) or when `~/.config/rerun/analytics.json` (under `$XDG_CONFIG_HOME`) says `"analytics_enabled": false`,
which is what `rerun analytics disable` writes; `FORCE_RERUN_ANALYTICS` overrides both. There is no
Rerun-specific opt-out variable, so `disable_analytics()` sets `CI=1` (unless `CI` is set already) in this
process's environment before any stream is made; the CLI calls here and a spawned viewer inherit it. The
persistent, user-wide opt-out is `rerun analytics disable`. Side effect: Rerun warns when a viewer is spawned
with `CI` set.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import pickle
import re
import selectors
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from array import array
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

APPLICATION_ID = "teleop"
ROBOT_ENTITY = "world/robot"
JOINT_TRANSFORMS_ENTITY = "world/robot/joint_transforms"  # + "/<joint name>", one Transform3D each
WORLD_FRAME_ENTITY = "frames/robot_base"  # the edge from `tf#/world` to the URDF's root link
TIMELINE = "time"
TASK_TIMELINE = "task_time"
TEXT_LEVELS = ("CRITICAL", "ERROR", "WARN", "INFO", "DEBUG", "TRACE")
MOVABLE_JOINT_TYPES = ("revolute", "continuous", "prismatic")
CLI_TIMEOUT_S = 300.0
FLUSH_TIMEOUT_S = 30.0
MAX_PENDING = 100_000  # buffered samples that force a send even before the flush period is up
WORKER_OUTBOX_BYTES = 64 << 20  # batches a stalled worker may owe before we drop whole ones
# Size asked of the kernel for the worker's pipe; None keeps Linux's 64 kB. Measured with
# teleop.rerun_flush_bench: at 1 MB a slave's whole ~1 MB batch goes in one write, which costs that tick
# 0.3-1 ms of copying; at 64 kB the flush tick writes 64 kB (~50 µs) and the next due ticks the rest.
WORKER_PIPE_BYTES: int | None = None
# The worker's niceness: at 0 its wake-ups preempt a loop without real-time priority more often (2 vCPUs,
# 400 logging ticks/s, worst tick that sends nothing, three pairs of runs: 3.6-5.3 ms at 0, 0.3-3.0 ms at 10).
WORKER_NICE = 10
WORKER_START_TIMEOUT_S = 60.0
# One deadline for the whole of a worker-mode close (rest of the outbox, footer, exit): the launcher
# (teleop/launcher.py `_stop`) and `docker stop` give a station 10 s before SIGKILL, and the station still
# has to exit after this.
WORKER_CLOSE_TIMEOUT_S = 8.0
# The last part of that deadline, kept for the worker to finish once its input ends: what the pipe still
# holds (<= 64 kB, about one batch), the footer and its exit. Bytes still in the outbox by then are dropped.
WORKER_FINISH_S = 2.0
# With a live sink (viewer, gRPC server) the worker's finish gets this much of the deadline instead:
# Rerun's gRPC sink waits up to 5 s for a final connection attempt when the viewer is gone (measured).
WORKER_FINISH_LIVE_S = 6.5
# How long the worker's own final flush may wait for a live sink (viewer, server) before it drops it
# and writes the footer: within WORKER_FINISH_S, or the station kills it first.
WORKER_FINAL_FLUSH_S = 1.0
# After its input ended, the worker exits by SIGALRM if finishing still hangs: with the station dead
# nobody else would end it.
WORKER_WATCHDOG_S = 60
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
# The worker mode needs POSIX: pass_fds, non-blocking pipes and selectors on them; elsewhere Rerun runs
# in-process.
_WORKER_SUPPORTED = os.name == "posix"

# Column kinds of the tick buffer; each maps to one Rerun component.
_SCALAR = "scalar"  # Scalars:scalars, one float64
_POINT = "point"  # Points3D:positions, one xyz (float32)
_STRIP = "strip"  # LineStrips3D:strips, one strip of (n, 3) float32 points
_AXES = ("x", "y", "z")


def disable_analytics() -> None:
    """Opt this process and the Rerun binaries it starts out of Rerun's usage analytics (see module doc)."""
    os.environ.setdefault("CI", "1")
    if os.environ.get("FORCE_RERUN_ANALYTICS", "").strip().lower() in ("1", "true", "yes", "on"):
        log.warning("FORCE_RERUN_ANALYTICS is set: Rerun analytics stay on despite the opt-out")


def rerun_cli() -> list[str]:
    """Command prefix that runs the `rerun` CLI of the installed rerun-sdk (the binary in `rerun_cli`)."""
    override = os.environ.get("RERUN_CLI_PATH")  # honoured by rerun's own entry point too
    if override:
        return [override]
    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("the rerun CLI is missing: install rerun-sdk (package rerun_cli not found)")
    exe = "rerun.exe" if sys.platform.startswith("win") else "rerun"
    for folder in spec.submodule_search_locations:
        if (Path(folder) / exe).is_file():
            return [str(Path(folder) / exe)]
    return [sys.executable, "-m", "rerun_cli"]


def _run_cli(args: Sequence[str], what: str) -> subprocess.CompletedProcess[str]:
    """Run `rerun <args>` with analytics off; RuntimeError with its output if it fails."""
    disable_analytics()
    env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "warn"), "NO_COLOR": "1"}
    cmd = [*rerun_cli(), *args]
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, env=env, timeout=CLI_TIMEOUT_S, check=False
        )
    except subprocess.TimeoutExpired as exc:
        raise RuntimeError(f"{what}: `rerun {' '.join(args)}` timed out after {CLI_TIMEOUT_S:.0f} s") from exc
    if proc.returncode != 0:
        out = _ANSI.sub("", (proc.stderr + proc.stdout).strip())
        raise RuntimeError(f"{what} failed (exit {proc.returncode}): {out}")
    return proc


def merge_recordings(paths: Sequence[Path], out_path: Path, *, compact: bool = True) -> Path:
    """Merge the stations' `.rrd` files into one file with the `rerun` CLI; return `out_path`.

    `compact` uses `rerun rrd optimize`, which merges the same way and also joins small chunks (files
    ~2.5x smaller here); `compact=False` uses plain `rerun rrd merge`. Files of a station that died early
    (no footer) still merge; unreadable ones make this raise.
    """
    paths = [Path(p) for p in paths]
    if not paths:
        raise ValueError("merge_recordings needs at least one .rrd file")
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"no such recording: {', '.join(missing)}")
    out_path = Path(out_path)
    if out_path.resolve() in {p.resolve() for p in paths}:
        raise ValueError(f"merge output {out_path} is also an input")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    command = "optimize" if compact else "merge"
    _run_cli(["rrd", command, *map(str, paths), "-o", str(out_path)], f"rerun rrd {command}")
    return out_path


def verify_recording(path: Path, *, check_footers: bool = True) -> None:
    """Raise RuntimeError (with the CLI's output) unless `rerun rrd verify` accepts the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such recording: {path}")
    flag = "true" if check_footers else "false"
    _run_cli(["rrd", "verify", "--check-footers", flag, str(path)], f"rerun rrd verify {path}")


@dataclass(frozen=True)
class RecordingSummary:
    """What an `.rrd` file holds: its recordings and the entity paths and timelines of the first one."""

    stores: tuple[tuple[str, str], ...]  # (application_id, recording_id) of every recording in the file
    entity_paths: frozenset[str]
    timelines: frozenset[str]


def describe_recording(path: Path) -> RecordingSummary:
    """Read an `.rrd` file with Rerun's chunk reader (for checks and reports)."""
    import rerun as rr

    reader = rr.chunk.RrdReader(Path(path))
    stores = tuple((s.application_id, s.recording_id) for s in reader.recordings())
    entities: set[str] = set()
    timelines: set[str] = set()
    if stores:
        for chunk in reader.stream():
            entities.add(chunk.entity_path)
            timelines.update(chunk.timeline_names)
    return RecordingSummary(stores, frozenset(entities), frozenset(timelines))


def _port_open(port: int, host: str = "127.0.0.1", timeout_s: float = 0.5) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _has_display() -> bool:
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


class _Column:
    """Buffered samples of one entity component: times (ns) and values.

    Times and numbers go straight into `array.array`s (as cheap to append to as a list): a flush then hands
    over raw memory, which the worker mode pickles as one copy instead of an object per sample (a slave
    batch of 200 ticks: 0.27-0.46 ms against ~1.0 ms from lists)."""

    __slots__ = ("t_ns", "values", "add")

    def __init__(self, kind: str) -> None:
        self.t_ns = array("q")
        self.values: Any
        if kind == _SCALAR:
            self.values = array("d")
            self.add = self.values.append
        elif kind == _POINT:  # flat x, y, z
            self.values = array("f")
            self.add = self.values.extend
        else:  # _STRIP: a list of (n, 3) float32 arrays
            self.values = []
            self.add = self.values.append


class _PathBuffer:
    """The last `max_points` points of a path as rows of one float32 array, appended in amortised O(1).

    Each point is converted once, when it arrives: converting the whole strip from Python tuples at every
    re-log took ~270 µs of a 2000-point strip's ~420 µs on the slave's loop thread."""

    __slots__ = ("max_points", "buf", "start", "end", "last")

    def __init__(self, max_points: int) -> None:
        import numpy as np

        self.max_points = max_points
        self.buf = np.empty((2 * max_points, 3), dtype=np.float32)
        self.start = self.end = 0  # the kept points are buf[start:end]
        self.last: tuple[float, float, float] | None = None

    def __len__(self) -> int:
        return self.end - self.start

    def append(self, p: tuple[float, float, float]) -> None:
        if self.end == len(self.buf):  # full: move the kept points to the front (they do not overlap)
            n = self.end - self.start
            self.buf[:n] = self.buf[self.start : self.end]
            self.start, self.end = 0, n
        self.buf[self.end] = p
        self.end += 1
        if self.end - self.start > self.max_points:
            self.start += 1
        self.last = p

    def points(self) -> Any:
        """(n, 3) float32, a copy (Rerun may hold on to what it is given)."""
        return self.buf[self.start : self.end].copy()


@dataclass(frozen=True)
class _SinkConfig:
    """Where one station's recording goes; what a back needs to open its stream (picklable for the worker)."""

    run_id: str
    station: str
    path: Path | None
    spawn_viewer: bool
    serve: bool
    viewer_port: int
    grpc_port: int
    web_port: int
    bind_ip: str


@dataclass
class _Batch:
    """What the front hands to the back at a flush: raw buffered samples and the direct logs since the last.

    Arrays of the standard library and numpy only, so the worker mode pickles it without Rerun or pyarrow."""

    t0_ns: int | None
    ops: list[tuple[Any, ...]]  # ("urdf", path, joint_names) | ("text", entity, text, level, t_ns, t0_ns)
    columns: list[tuple[str, str, Any, Any]]  # (entity, kind, times ns, values): see _Column
    joint_t_ns: Any  # array("q")
    joint_q: Any  # array("d"), the joint values of one sample after another


class RunLog:
    """One station's part of the run's Rerun recording (file and, optionally, a live viewer).

    With `path=None` and neither `spawn_viewer` nor `serve` the logger is disabled: every method does nothing.
    Time is shared state: call `set_time_ns` before logging a tick's samples (one logging thread at a time).
    Samples are buffered: call `close` (or use `with`) or the last flush period is lost.

    This class is the front: it buffers on the caller's thread and hands each flush as one `_Batch` to a
    back that owns the Rerun stream, in this process (`_Back`, the default) or, with `worker=True`, in a
    worker process (`_WorkerClient`), so that a control loop never pays for Rerun nor imports it; see the
    module doc. `dropped_batches` counts the flushes a stalled or dead worker made us drop.
    """

    def __init__(
        self,
        run_id: str,
        station: str,
        path: Path | None,
        *,
        spawn_viewer: bool = False,
        serve: bool = False,
        viewer_port: int = 9876,
        grpc_port: int = 9876,
        web_port: int = 9090,
        bind_ip: str = "0.0.0.0",
        flush_period_s: float = 0.2,
        flush_ticks: int = 200,
        path_max_points: int = 2000,
        path_every: int = 5,
        path_min_step_m: float = 1e-3,
        max_rate_hz: float = 100.0,
        worker: bool = False,
        worker_outbox_bytes: int = WORKER_OUTBOX_BYTES,
    ) -> None:
        if not run_id:
            raise ValueError("run_id must be a non-empty string")
        if not station:
            raise ValueError("station must be a non-empty string")
        if flush_period_s <= 0.0 or flush_ticks < 1:
            raise ValueError(f"bad flush_period_s={flush_period_s} or flush_ticks={flush_ticks}")
        if path_max_points < 2 or path_every < 1 or path_min_step_m < 0.0:
            raise ValueError("need path_max_points >= 2, path_every >= 1, path_min_step_m >= 0")
        if spawn_viewer and serve and viewer_port == grpc_port:
            raise ValueError(f"viewer_port and grpc_port are both {grpc_port}; give them different ports")
        if not max_rate_hz > 0.0:
            raise ValueError(f"max_rate_hz must be > 0, got {max_rate_hz}")
        if worker_outbox_bytes < 1:
            raise ValueError(f"worker_outbox_bytes must be >= 1, got {worker_outbox_bytes}")
        self.run_id = run_id
        self.station = station
        self._due_interval_ns = int(round(1e9 / max_rate_hz))
        self._due_anchor_ns: dict[str, int] = {}  # per key: the ideal time of the last logged tick
        self.path = Path(path) if path is not None else None
        self.enabled = self.path is not None or spawn_viewer or serve
        self.grpc_url: str | None = None  # where a viewer can connect when `serve` is on
        self._back: _Back | _WorkerClient | None = None
        self._worker: _WorkerClient | None = None  # kept after close for `dropped_batches`
        self._lock = threading.Lock()
        self._t_ns: int | None = None
        self._t0_ns: int | None = None
        self._columns: dict[tuple[str, str], _Column] = {}
        self._key_cache: dict[tuple[str, str, tuple[str, ...]], tuple[tuple[str, str], ...]] = {}
        self._ops: list[tuple[Any, ...]] = []  # direct logs (text, URDF) for the next batch, in call order
        self._pending = 0  # buffered samples and direct logs
        self._ticks = 0  # set_time_ns calls since the last send
        self._last_flush_ns: int | None = None
        self._flush_ticks = flush_ticks
        self._flush_period_ns: int | None = None  # set when a live sink is attached
        self._joint_names: tuple[str, ...] | None = None  # set by log_robot_urdf
        self._joint_t_ns = array("q")
        self._joint_q = array("d")
        self._paths: dict[str, _PathBuffer] = {}
        self._path_new: dict[str, int] = {}
        self._path_max_points = path_max_points
        self._path_every = path_every
        self._path_min_step_m = path_min_step_m
        if not self.enabled:
            return
        disable_analytics()  # before any stream is made, and inherited by the worker's environment
        cfg = _SinkConfig(
            run_id, station, self.path, spawn_viewer, serve, viewer_port, grpc_port, web_port, bind_ip
        )
        if worker and not _WORKER_SUPPORTED:
            log.info("RunLog %s: worker mode needs POSIX; Rerun runs in this process", station)
            worker = False
        back: _Back | _WorkerClient
        if worker:
            back = self._worker = _WorkerClient(cfg, worker_outbox_bytes)
        else:
            back = _Back(cfg)
        if not back.has_sinks:  # only a viewer was asked for and none came up: do not buffer for ever
            log.warning("RunLog %s: no file and no live viewer; logging disabled", station)
            try:
                back.close()
            except RuntimeError as exc:  # a worker that did not start: warned about already
                log.warning("%s", exc)
            self.enabled = False
            return
        self.grpc_url = back.grpc_url
        if back.live:  # someone watches live: keep latency low
            self._flush_period_ns = int(round(flush_period_s * 1e9))
        self._back = back

    @property
    def dropped_batches(self) -> int:
        """Batches dropped because the worker fell behind (full outbox) or died; 0 in-process."""
        return self._worker.dropped if self._worker is not None else 0

    def worker_peak_rss_mb(self) -> float | None:
        """The worker's peak resident memory so far (VmHWM, MB) while it runs; None without a running
        worker or off Linux."""
        return self._worker.peak_rss_mb() if self._worker is not None else None

    # --- time -------------------------------------------------------------------------------------------

    def set_time_ns(self, t_ns: int) -> None:
        """Stamp what follows with `t_ns` (shared clock, ns since epoch); send full buffers."""
        back = self._back
        if back is None:
            return
        t_ns = int(t_ns)
        self._t_ns = t_ns
        if self._last_flush_ns is None:
            self._last_flush_ns = t_ns
        if back.backlog:  # a batch bigger than the pipe: feed the rest as the worker reads, not 2 s later
            back.pump()
        if not self._pending:
            return
        self._ticks += 1
        period = self._flush_period_ns
        if (
            self._ticks >= self._flush_ticks
            or self._pending > MAX_PENDING
            or (period is not None and abs(t_ns - self._last_flush_ns) >= period)
        ):
            self._flush_buffers()  # hands data to the back; does not wait for the file

    def due(self, t_ns: int, key: str = "tick") -> bool:
        """Whether to log the tick at t_ns under `key`: at most max_rate_hz ticks a second are logged.

        A viewer gains nothing from 1 kHz samples, and logging them would cost a 1 kHz loop ~30 µs a tick
        and the recording ten times its size; metrics come from the signals, which keep every tick.

        The schedule is anchored on ideal times one interval apart, and a tick is due from half an
        interval before its slot: tick times that jitter by up to that much (a loaded machine's late
        wake-ups) neither skip nor double a slot, so at 100 Hz every tick is logged.
        """
        if self._back is None:
            return False
        interval = self._due_interval_ns
        anchor = self._due_anchor_ns.get(key)
        if anchor is None:
            self._due_anchor_ns[key] = t_ns
            return True
        slot = anchor + interval
        if t_ns < slot - interval // 2:
            return False
        self._due_anchor_ns[key] = slot if t_ns - slot < interval else t_ns  # far behind: start afresh
        return True

    def set_t0_ns(self, t0_ns: int) -> None:
        """Start the `task_time` timeline at `t0_ns`; samples buffered before keep only `time`."""
        if self._back is None:
            return
        self._flush_buffers()
        self._t0_ns = int(t0_ns)

    def _now(self) -> int:
        if self._t_ns is None:
            raise RuntimeError("RunLog: call set_time_ns before logging time series")
        return self._t_ns

    # --- buffered time series ---------------------------------------------------------------------------

    def _append(self, entity: str, kind: str, value: Any) -> None:
        self._append_all(((entity, kind),), (value,))

    def _append_all(self, keys: Sequence[tuple[str, str]], values: Sequence[Any]) -> None:
        """One sample for each (entity, kind) column, at the current time, under one lock."""
        t_ns = self._now()
        with self._lock:
            columns = self._columns
            for key, value in zip(keys, values, strict=True):
                col = columns.get(key)
                if col is None:
                    col = columns[key] = _Column(key[1])
                col.t_ns.append(t_ns)
                col.add(value)
            self._pending += len(keys)

    def _keys(self, kind: str, name: str, labels: Sequence[str]) -> tuple[tuple[str, str], ...]:
        """The column keys a `log_position` (kind _POINT) or `log_vector` (_SCALAR) call appends to,
        formatted once per name: due ticks log ~30 columns, and formatting them was much of that cost."""
        key = (kind, name, tuple(labels))
        keys = self._key_cache.get(key)
        if keys is None:
            if kind == _POINT:
                keys = ((f"world/{name}", _POINT),) + tuple(
                    (f"plots/position/{axis}/{name}", _SCALAR) for axis in labels
                )
            else:
                keys = tuple((f"{name}/{label}", _SCALAR) for label in labels)
            keys = self._key_cache[key] = keys
        return keys

    def log_scalar(self, entity: str, value: float) -> None:
        """One sample of a scalar time series, e.g. `weights/copilot_x`, `loop/slave/step_us`."""
        if self._back is None:
            return
        self._append(entity, _SCALAR, float(value))

    def log_vector(self, entity: str, values: Sequence[float], labels: Sequence[str]) -> None:
        """A vector as scalars `entity/<label>` (e.g. `force/measured/x`)."""
        if self._back is None:
            return
        if len(values) != len(labels):
            raise ValueError(f"log_vector {entity}: {len(values)} values for {len(labels)} labels")
        self._append_all(self._keys(_SCALAR, entity, labels), [float(v) for v in values])

    def log_position(self, name: str, xyz_m: Sequence[float]) -> None:
        """A 3-D point at `world/<name>` plus scalars `plots/position/{x,y,z}/<name>`."""
        if self._back is None:
            return
        x, y, z = _xyz(xyz_m, name)
        self._append_all(self._keys(_POINT, name, _AXES), ((x, y, z), x, y, z))

    def log_joint_positions(self, q_rad: Sequence[float]) -> None:
        """Joint values (rad; m if prismatic) in the order given to `log_robot_urdf`; moves the model."""
        if self._back is None:
            return
        if self._joint_names is None:
            raise RuntimeError("RunLog: call log_robot_urdf before log_joint_positions")
        if len(q_rad) != len(self._joint_names):
            raise ValueError(f"log_joint_positions: {len(q_rad)} values for joints {self._joint_names}")
        t_ns = self._now()
        with self._lock:
            self._joint_t_ns.append(t_ns)
            self._joint_q.extend([float(v) for v in q_rad])
            self._pending += 1

    def flush(self) -> None:
        """Send buffered samples and wait until the sinks (file, viewer) have them."""
        if self._back is None:
            return
        deadline = time.monotonic() + FLUSH_TIMEOUT_S
        self._flush_buffers(deadline=deadline)
        self._back.flush(deadline)

    def _flush_buffers(self, *, deadline: float | None = None) -> None:
        """Hand what is buffered to the back as one batch; with a `deadline` (flush, close: off the loop)
        wait until then for a lagging worker rather than drop."""
        with self._lock:
            columns, self._columns = self._columns, {}
            joint_t, joint_q = self._joint_t_ns, self._joint_q
            self._joint_t_ns, self._joint_q = array("q"), array("d")
            ops, self._ops = self._ops, []
            self._pending = 0
            self._ticks = 0
            self._last_flush_ns = self._t_ns
        if not columns and not joint_t and not ops:
            return
        cols = []
        times: list[Any] = []  # distinct time columns: a tick's columns share one
        for (entity, kind), col in columns.items():
            t_ns = next((t for t in times if t == col.t_ns), None)  # a memcmp
            if t_ns is None:
                t_ns = col.t_ns
                times.append(t_ns)
            # One array per distinct time column: the worker's pickle writes it once, not ~35 times.
            cols.append((entity, kind, t_ns, col.values))
        self._back.send(_Batch(self._t0_ns, ops, cols, joint_t, joint_q), deadline=deadline)

    # --- direct logs ------------------------------------------------------------------------------------

    def _queue(self, op: tuple[Any, ...]) -> None:
        with self._lock:
            self._ops.append(op)
            self._pending += 1

    def log_robot_urdf(self, urdf_path: Path, joint_names: Sequence[str]) -> None:
        """Log the robot model (static) at `world/robot`; `joint_names` fixes the order of joint values.

        The joints are checked here with the standard library's XML parser, so that bad names raise at
        the call in either mode; the back loads the model with Rerun's importer and `UrdfTree`."""
        if self._back is None:
            return
        urdf_path = Path(urdf_path).resolve()
        if not urdf_path.is_file():
            raise FileNotFoundError(f"no such URDF: {urdf_path}")
        types = _urdf_joint_types(urdf_path)
        for name in joint_names:
            if name not in types:
                raise ValueError(f"{urdf_path.name} has no joint {name!r}")
            if types[name] not in MOVABLE_JOINT_TYPES:
                raise ValueError(f"joint {name!r} of {urdf_path.name} is {types[name]}, not movable")
        self._flush_buffers()  # joint samples buffered for an earlier model
        self._queue(("urdf", urdf_path, tuple(joint_names)))
        self._joint_names = tuple(joint_names)

    def log_path_point(self, name: str, xyz_m: Sequence[float]) -> None:
        """Grow the line strip `world/<name>_path`: last `path_max_points` points, `path_min_step_m` apart.

        The whole strip is re-logged every `path_every` new points, so its cost follows distance moved.
        """
        if self._back is None:
            return
        p = _xyz(xyz_m, name)
        pts = self._paths.get(name)
        if pts is None:
            pts = self._paths[name] = _PathBuffer(self._path_max_points)
            self._path_new[name] = 0
        last = pts.last
        if last is not None:
            step_sq = (p[0] - last[0]) ** 2 + (p[1] - last[1]) ** 2 + (p[2] - last[2]) ** 2
            if step_sq < self._path_min_step_m**2:
                return
        pts.append(p)
        self._path_new[name] += 1
        if self._path_new[name] >= self._path_every or len(pts) == 2:
            self._path_new[name] = 0
            self._log_path(name)

    def _log_path(self, name: str) -> None:
        # Buffered like the time series and sent with them: an `rr.log` of the strip on its own cost the
        # slave's 1 kHz loop thread ~0.7 ms a call (mostly Rerun's fixed cost per call), ten times a second.
        pts = self._paths[name]
        if len(pts) < 2:
            return
        self._append(f"world/{name}_path", _STRIP, pts.points())

    def log_text(self, entity: str, text: str, level: str = "INFO") -> None:
        """A text log line at `entity` with a Rerun level (CRITICAL, ERROR, WARN, INFO, DEBUG, TRACE).

        Rare, so it is queued with the time it was logged at and goes out with the next batch."""
        if self._back is None:
            return
        level = "WARN" if level.upper() == "WARNING" else level.upper()
        if level not in TEXT_LEVELS:
            raise ValueError(f"log_text level {level!r} is not one of {TEXT_LEVELS}")
        self._queue(("text", entity, str(text), level, self._now(), self._t0_ns))

    # --- lifetime ---------------------------------------------------------------------------------------

    def close(self) -> None:
        """Send what is buffered, finish the file (footer) and drop the sinks; safe to call twice.

        In worker mode all of it takes at most WORKER_CLOSE_TIMEOUT_S, and it raises RuntimeError (after
        the rest is cleaned up) when the worker died or had to be killed: the file then lacks data and may
        lack its footer. Batches dropped while it lagged only make a warning."""
        back = self._back
        if back is None:
            return
        start = time.monotonic()
        if self._worker is not None:
            deadline = start + WORKER_CLOSE_TIMEOUT_S
            drain_by = deadline - WORKER_FINISH_S  # the rest is the worker's, to finish the file
        else:
            deadline = drain_by = start + FLUSH_TIMEOUT_S
        try:
            for name in self._paths:
                if self._path_new.get(name):
                    self._log_path(name)  # the last few points
            self._flush_buffers(deadline=drain_by)
        finally:
            self._back = None
            back.close(deadline, started=start)

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _urdf_joint_types(urdf_path: Path) -> dict[str, str]:
    """Joint name -> URDF joint type, read with xml.etree (no Rerun on the front's side)."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(urdf_path).getroot()
    except ET.ParseError as exc:
        raise ValueError(f"{urdf_path.name} is not valid XML: {exc}") from exc
    # Direct children only: a <transmission> names its joints with <joint name=...> too, without a type.
    return {j.get("name", ""): j.get("type", "") for j in root.findall("joint")}


class _Back:
    """Everything that touches Rerun: the stream and its sinks, batch building, URDF model, text logs.

    Runs in the station's process (default) or in the worker process (`_worker_main`); same code either way,
    so both modes write the same recording."""

    def __init__(self, cfg: _SinkConfig) -> None:
        disable_analytics()
        import numpy as np
        import pyarrow as pa
        import rerun as rr

        pa.array(np.zeros(1))  # pulls in pyarrow's lazy imports now, not at the first flush of a control loop
        self.station = cfg.station
        self.grpc_url: str | None = None
        self.backlog = False  # nothing waits to be sent: the stream takes each batch at once
        self._urdf_tree: Any = None  # rr.urdf.UrdfTree of the logged robot
        self._joint_names: tuple[str, ...] | None = None
        self._synced_ns: tuple[int | None, int | None] = (None, None)  # time last given to rec.set_time
        self._warned_joints = False
        self._styled: set[str] = set()  # entities whose static style was logged
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=cfg.run_id)
        rec.set_log_time_enabled(False)  # `time` already is the wall clock; saves 8 bytes a row
        sinks: list[Any] = []
        if cfg.path is not None:
            cfg.path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(cfg.path))
        if cfg.spawn_viewer:
            viewer = _spawn_viewer(rr, cfg.viewer_port)
            if viewer is not None:
                sinks.append(viewer)
        if cfg.serve:
            if _port_free(
                cfg.bind_ip, cfg.grpc_port
            ):  # a taken port fails later, inside Rerun's server thread
                sinks.append(rr.GrpcServerSink(bind_ip=cfg.bind_ip, port=cfg.grpc_port))
                self.grpc_url = f"rerun+http://127.0.0.1:{cfg.grpc_port}/proxy"
            else:
                log.warning(
                    "port %d taken: no Rerun gRPC server for %s (still saving)", cfg.grpc_port, cfg.station
                )
        self.has_sinks = bool(sinks)
        self.live = len(sinks) > 1 or cfg.path is None
        self._rec: Any = rec if sinks else None
        if not sinks:
            return
        rec.set_sinks(*sinks, default_blueprint=viewer_blueprint())
        if self.grpc_url is not None:
            try:
                rr.serve_web_viewer(web_port=cfg.web_port, open_browser=False, connect_to=self.grpc_url)
                log.info("Rerun web viewer on http://127.0.0.1:%d (gRPC %s)", cfg.web_port, self.grpc_url)
            except RuntimeError as exc:  # e.g. another station of this machine already serves it
                log.warning("Rerun web viewer not started on port %d: %s", cfg.web_port, exc)
        rec.send_recording_name(cfg.run_id)

    def pump(self) -> None:
        """Nothing is ever queued here (the worker client's counterpart feeds its pipe)."""

    def send(self, batch: _Batch, *, deadline: float | None = None) -> None:
        """Log the batch's direct logs in order, then its samples as one record batch per time column."""
        if self._rec is None:
            return
        for op in batch.ops:
            if op[0] == "urdf":
                self._log_urdf(op[1], op[2])
            else:
                self._log_text(*op[1:])
        if not batch.columns and not batch.joint_t_ns:
            return
        import numpy as np
        import pyarrow as pa

        groups: dict[tuple[int, ...], list[tuple[str, Any, pa.Array]]] = {}
        for entity, kind, t_ns, values in batch.columns:
            if entity not in self._styled:  # once per entity: its name and colour (static)
                self._styled.add(entity)
                style = entity_style(entity, kind)
                if style is not None:
                    self._rec.log(entity, style, static=True)
            groups.setdefault(tuple(t_ns), []).append((entity, *component_column(kind, values)))
        if batch.joint_t_ns:
            if self._urdf_tree is None:
                if not self._warned_joints:  # the front checked the joints; only a model Rerun refused
                    log.warning("Rerun %s: joint samples without a loaded URDF dropped", self.station)
                    self._warned_joints = True
            else:
                for entity, desc, arr in self._joint_columns(batch.joint_q):
                    groups.setdefault(tuple(batch.joint_t_ns), []).append((entity, desc, arr))
        for t_ns, cols in groups.items():
            self._rec.send_record_batch(_record_batch(np.asarray(t_ns, dtype=np.int64), batch.t0_ns, cols))

    def _joint_columns(self, joint_q: Any) -> list[tuple[str, Any, Any]]:
        """Per joint, Transform3D columns (translation, quaternion, frames) from Rerun's URDF model."""
        import numpy as np
        import pyarrow as pa
        import rerun as rr

        q = np.asarray(joint_q, dtype=np.float64).reshape(-1, len(self._joint_names or ()))
        offsets = pa.array(np.arange(len(q) + 1, dtype=np.int32))  # one joint value per row
        fields = {
            "translation": rr.Transform3D.descriptor_translation(),
            "quaternion": rr.Transform3D.descriptor_quaternion(),
            "parent_frame": rr.Transform3D.descriptor_parent_frame(),
            "child_frame": rr.Transform3D.descriptor_child_frame(),
        }
        out = []
        for j, joint in enumerate(self._joint_names or ()):
            names = pa.ListArray.from_arrays(offsets, pa.array([joint] * len(q)))
            values = pa.ListArray.from_arrays(offsets, pa.array(q[:, j]))
            rows = self._urdf_tree.compute_joint_transform_batches(names, values, clamp=False).values
            for field, desc in fields.items():
                out.append((f"{JOINT_TRANSFORMS_ENTITY}/{joint}", desc, _list_of_one(rows.field(field))))
        return out

    def _log_urdf(self, urdf_path: Path, joint_names: tuple[str, ...]) -> None:
        """The model through Rerun's URDF importer (static) and its `UrdfTree` for the joint transforms."""
        import rerun as rr

        try:
            tree = rr.urdf.UrdfTree.from_file_path(urdf_path)
            missing = [n for n in joint_names if tree.get_joint_by_name(n) is None]
            if missing:
                raise ValueError(f"Rerun's URDF model has no joints {missing}")
        except Exception as exc:  # the front parsed it already; never let the model stop the recording
            log.error("Rerun %s: URDF %s not loaded: %s", self.station, urdf_path, exc)
            self._urdf_tree = self._joint_names = None
            return
        self._rec.log_file_from_path(urdf_path, entity_path_prefix=ROBOT_ENTITY, static=True)
        # The importer places the links in frames named after them; the commands and the tool trail live in
        # the implicit frames of their entity paths (`tf#/world/...`). The robot's base is the world origin:
        # an identity edge joins the two trees, or a 3-D view shows either the robot or the points.
        root = (tree.frame_prefix or "") + tree.root_link().name
        edge = rr.Transform3D(parent_frame="tf#/world", child_frame=root)
        self._rec.log(WORLD_FRAME_ENTITY, edge, static=True)
        self._urdf_tree = tree
        self._joint_names = joint_names

    def _log_text(self, entity: str, text: str, level: str, t_ns: int, t0_ns: int | None) -> None:
        import numpy as np
        import rerun as rr

        if (t_ns, t0_ns) != self._synced_ns:  # the stream's own clock, for this rare direct `rr.log`
            self._rec.set_time(TIMELINE, timestamp=np.datetime64(t_ns, "ns"))
            if t0_ns is not None:
                self._rec.set_time(TASK_TIMELINE, duration=np.timedelta64(t_ns - t0_ns, "ns"))
            else:
                self._rec.disable_timeline(TASK_TIMELINE)
            self._synced_ns = (t_ns, t0_ns)
        self._rec.log(entity, rr.TextLog(text, level=level))

    def flush(self, deadline: float | None = None) -> None:
        """Wait until the sinks (file, viewer) have what was sent, at most until `deadline` (monotonic)."""
        if self._rec is None:
            return
        timeout_s = FLUSH_TIMEOUT_S if deadline is None else max(0.05, deadline - time.monotonic())
        try:
            self._rec.flush(timeout_sec=timeout_s)
        except RuntimeError as exc:  # a live sink (viewer gone, server down); the file sink is unaffected
            log.warning("Rerun flush of %s: %s", self.station, exc)

    def close(self, deadline: float | None = None, *, started: float | None = None) -> None:
        """Flush (until `deadline`), finish the file (footer) and drop the sinks; safe to call twice."""
        rec = self._rec
        if rec is None:
            return
        try:
            self.flush(deadline)
        finally:
            self._rec = None
            rec.disconnect()


def _spawn_viewer(rr: Any, port: int) -> Any:
    """Start (or reuse) a native viewer on `port`; a gRPC sink to it, or None with a warning."""
    if not _has_display():
        log.warning("no display ($DISPLAY/$WAYLAND_DISPLAY unset): Rerun viewer not spawned")
        return None
    cli = rerun_cli()
    # A worker ignores SIGINT/SIGTERM (the station ends it), and exec keeps ignored signals: give the
    # viewer the default handlers back, so Ctrl-C or kill still stop it.
    ignored = {
        sig: signal.signal(sig, signal.SIG_DFL)
        for sig in (signal.SIGINT, signal.SIGTERM)
        if signal.getsignal(sig) is signal.SIG_IGN
    }
    try:
        rr.spawn(port=port, connect=False, executable_path=cli[0] if len(cli) == 1 else None)
    except Exception as exc:  # the viewer is a convenience: never let it stop a run
        log.warning("could not spawn the Rerun viewer: %s", exc)
        return None
    finally:
        for sig in ignored:
            signal.signal(sig, signal.SIG_IGN)
    if not _port_open(port):
        log.warning("Rerun viewer did not come up on port %d; not streaming to it", port)
        return None
    return rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy")


def _record_batch(t_ns: Any, t0_ns: int | None, cols: list[tuple[str, Any, Any]]) -> Any:
    """An Arrow batch in Rerun's dataframe layout: index columns, then one column per entity component."""
    import pyarrow as pa

    fields = [pa.field(TIMELINE, pa.timestamp("ns"), metadata=_index_meta(TIMELINE))]
    arrays = [pa.array(t_ns, type=pa.timestamp("ns"))]
    if t0_ns is not None:
        fields.append(pa.field(TASK_TIMELINE, pa.duration("ns"), metadata=_index_meta(TASK_TIMELINE)))
        arrays.append(pa.array(t_ns - t0_ns, type=pa.duration("ns")))
    for entity, desc, arr in cols:
        meta = {
            "rerun:kind": "data",
            "rerun:entity_path": entity,
            "rerun:archetype": desc.archetype,
            "rerun:component": desc.component,
            "rerun:component_type": desc.component_type,
        }
        fields.append(pa.field(f"{entity}:{desc.component}", arr.type, metadata=meta))
        arrays.append(arr)
    return pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields))


# A message on the worker's pipe: this header (pickle length, number of out-of-band buffers), one u64 length
# per buffer, the pickle, then the buffers' bytes.
_HEADER = struct.Struct("<QI")
_BUFFER_LEN = struct.Struct("<Q")
# argv: data fd, reply fd, package root. SIGINT/SIGTERM are ignored before any import (the station decides
# when the worker ends: a Ctrl-C or SIGTERM sent to the whole group must not cut the file before its
# footer). The package root goes on sys.path only when the child does not find this very `common` as is:
# appended when it finds none (a root inside site-packages, a non-editable install, must not precede the
# standard library), first when it finds another copy (another checkout's editable install), whose
# protocol may differ. PYTHONPATH is left alone.
_WORKER_CODE = (
    "import signal\n"
    "signal.signal(signal.SIGINT, signal.SIG_IGN); signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
    "import importlib.util, os, sys\n"
    "spec, root = importlib.util.find_spec('common'), sys.argv[3]\n"
    "here = [os.path.realpath(p) for p in (spec.submodule_search_locations or [])] if spec else []\n"
    "if os.path.join(root, 'common') not in here:\n"
    "    sys.path.insert(len(sys.path) if spec is None else 0, root)\n"
    "from common.rerun_log import _worker_main\n"
    "sys.exit(_worker_main(int(sys.argv[1]), int(sys.argv[2])))"
)
_PACKAGE_ROOT = Path(__file__).resolve().parents[1]  # the folder holding this `common` package


def _wait_fd(fd: int, events: int, timeout_s: float) -> bool:
    """Whether `fd` is ready for `events` (selectors.EVENT_READ/WRITE) within `timeout_s`; a selector, not
    select.select, so that fds above FD_SETSIZE (1024) work."""
    with selectors.DefaultSelector() as sel:
        sel.register(fd, events)
        return bool(sel.select(max(0.0, timeout_s)))


class _WorkerClient:
    """The station's side of the worker mode: each batch goes pickled down a non-blocking pipe to a worker
    process that runs a `_Back`. Never blocks the caller: bytes the pipe does not take wait in a bounded
    outbox for the next call, and whole messages beyond the bound are dropped and counted."""

    def __init__(self, cfg: _SinkConfig, outbox_max_bytes: int) -> None:
        self.station = cfg.station
        self.path = cfg.path
        self.dropped = 0  # messages (batches) dropped: outbox full or worker gone
        self.backlog = False  # bytes wait in the outbox
        self._outbox: deque[tuple[memoryview, bool]] = deque()  # (bytes, ends a batch's message)
        self._outbox_bytes = 0
        self._outbox_max = outbox_max_bytes
        self._dead = False
        self._warned_full = False
        self._closed = False
        self._reply_buf = b""
        self._seq = 0  # numbers the requests, so that a late answer to an earlier one is not taken for ours
        self.has_sinks: bool
        self.live: bool
        self.grpc_url: str | None
        data_r, data_w = os.pipe()
        reply_r, reply_w = os.pipe()
        if WORKER_PIPE_BYTES is not None:
            _set_pipe_size(data_w, WORKER_PIPE_BYTES)
        # subprocess is fork+exec at once, safe beside Zenoh's threads (a plain fork is not). It runs here,
        # before the control loop starts; the loop thread's SCHED_FIFO carries RESET_ON_FORK anyway, and
        # the worker drops a real-time policy it would still inherit. stdin is /dev/null and the pipes are
        # passed as extra fds, which the worker makes non-inheritable at once: a viewer it spawns must not
        # hold them (the reply pipe would never see EOF, the data pipe never EPIPE).
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _WORKER_CODE, str(data_r), str(reply_w), str(_PACKAGE_ROOT)],
                stdin=subprocess.DEVNULL,
                pass_fds=(data_r, reply_w),
            )
        finally:
            os.close(data_r)
            os.close(reply_w)
        self._fd = data_w
        self._reply = reply_r
        self._enqueue((cfg, logging.getLogger().getEffectiveLevel(), WORKER_NICE), force=True, batch=False)
        os.set_blocking(data_w, False)
        deadline = time.monotonic() + WORKER_START_TIMEOUT_S
        if cfg.path is not None and not (cfg.spawn_viewer or cfg.serve):
            # A file is all there is to it: no need to wait for the worker's ~0.5-2 s import of Rerun, which
            # then overlaps the station's own start (a worker that fails shows at the first send).
            self._drain(deadline)
            self.has_sinks, self.live, self.grpc_url = True, False, None
            log.info("Rerun worker of %s: pid %d", cfg.station, self._proc.pid)
            return
        ready = self._wait_reply(deadline) if self._drain(deadline) else None
        if ready is None:  # degrade as in file-only mode: no recording, the station goes on
            if self._proc.poll() is None:
                self._kill()
            self._lost("it did not start")
            self.has_sinks, self.live, self.grpc_url = cfg.path is not None, False, None
            return
        self.has_sinks, self.live, self.grpc_url = ready["has_sinks"], ready["live"], ready["grpc_url"]
        log.info("Rerun worker of %s: pid %d", cfg.station, self._proc.pid)

    @property
    def pid(self) -> int:
        return self._proc.pid

    def peak_rss_mb(self) -> float | None:
        """VmHWM of the running worker in MB; None once it exited (poll reaps it: its pid may be reused)."""
        if self._proc.poll() is not None:
            return None
        try:
            status = Path(f"/proc/{self._proc.pid}/status").read_text()
        except OSError:  # not Linux
            return None
        for line in status.splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
        return None

    def send(self, batch: _Batch, *, deadline: float | None = None) -> None:
        """Queue one batch for the worker and write what the pipe takes now; with a `deadline`, first wait
        (until then) for the outbox to empty rather than drop the batch."""
        if deadline is not None:
            self._drain(deadline)
        if self._dead:
            self.dropped += 1
            return
        if batch.ops and (batch.columns or batch.joint_t_ns):
            # The URDF and text logs are tiny and rare, and losing the URDF loses the robot for the whole
            # run: they go as a message of their own that the outbox bound never drops.
            self._enqueue(_Batch(batch.t0_ns, batch.ops, [], array("q"), array("d")), force=True)
            batch = _Batch(batch.t0_ns, [], batch.columns, batch.joint_t_ns, batch.joint_q)
        self._enqueue(batch, force=deadline is not None or not (batch.columns or batch.joint_t_ns))
        self.pump()

    def _enqueue(self, obj: object, *, force: bool = False, batch: bool = True) -> None:
        """Frame one message into the outbox, or drop it (counted) when the outbox is over its bound;
        `force` skips the bound, `batch=False` marks a command (not counted when lost)."""
        # Protocol 5 hands the path strips' arrays over as out-of-band buffers, written to the pipe from
        # where they lie: a copy into the pickle took ~0.4 ms of the slave's ~0.7 ms per flush.
        buffers: list[pickle.PickleBuffer] = []
        data = pickle.dumps(obj, protocol=5, buffer_callback=buffers.append)
        views = [memoryview(data)] + [b.raw() for b in buffers]
        head = _HEADER.pack(len(data), len(buffers)) + b"".join(_BUFFER_LEN.pack(v.nbytes) for v in views[1:])
        size = len(head) + sum(v.nbytes for v in views)
        if not force and self._outbox_bytes + size > self._outbox_max:
            self.dropped += 1
            if not self._warned_full:
                log.warning(
                    "Rerun worker of %s is %.1f MB behind: dropping batches (see RunLog.dropped_batches)",
                    self.station,
                    self._outbox_bytes / 1e6,
                )
                self._warned_full = True
            return
        self._outbox.append((memoryview(head), False))
        self._outbox.extend((v, False) for v in views)
        self._outbox[-1] = (views[-1], batch)
        self._outbox_bytes += size

    def pump(self) -> None:
        """Write queued bytes until the pipe is full (never waits)."""
        out = self._outbox
        while out:
            view, last = out[0]
            try:
                n = os.write(self._fd, view)
            except BlockingIOError:
                break
            except OSError as exc:  # EPIPE: the worker is gone (Python ignores SIGPIPE, so this raises)
                self._lost(exc)
                return
            self._outbox_bytes -= n
            if n < len(view):
                out[0] = (view[n:], last)
                break
            out.popleft()
        self.backlog = bool(out)

    def _lost(self, why: object) -> None:
        """The worker died: warn once, forget the outbox (counted as dropped), send nothing more."""
        if self._dead:
            return
        self._dead = True
        self._drop_outbox()
        log.warning(
            "Rerun worker of %s is gone (%s, exit %s): recording stopped, the station goes on",
            self.station,
            why,
            self._proc.poll(),
        )

    def _drop_outbox(self) -> None:
        self.dropped += sum(last for _, last in self._outbox)
        self._outbox.clear()
        self._outbox_bytes = 0
        self.backlog = False

    def _drain(self, deadline: float) -> bool:
        """Block until the outbox is written (close, flush, start only); False at the deadline or death."""
        while True:
            self.pump()
            if self._dead:
                return False
            if not self._outbox:
                return True
            left = deadline - time.monotonic()
            if left <= 0.0:
                return False
            _wait_fd(self._fd, selectors.EVENT_WRITE, left)

    def _wait_reply(self, deadline: float) -> dict[str, Any] | None:
        """The worker's next reply line (JSON), or None at the deadline or when it exited."""
        while b"\n" not in self._reply_buf:
            left = deadline - time.monotonic()
            if left <= 0.0 or not _wait_fd(self._reply, selectors.EVENT_READ, left):
                return None
            chunk = os.read(self._reply, 4096)
            if not chunk:
                return None
            self._reply_buf += chunk
        line, self._reply_buf = self._reply_buf.split(b"\n", 1)
        return json.loads(line)

    def flush(self, deadline: float | None = None) -> None:
        """Wait (until `deadline`) until the worker has sent everything to its sinks (file, viewer)."""
        if self._dead:
            return
        deadline = time.monotonic() + FLUSH_TIMEOUT_S if deadline is None else deadline
        self._seq += 1
        self._enqueue(("flush", self._seq), force=True, batch=False)
        if self._drain(deadline):
            while True:  # skips the start-up reply and answers to earlier requests that timed out
                reply = self._wait_reply(deadline)
                if reply is None:
                    break
                if reply.get("done") == "flush" and reply.get("seq") == self._seq:
                    return
        if not self._dead:
            log.warning("Rerun worker of %s did not confirm a flush in time", self.station)

    def _kill(self) -> None:
        if self._proc.poll() is None:
            self._proc.kill()
        self._proc.wait()

    def close(self, deadline: float | None = None, *, started: float | None = None) -> None:
        """Send the rest, end the worker's input, wait for it to finish the file, all until `deadline`
        (default WORKER_CLOSE_TIMEOUT_S from now; `started`: when the caller's close began, for the
        message); RuntimeError if it died or had to be killed."""
        if self._closed:
            return
        self._closed = True
        start = time.monotonic() if started is None else started
        deadline = start + WORKER_CLOSE_TIMEOUT_S if deadline is None else deadline
        killed_after: float | None = None
        try:
            # The end of the input (EOF) is the worker's signal to finish the file; it needs the last
            # WORKER_FINISH_S for that (more with a live sink), so the outbox gets only what is left before.
            drained = self._drain(deadline - (WORKER_FINISH_LIVE_S if self.live else WORKER_FINISH_S))
        finally:
            if self._outbox:
                log.warning(
                    "Rerun worker of %s: out of time, the rest of the outbox is dropped", self.station
                )
            self._drop_outbox()
            os.close(self._fd)
            try:
                self._proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self._kill()
                killed_after = time.monotonic() - start
            os.close(self._reply)
        rc = self._proc.returncode
        what = f"{self.path} is incomplete" if self.path is not None else "the live view lacks the rest"
        lost = f"{self.dropped} batches dropped, and the worker may not have written the last ones sent"
        if killed_after is not None:
            raise RuntimeError(
                f"the Rerun worker of {self.station} did not finish and was killed after {killed_after:.1f} s"
                f" of closing; {lost}; {what}"
            )
        if self._dead or rc != 0:
            raise RuntimeError(f"the Rerun worker of {self.station} died (exit {rc}); {lost}; {what}")
        if not drained or self.dropped:
            where = self.path if self.path is not None else "the live view"
            log.warning(
                "Rerun worker of %s: %d batches dropped; %s lacks them", self.station, self.dropped, where
            )


def _set_pipe_size(fd: int, size: int) -> None:
    """Resize a pipe (Linux F_SETPIPE_SZ); keeps the old size where that is refused or unsupported."""
    import fcntl  # POSIX, as the worker mode is

    op = getattr(fcntl, "F_SETPIPE_SZ", None)  # Linux only
    if op is None:
        return
    try:
        fcntl.fcntl(fd, op, size)
    except OSError as exc:  # above /proc/sys/fs/pipe-max-size or the user's pipe quota
        log.debug("pipe size not changed: %s", exc)


def _read_message(stream: Any) -> Any:
    """One message framed by `_WorkerClient._enqueue` from a binary stream; None at end of file."""
    head = stream.read(_HEADER.size)
    if len(head) < _HEADER.size:
        return None
    n, n_buffers = _HEADER.unpack(head)
    sizes = stream.read(_BUFFER_LEN.size * n_buffers)
    parts = (
        [n, *(s for (s,) in _BUFFER_LEN.iter_unpack(sizes))]
        if len(sizes) == _BUFFER_LEN.size * n_buffers
        else []
    )
    chunks = [stream.read(size) for size in parts]
    if not parts or any(len(c) < size for c, size in zip(chunks, parts, strict=True)):
        return None
    return pickle.loads(chunks[0], buffers=chunks[1:])


def _leave_realtime() -> str | None:
    """Drop an inherited real-time policy (FIFO, RR, DEADLINE): the worker must never preempt a real-time
    loop. BATCH and IDLE stay: they already yield, and leaving IDLE needs CAP_SYS_NICE. An error message,
    or None."""
    if not hasattr(os, "sched_getscheduler"):
        return None
    realtime = {os.SCHED_FIFO, os.SCHED_RR, getattr(os, "SCHED_DEADLINE", os.SCHED_FIFO)}
    try:
        policy = os.sched_getscheduler(0)
        if policy in realtime:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError as exc:
        return f"could not leave the real-time scheduling policy it inherited: {exc}"
    return None


def _worker_main(data_fd: int, reply_fd: int) -> int:
    """The worker process: run the messages read from `data_fd` on a `_Back`; exit at end of file."""
    os.set_inheritable(data_fd, False)  # first: a viewer spawned later must not hold our pipes
    os.set_inheritable(reply_fd, False)
    sched_error = _leave_realtime()
    stdin = os.fdopen(data_fd, "rb")
    first = _read_message(stdin)
    if first is None:
        return 1
    cfg, level, nice = first
    if nice:
        os.nice(nice)  # background work: the station's loop goes first (see WORKER_NICE)
    logging.basicConfig(
        level=level,
        format=f"%(asctime)s [{cfg.station} rerun worker] %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if sched_error:
        log.warning("Rerun worker of %s %s", cfg.station, sched_error)

    def answer(**fields: Any) -> None:
        # Raw writes on the fd, not a file object: one left with unflushed bytes after a broken pipe
        # prints "Exception ignored" at exit.
        try:
            os.write(reply_fd, (json.dumps(fields) + "\n").encode())
        except OSError:  # the station stopped listening; the file is what matters
            pass

    back = _Back(cfg)
    answer(has_sinks=back.has_sinks, live=back.live, grpc_url=back.grpc_url)
    try:
        while True:
            msg = _read_message(stdin)
            if msg is None:  # end of file: the station closes us or is gone; finish the file
                break
            if isinstance(msg, tuple) and msg[0] == "flush":
                back.flush()
                answer(done="flush", seq=msg[1])
                continue
            try:
                back.send(msg)
            except Exception:  # one bad batch must not lose the rest of the recording
                log.exception("Rerun %s: a batch was not logged", cfg.station)
    finally:
        signal.alarm(WORKER_WATCHDOG_S)  # SIGALRM ends a finish that hangs, with nobody left to kill us
        back.close(time.monotonic() + WORKER_FINAL_FLUSH_S)
        os.close(reply_fd)
    return 0


def _xyz(xyz_m: Sequence[float], name: str) -> tuple[float, float, float]:
    if len(xyz_m) != 3:
        raise ValueError(f"{name}: expected 3 coordinates, got {len(xyz_m)}")
    return float(xyz_m[0]), float(xyz_m[1]), float(xyz_m[2])


def component_column(kind: str, values: Any) -> tuple[Any, Any]:
    """(descriptor, Arrow array) of one column kind, one row per sample, with exactly the Arrow types the
    SDK's own `rr.send_columns` writes (`Archetype.columns(...).partition(...)`): the viewer matches
    components by physical type, and a nullable or float64 coordinate is not a Position3D to it."""
    import numpy as np
    import pyarrow as pa
    import rerun as rr

    vec3 = pa.list_(pa.field("item", pa.float32(), nullable=False), 3)
    if kind == _SCALAR:
        return rr.Scalars.descriptor_scalars(), _list_of_one(pa.array(np.asarray(values, dtype=np.float64)))
    if kind == _POINT:
        flat = pa.array(np.asarray(values, dtype=np.float32).ravel())
        points = pa.FixedSizeListArray.from_arrays(flat, type=vec3)
        return rr.Points3D.descriptor_positions(), _list_of_one(points)
    if kind == _STRIP:  # one (n, 3) array per row
        sizes = np.fromiter((len(v) for v in values), dtype=np.int32, count=len(values))
        flat = pa.array(np.concatenate(values).astype(np.float32).ravel())
        offsets = pa.array(np.concatenate(([0], np.cumsum(sizes))).astype(np.int32))
        strip = pa.list_(pa.field("item", vec3, nullable=False))
        points = pa.FixedSizeListArray.from_arrays(flat, type=vec3)
        strips = pa.ListArray.from_arrays(offsets, points, type=strip)
        return rr.LineStrips3D.descriptor_strips(), _list_of_one(strips)
    raise ValueError(f"unknown column kind {kind!r}")


HIDDEN_SERIES = ("copilot_filtered", *(f"copilot_{k}" for k in range(1, 9)))
"""Positions the blueprint leaves out of the 3-D view and the position plots: the co-pilot's own X_cpf, nearly
the slave's `copilot` (the LAN link has no delay), and its operators' raw commands (the figures show the
masters' and the filtered co-pilot command). They stay in the recording."""


def viewer_blueprint() -> Any:
    """The viewer's layout, sent with every recording and live stream: the 3-D scene large (robot, tool
    trail, target path, each command a labelled point), and beside it per axis one plot overlaying X_ref,
    each master, X_mc, X_d, X_mf, X_cpf, X_sc and the tool (the paper's Figs. 4-6), then the co-pilot
    weight W_m and the authority, the forces, and the measured delays and loop times."""
    import rerun.blueprint as rrb

    from common.scenario import DEFAULT_TASK_CENTER_M

    def series(name: str, origin: str, **kw: Any) -> Any:
        return rrb.TimeSeriesView(name=name, origin=origin, plot_legend=rrb.PlotLegend(visible=True), **kw)

    shown = ["+ $origin/**", *(f"- $origin/{name}" for name in HIDDEN_SERIES)]
    c = DEFAULT_TASK_CENTER_M  # the shipped scenarios' task: seen from the front right, above the surface
    eye = rrb.EyeControls3D(
        position=(c[0] + 0.38, c[1] - 0.46, c[2] + 0.30),
        look_target=(c[0], c[1], c[2] + 0.05),
        eye_up=(0, 0, 1),
    )
    axes = ("x", "y", "z")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="robot and commands", origin="world", contents=shown, eye_controls=eye),
            rrb.Vertical(
                rrb.Tabs(*(series(f"position {a} (m)", f"plots/position/{a}", contents=shown) for a in axes)),
                rrb.Horizontal(
                    series("co-pilot weight W_m", "weights/copilot"),
                    series("authority", "authority"),
                ),
                rrb.Tabs(
                    *(
                        series(
                            f"force {a} (N)",
                            "force",
                            contents=[f"force/{kind}/{a}" for kind in ("measured", "received", "rendered")],
                        )
                        for a in axes
                    )
                ),
                rrb.Tabs(series("measured delays (s)", "delay"), series("loop step (µs)", "loop")),
                row_shares=[3.4, 1.3, 1.5, 1.1],
            ),
            column_shares=[1.0, 1.15],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TASK_TIMELINE, state="collapsed"),
    )


def entity_style(entity: str, kind: str) -> Any | None:
    """The static components that name and colour one entity as common.viz_style does (None: none)."""
    import rerun as rr

    from common.viz_style import SCALAR_STYLES, command_style

    if kind == _POINT and entity.startswith("world/"):
        st = command_style(entity.removeprefix("world/"))
        return rr.Points3D.from_fields(labels=[st.label], colors=[st.rgb], radii=[0.006], show_labels=True)
    if kind == _STRIP and entity.startswith("world/") and entity.endswith("_path"):
        st = command_style(entity.removeprefix("world/").removesuffix("_path"))
        return rr.LineStrips3D.from_fields(colors=[st.rgb], radii=[0.0015])
    if kind == _SCALAR and entity.startswith("plots/position/"):
        name = entity.rsplit("/", 1)[1]
        st = command_style(name)
        return rr.SeriesLines(colors=[st.rgb], names=[st.label], widths=[2.0 if name == "final" else 1.2])
    st = SCALAR_STYLES.get(entity)
    if st is not None:
        return rr.SeriesLines(colors=[st.rgb], names=[st.label])
    return None


def _index_meta(timeline: str) -> dict[str, str]:
    return {"rerun:kind": "index", "rerun:index_name": timeline}


def _list_of_one(values: Any) -> Any:
    """Wrap each element as a one-instance list: Rerun's per-row component batches."""
    import numpy as np
    import pyarrow as pa

    return pa.ListArray.from_arrays(pa.array(np.arange(len(values) + 1, dtype=np.int32)), values)
