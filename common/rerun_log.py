"""Rerun recording of one teleoperation run, shared by all stations.

Every station process opens a `RunLog` with the same application id (`"teleop"`) and recording id (the run id)
and saves to its own file `<run_dir>/rerun/<station>.rrd`; after the run `merge_recordings` joins them into
`<run_dir>/recording.rrd`, one recording the viewer shows as a whole, and `verify_recording` checks a file
with `rerun rrd verify`. Rerun is imported only inside this module's functions, so importing it is cheap and a
disabled `RunLog` (no file, no viewer) never loads the SDK.

Timelines: `time` is a timestamp on the shared clock (`time.time_ns()`, ns since the Unix epoch) and
`task_time` a duration since the task start `t0` once `set_t0_ns` was called.

Cost: `rr.log` takes ~30 µs per call in rerun-sdk 0.41, too slow for ~25 signals per tick of a 1 kHz loop.
Scalars, points and joint transforms are therefore kept in plain Python lists and sent as one Arrow record
batch per group of entities (`RecordingStream.send_record_batch`) every `flush_ticks` calls of `set_time_ns`,
or sooner when a live viewer is attached and the shared clock has moved on by `flush_period_s` (and on
`flush`/`close`). Every send makes one chunk per entity in the file, and small chunks cost ~1 kB each, so
file-only logging waits for full batches. Path line strips are buffered the same way; text logs are rare
and go through `rr.log`.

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
import logging
import os
import re
import socket
import subprocess
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

APPLICATION_ID = "teleop"
ROBOT_ENTITY = "world/robot"
JOINT_TRANSFORMS_ENTITY = "world/robot/joint_transforms"  # + "/<joint name>", one Transform3D each
TIMELINE = "time"
TASK_TIMELINE = "task_time"
TEXT_LEVELS = ("CRITICAL", "ERROR", "WARN", "INFO", "DEBUG", "TRACE")
MOVABLE_JOINT_TYPES = ("revolute", "continuous", "prismatic")
CLI_TIMEOUT_S = 300.0
FLUSH_TIMEOUT_S = 30.0
MAX_PENDING = 100_000  # buffered samples that force a send even before the flush period is up
_ANSI = re.compile(r"\x1b\[[0-9;]*m")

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
    """Buffered samples of one entity component: times (ns) and values."""

    __slots__ = ("kind", "t_ns", "values")

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.t_ns: list[int] = []
        self.values: list[Any] = []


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


class RunLog:
    """One station's part of the run's Rerun recording (file and, optionally, a live viewer).

    With `path=None` and neither `spawn_viewer` nor `serve` the logger is disabled: every method does nothing.
    Time is shared state: call `set_time_ns` before logging a tick's samples (one logging thread at a time).
    Samples are buffered: call `close` (or use `with`) or the last flush period is lost.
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
        self.run_id = run_id
        self.station = station
        self._due_interval_ns = int(round(1e9 / max_rate_hz))
        self._due_anchor_ns: dict[str, int] = {}  # per key: the ideal time of the last logged tick
        self.path = Path(path) if path is not None else None
        self.enabled = self.path is not None or spawn_viewer or serve
        self.grpc_url: str | None = None  # where a viewer can connect when `serve` is on
        self._rec: Any = None
        self._lock = threading.Lock()
        self._t_ns: int | None = None
        self._t0_ns: int | None = None
        self._synced_ns: tuple[int | None, int | None] = (None, None)  # time last given to rec.set_time
        self._columns: dict[tuple[str, str], _Column] = {}
        self._key_cache: dict[tuple[str, str, tuple[str, ...]], tuple[tuple[str, str], ...]] = {}
        self._pending = 0  # buffered samples
        self._ticks = 0  # set_time_ns calls since the last send
        self._last_flush_ns: int | None = None
        self._flush_ticks = flush_ticks
        self._flush_period_ns: int | None = None  # set when a live sink is attached
        period_ns = int(round(flush_period_s * 1e9))
        self._urdf_tree: Any = None  # rr.urdf.UrdfTree of the logged robot
        self._joints: Any = None  # list of rr.urdf.UrdfJoint in the order of `joint_names`
        self._joint_names: tuple[str, ...] = ()
        self._joint_t_ns: list[int] = []
        self._joint_q: list[list[float]] = []
        self._paths: dict[str, _PathBuffer] = {}
        self._path_new: dict[str, int] = {}
        self._path_max_points = path_max_points
        self._path_every = path_every
        self._path_min_step_m = path_min_step_m
        if not self.enabled:
            return
        disable_analytics()
        import numpy as np
        import pyarrow as pa
        import rerun as rr

        pa.array(np.zeros(1))  # pulls in pyarrow's lazy imports now, not at the first flush of a control loop

        rec = rr.RecordingStream(APPLICATION_ID, recording_id=run_id)
        rec.set_log_time_enabled(False)  # `time` already is the wall clock; saves 8 bytes a row
        sinks: list[Any] = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(self.path))
        if spawn_viewer:
            viewer = self._spawn_viewer(rr, viewer_port)
            if viewer is not None:
                sinks.append(viewer)
        if serve:
            if _port_free(bind_ip, grpc_port):  # a taken port fails later, inside Rerun's server thread
                sinks.append(rr.GrpcServerSink(bind_ip=bind_ip, port=grpc_port))
                self.grpc_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
            else:
                log.warning("port %d taken: no Rerun gRPC server for %s (still saving)", grpc_port, station)
        if not sinks:  # only a viewer was asked for and none came up: do not buffer in memory forever
            log.warning("RunLog %s: no file and no live viewer; logging disabled", station)
            self.enabled = False
            return
        rec.set_sinks(*sinks)
        if len(sinks) > 1 or self.path is None:  # someone watches live: keep latency low
            self._flush_period_ns = period_ns
        if self.grpc_url is not None:
            try:
                rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=self.grpc_url)
                log.info("Rerun web viewer on http://127.0.0.1:%d (gRPC %s)", web_port, self.grpc_url)
            except RuntimeError as exc:  # e.g. another station of this machine already serves it
                log.warning("Rerun web viewer not started on port %d: %s", web_port, exc)
        rec.send_recording_name(run_id)
        self._rec = rec

    def _spawn_viewer(self, rr: Any, port: int) -> Any:
        """Start (or reuse) a native viewer on `port`; a gRPC sink to it, or None with a warning."""
        if not _has_display():
            log.warning("no display ($DISPLAY/$WAYLAND_DISPLAY unset): Rerun viewer not spawned")
            return None
        cli = rerun_cli()
        try:
            rr.spawn(port=port, connect=False, executable_path=cli[0] if len(cli) == 1 else None)
        except Exception as exc:  # the viewer is a convenience: never let it stop a run
            log.warning("could not spawn the Rerun viewer: %s", exc)
            return None
        if not _port_open(port):
            log.warning("Rerun viewer did not come up on port %d; not streaming to it", port)
            return None
        return rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy")

    # --- time -------------------------------------------------------------------------------------------

    def set_time_ns(self, t_ns: int) -> None:
        """Stamp what follows with `t_ns` (shared clock, ns since epoch); send full buffers."""
        if self._rec is None:
            return
        t_ns = int(t_ns)
        self._t_ns = t_ns
        if self._last_flush_ns is None:
            self._last_flush_ns = t_ns
        if not self._pending:
            return
        self._ticks += 1
        period = self._flush_period_ns
        if (
            self._ticks >= self._flush_ticks
            or self._pending > MAX_PENDING
            or (period is not None and abs(t_ns - self._last_flush_ns) >= period)
        ):
            self._flush_buffers()  # hands data to Rerun; does not wait for the file

    def due(self, t_ns: int, key: str = "tick") -> bool:
        """Whether to log the tick at t_ns under `key`: at most max_rate_hz ticks a second are logged.

        A viewer gains nothing from 1 kHz samples, and logging them would cost a 1 kHz loop ~30 µs a tick
        and the recording ten times its size; metrics come from the signals, which keep every tick.

        The schedule is anchored on ideal times one interval apart, and a tick is due from half an
        interval before its slot: tick times that jitter by up to that much (a loaded machine's late
        wake-ups) neither skip nor double a slot, so at 100 Hz every tick is logged.
        """
        if self._rec is None:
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
        if self._rec is None:
            return
        self._flush_buffers()
        self._t0_ns = int(t0_ns)

    def _now(self) -> int:
        if self._t_ns is None:
            raise RuntimeError("RunLog: call set_time_ns before logging time series")
        return self._t_ns

    def _sync_time(self) -> None:
        """Give the current time to the stream's own clock, for the few direct `rr.log` calls."""
        import numpy as np

        now = (self._now(), self._t0_ns)
        if now == self._synced_ns:
            return
        self._rec.set_time(TIMELINE, timestamp=np.datetime64(now[0], "ns"))
        if now[1] is not None:
            self._rec.set_time(TASK_TIMELINE, duration=np.timedelta64(now[0] - now[1], "ns"))
        else:
            self._rec.disable_timeline(TASK_TIMELINE)
        self._synced_ns = now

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
                col.values.append(value)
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
        if self._rec is None:
            return
        self._append(entity, _SCALAR, float(value))

    def log_vector(self, entity: str, values: Sequence[float], labels: Sequence[str]) -> None:
        """A vector as scalars `entity/<label>` (e.g. `force/measured/x`)."""
        if self._rec is None:
            return
        if len(values) != len(labels):
            raise ValueError(f"log_vector {entity}: {len(values)} values for {len(labels)} labels")
        self._append_all(self._keys(_SCALAR, entity, labels), [float(v) for v in values])

    def log_position(self, name: str, xyz_m: Sequence[float]) -> None:
        """A 3-D point at `world/<name>` plus scalars `plots/position/{x,y,z}/<name>`."""
        if self._rec is None:
            return
        x, y, z = _xyz(xyz_m, name)
        self._append_all(self._keys(_POINT, name, _AXES), ((x, y, z), x, y, z))

    def log_joint_positions(self, q_rad: Sequence[float]) -> None:
        """Joint values (rad; m if prismatic) in the order given to `log_robot_urdf`; moves the model."""
        if self._rec is None:
            return
        if self._joints is None:
            raise RuntimeError("RunLog: call log_robot_urdf before log_joint_positions")
        if len(q_rad) != len(self._joints):
            raise ValueError(f"log_joint_positions: {len(q_rad)} values for joints {self._joint_names}")
        t_ns = self._now()
        with self._lock:
            self._joint_t_ns.append(t_ns)
            self._joint_q.append([float(v) for v in q_rad])
            self._pending += 1

    def flush(self) -> None:
        """Send buffered samples and wait until the sinks (file, viewer) have them."""
        if self._rec is None:
            return
        self._flush_buffers()
        try:
            self._rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as exc:  # a live sink (viewer gone, server down); the file sink is unaffected
            log.warning("Rerun flush of %s: %s", self.station, exc)

    def _flush_buffers(self) -> None:
        with self._lock:
            columns, self._columns = self._columns, {}
            joint_t, joint_q = self._joint_t_ns, self._joint_q
            self._joint_t_ns, self._joint_q = [], []
            self._pending = 0
            self._ticks = 0
            self._last_flush_ns = self._t_ns
        if not columns and not joint_t:
            return
        import numpy as np
        import pyarrow as pa
        import rerun as rr

        groups: dict[tuple[int, ...], list[tuple[str, Any, pa.Array]]] = {}
        for (entity, kind), col in columns.items():
            if kind == _SCALAR:
                arr = _list_of_one(pa.array(np.asarray(col.values, dtype=np.float64)))
                desc = rr.Scalars.descriptor_scalars()
            elif kind == _POINT:
                flat = pa.array(np.asarray(col.values, dtype=np.float32).ravel())
                arr = _list_of_one(pa.FixedSizeListArray.from_arrays(flat, 3))
                desc = rr.Points3D.descriptor_positions()
            else:  # _STRIP: one (n, 3) float32 array per row
                sizes = np.fromiter((len(v) for v in col.values), dtype=np.int32, count=len(col.values))
                points = pa.FixedSizeListArray.from_arrays(pa.array(np.concatenate(col.values).ravel()), 3)
                offsets = pa.array(np.concatenate(([0], np.cumsum(sizes))).astype(np.int32))
                arr = _list_of_one(pa.ListArray.from_arrays(offsets, points))
                desc = rr.LineStrips3D.descriptor_strips()
            groups.setdefault(tuple(col.t_ns), []).append((entity, desc, arr))
        if joint_t:
            for entity, desc, arr in self._joint_columns(joint_q):
                groups.setdefault(tuple(joint_t), []).append((entity, desc, arr))
        for t_ns, cols in groups.items():
            self._rec.send_record_batch(self._record_batch(np.asarray(t_ns, dtype=np.int64), cols))

    def _joint_columns(self, joint_q: list[list[float]]) -> list[tuple[str, Any, Any]]:
        """Per joint, Transform3D columns (translation, quaternion, frames) from Rerun's URDF model."""
        import numpy as np
        import pyarrow as pa
        import rerun as rr

        q = np.asarray(joint_q, dtype=np.float64)
        offsets = pa.array(np.arange(len(q) + 1, dtype=np.int32))  # one joint value per row
        fields = {
            "translation": rr.Transform3D.descriptor_translation(),
            "quaternion": rr.Transform3D.descriptor_quaternion(),
            "parent_frame": rr.Transform3D.descriptor_parent_frame(),
            "child_frame": rr.Transform3D.descriptor_child_frame(),
        }
        out = []
        for j, joint in enumerate(self._joint_names):
            names = pa.ListArray.from_arrays(offsets, pa.array([joint] * len(q)))
            values = pa.ListArray.from_arrays(offsets, pa.array(q[:, j]))
            rows = self._urdf_tree.compute_joint_transform_batches(names, values, clamp=False).values
            for field, desc in fields.items():
                out.append((f"{JOINT_TRANSFORMS_ENTITY}/{joint}", desc, _list_of_one(rows.field(field))))
        return out

    def _record_batch(self, t_ns: Any, cols: list[tuple[str, Any, Any]]) -> Any:
        """An Arrow batch in Rerun's dataframe layout: index columns, then one column per entity component."""
        import pyarrow as pa

        fields = [pa.field(TIMELINE, pa.timestamp("ns"), metadata=_index_meta(TIMELINE))]
        arrays = [pa.array(t_ns, type=pa.timestamp("ns"))]
        if self._t0_ns is not None:
            fields.append(pa.field(TASK_TIMELINE, pa.duration("ns"), metadata=_index_meta(TASK_TIMELINE)))
            arrays.append(pa.array(t_ns - self._t0_ns, type=pa.duration("ns")))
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

    # --- direct logs ------------------------------------------------------------------------------------

    def log_robot_urdf(self, urdf_path: Path, joint_names: Sequence[str]) -> None:
        """Log the robot model (static) at `world/robot`; `joint_names` fixes the order of joint values."""
        if self._rec is None:
            return
        import rerun as rr

        urdf_path = Path(urdf_path).resolve()
        if not urdf_path.is_file():
            raise FileNotFoundError(f"no such URDF: {urdf_path}")
        tree = rr.urdf.UrdfTree.from_file_path(urdf_path)
        joints = []
        for name in joint_names:
            joint = tree.get_joint_by_name(name)
            if joint is None:
                raise ValueError(f"{urdf_path.name} has no joint {name!r}")
            if joint.joint_type not in MOVABLE_JOINT_TYPES:
                raise ValueError(f"joint {name!r} of {urdf_path.name} is {joint.joint_type}, not movable")
            joints.append(joint)
        self._flush_buffers()  # joint samples buffered for an earlier model
        self._rec.log_file_from_path(urdf_path, entity_path_prefix=ROBOT_ENTITY, static=True)
        self._urdf_tree = tree
        self._joints = joints
        self._joint_names = tuple(joint_names)

    def log_path_point(self, name: str, xyz_m: Sequence[float]) -> None:
        """Grow the line strip `world/<name>_path`: last `path_max_points` points, `path_min_step_m` apart.

        The whole strip is re-logged every `path_every` new points, so its cost follows distance moved.
        """
        if self._rec is None:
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
        """A text log line at `entity` with a Rerun level (CRITICAL, ERROR, WARN, INFO, DEBUG, TRACE)."""
        if self._rec is None:
            return
        import rerun as rr

        level = "WARN" if level.upper() == "WARNING" else level.upper()
        if level not in TEXT_LEVELS:
            raise ValueError(f"log_text level {level!r} is not one of {TEXT_LEVELS}")
        self._sync_time()
        self._rec.log(entity, rr.TextLog(text, level=level))

    # --- lifetime ---------------------------------------------------------------------------------------

    def close(self) -> None:
        """Send what is buffered, finish the file (footer) and drop the sinks; safe to call twice."""
        rec = self._rec
        if rec is None:
            return
        try:
            for name in self._paths:
                if self._path_new.get(name):
                    self._log_path(name)  # the last few points
            self.flush()
        finally:
            self._rec = None
            rec.disconnect()

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _xyz(xyz_m: Sequence[float], name: str) -> tuple[float, float, float]:
    if len(xyz_m) != 3:
        raise ValueError(f"{name}: expected 3 coordinates, got {len(xyz_m)}")
    return float(xyz_m[0]), float(xyz_m[1]), float(xyz_m[2])


def _index_meta(timeline: str) -> dict[str, str]:
    return {"rerun:kind": "index", "rerun:index_name": timeline}


def _list_of_one(values: Any) -> Any:
    """Wrap each element as a one-instance list: Rerun's per-row component batches."""
    import numpy as np
    import pyarrow as pa

    return pa.ListArray.from_arrays(pa.array(np.arange(len(values) + 1, dtype=np.int32)), values)
