"""Tests of common/rerun_log.py: per-station files, merge into one recording, verify, URDF animation."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import urllib.request
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from common.rerun_log import (
    JOINT_TRANSFORMS_ENTITY,
    RunLog,
    describe_recording,
    disable_analytics,
    merge_recordings,
    verify_recording,
)

REPO = Path(__file__).resolve().parents[1]
RUN_ID = "run-test-0001"
T0_NS = 1_800_000_000_000_000_000  # shared-clock ns since epoch
DT_NS = 10_000_000  # 100 Hz
JOINTS = ("joint1", "joint2")

URDF = """<?xml version="1.0"?>
<robot name="two_link">
  <link name="base_link"><visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual></link>
  <link name="link1">
    <visual><origin xyz="0 0 0.15"/><geometry><cylinder radius="0.03" length="0.3"/></geometry></visual>
  </link>
  <link name="link2"><visual><geometry><sphere radius="0.04"/></geometry></visual></link>
  <link name="tool"/>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/><child link="link1"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="10" velocity="1"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0.01 0 0.3" rpy="0.2 0.5 -0.3"/><axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="10" velocity="1"/>
  </joint>
  <joint name="tool_joint" type="fixed">
    <parent link="link2"/><child link="tool"/><origin xyz="0 0 0.1"/>
  </joint>
</robot>
"""


def _record(out: Path, *, worker: bool) -> Path:
    """One two-station run into `out/rerun/{master,slave}.rrd`, in-process or through worker processes."""
    urdf = out / "two_link.urdf"
    urdf.write_text(URDF)
    master = RunLog(RUN_ID, "master", out / "rerun" / "master.rrd", worker=worker)
    slave = RunLog(RUN_ID, "slave", out / "rerun" / "slave.rrd", worker=worker)
    slave.log_robot_urdf(urdf, JOINTS)
    for viz in (master, slave):
        viz.set_t0_ns(T0_NS)
    for i in range(300):
        t = T0_NS + i * DT_NS
        a = 0.02 * i
        master.set_time_ns(t)
        master.log_position("master_fused", [0.1 * np.cos(a), 0.1 * np.sin(a), 0.3])
        master.log_vector("force/rendered", [0.1 * i, 0.0, -1.0], ("x", "y", "z"))
        master.log_scalar("loop/master/step_us", 100.0 + i)
        slave.set_time_ns(t)
        slave.log_scalar("weights/copilot_x", i / 300)
        slave.log_position("ee", [0.1 * np.cos(a), 0.1 * np.sin(a), 0.3])
        slave.log_path_point("ee", [0.1 * np.cos(a), 0.1 * np.sin(a), 0.3])
        slave.log_joint_positions([0.01 * i, -0.005 * i])
        if i % 100 == 0:
            master.log_text("log/master", f"tick {i}", "WARNING")
            slave.log_text("log/slave", f"tick {i}")
    master.close()
    slave.close()
    slave.close()  # twice is fine
    return out


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One two-station run, recorded once (in-process) for the tests that read it."""
    return _record(tmp_path_factory.mktemp("run"), worker=False)


@pytest.fixture(scope="module")
def worker_run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same run with each station's Rerun work in a worker process. The close deadline is the
    station's 8 s; the workers run at nice 10, so on two busy CPUs (seen with two CPU hogs) they need
    longer: here the content is under test, not the deadline (which tests below check)."""
    import common.rerun_log

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(common.rerun_log, "WORKER_CLOSE_TIMEOUT_S", 60.0)
        return _record(tmp_path_factory.mktemp("worker_run"), worker=True)


def _table(path: Path, entity: str):
    """All rows of `entity` in the file's first recording, as one pyarrow table sorted by time."""
    import pyarrow as pa
    import rerun as rr

    batches = [c.to_record_batch() for c in rr.chunk.RrdReader(path).stream() if c.entity_path == entity]
    assert batches, f"no chunk for {entity} in {path.name}"
    # the entity's static style (name, colour: common.viz_style) is a chunk without timelines: not a row
    batches = [b for b in batches if "time" in b.schema.names] or batches
    table = pa.Table.from_batches([b.select([f.name for f in batches[0].schema]) for b in batches])
    return table.sort_by("time") if "time" in table.column_names else table


def _contents(path: Path) -> dict[str, list[str]]:
    """Every entity's rows (all columns but Rerun's row ids), sorted: what a recording holds, not how it
    was chunked. `/__properties` holds the wall-clock start of the recording and is left out."""
    import rerun as rr

    rows: dict[str, list[str]] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        if chunk.entity_path == "/__properties":
            continue
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if n != "rerun.controls.RowId"]
        out = rows.setdefault(chunk.entity_path, [])
        for row in batch.select(names).to_pylist():
            out.append(repr(sorted(row.items())))
    return {entity: sorted(r) for entity, r in rows.items()}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_import_and_disabled_logger_do_not_load_rerun(tmp_path: Path) -> None:
    code = (
        "import sys; from common.rerun_log import RunLog; v = RunLog('r', 's', None); "
        "v.set_time_ns(1); v.log_scalar('a', 1.0); v.close(); print('rerun' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == "False"


def test_disabled_logger_is_a_no_op(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    viz = RunLog(RUN_ID, "master", None)
    assert not viz.enabled
    viz.log_scalar("a", 1.0)  # no time set, no URDF: still nothing happens
    viz.log_joint_positions([0.0, 1.0, 2.0])
    viz.set_t0_ns(T0_NS)
    viz.set_time_ns(T0_NS)
    viz.log_robot_urdf(tmp_path / "missing.urdf", ["j"])
    viz.log_position("p", [1.0, 2.0, 3.0])
    viz.log_path_point("p", [1.0, 2.0, 3.0])
    viz.log_vector("v", [1.0], ["x"])
    viz.log_text("log", "hello")
    viz.flush()
    viz.close()
    assert list(tmp_path.iterdir()) == []


def test_each_station_file_verifies_and_holds_its_own_entities(run_dir: Path) -> None:
    master, slave = run_dir / "rerun" / "master.rrd", run_dir / "rerun" / "slave.rrd"
    for path in (master, slave):
        verify_recording(path)
    m, s = describe_recording(master), describe_recording(slave)
    assert m.stores == s.stores == (("teleop", RUN_ID),)
    assert "/world/master_fused" in m.entity_paths and "/world/ee" not in m.entity_paths
    assert "/world/ee" in s.entity_paths and "/world/master_fused" not in s.entity_paths
    assert {"time", "task_time"} <= m.timelines


def test_merged_recording_is_one_recording_with_both_stations(run_dir: Path) -> None:
    merged = merge_recordings(
        [run_dir / "rerun" / "master.rrd", run_dir / "rerun" / "slave.rrd"], run_dir / "recording.rrd"
    )
    assert merged == run_dir / "recording.rrd"
    verify_recording(merged)
    summary = describe_recording(merged)
    assert summary.stores == (("teleop", RUN_ID),)
    expected = {
        "/world/master_fused",
        "/plots/position/x/master_fused",
        "/force/rendered/z",
        "/loop/master/step_us",
        "/log/master",
        "/world/ee",
        "/world/ee_path",
        "/weights/copilot_x",
        "/log/slave",
        "/tf_static",
        f"/{JOINT_TRANSFORMS_ENTITY}/joint1",
        f"/{JOINT_TRANSFORMS_ENTITY}/joint2",
    }
    assert expected <= summary.entity_paths
    assert {"time", "task_time"} <= summary.timelines
    t = _table(merged, "/loop/master/step_us")
    assert t.num_rows == 300  # nothing lost or duplicated by the merge
    plain = merge_recordings(
        [run_dir / "rerun" / "master.rrd", run_dir / "rerun" / "slave.rrd"],
        run_dir / "recording_plain.rrd",
        compact=False,
    )
    verify_recording(plain)
    assert describe_recording(plain) == summary
    assert _table(plain, "/loop/master/step_us").num_rows == 300


def test_file_only_logging_sends_full_batches(run_dir: Path) -> None:
    """300 ticks with the default flush_ticks=200: two chunks per entity, not one per tick."""
    import rerun as rr

    chunks = [
        c
        for c in rr.chunk.RrdReader(run_dir / "rerun" / "master.rrd").stream()
        if c.entity_path == "/loop/master/step_us"
    ]
    assert sorted(c.num_rows for c in chunks) == [100, 200]


def test_scalars_round_trip_with_both_timelines(run_dir: Path) -> None:
    t = _table(run_dir / "rerun" / "master.rrd", "/force/rendered/x")
    time_ns = t.column("time").cast("int64").to_numpy()
    task_ns = t.column("task_time").cast("int64").to_numpy()
    values = np.array([v[0] for v in t.column("Scalars:scalars").to_pylist()])
    np.testing.assert_array_equal(time_ns, T0_NS + np.arange(300) * DT_NS)
    np.testing.assert_array_equal(task_ns, np.arange(300) * DT_NS)
    np.testing.assert_allclose(values, 0.1 * np.arange(300))
    field = t.schema.field("Scalars:scalars")
    assert field.metadata[b"rerun:archetype"] == b"rerun.archetypes.Scalars"
    assert field.metadata[b"rerun:component_type"] == b"rerun.components.Scalar"
    pts = _table(run_dir / "rerun" / "master.rrd", "/world/master_fused")
    np.testing.assert_allclose(
        pts.column("Points3D:positions").to_pylist()[7][0],
        [0.1 * np.cos(0.14), 0.1 * np.sin(0.14), 0.3],
        atol=1e-7,
    )


def test_samples_before_t0_have_only_the_time_timeline(tmp_path: Path) -> None:
    path = tmp_path / "a.rrd"
    with RunLog(RUN_ID, "master", path) as viz:
        viz.set_time_ns(T0_NS - DT_NS)
        viz.log_scalar("early", 1.0)
        viz.set_t0_ns(T0_NS)
        viz.set_time_ns(T0_NS + DT_NS)
        viz.log_scalar("late", 2.0)
    assert "task_time" not in _table(path, "/early").column_names
    assert _table(path, "/late").column("task_time").cast("int64").to_pylist() == [DT_NS]


def _urdf_joints(path: Path) -> dict[str, dict]:
    """The URDF's joints parsed independently of Rerun (xml.etree)."""

    def floats(elem: ET.Element | None, key: str, default: str) -> list[float]:
        return [float(v) for v in (elem.get(key, default) if elem is not None else default).split()]

    out = {}
    for j in ET.parse(path).getroot().iter("joint"):
        origin = j.find("origin")
        out[j.attrib["name"]] = {
            "parent": j.find("parent").attrib["link"],
            "child": j.find("child").attrib["link"],
            "xyz": floats(origin, "xyz", "0 0 0"),
            "rpy": floats(origin, "rpy", "0 0 0"),
            "axis": floats(j.find("axis"), "xyz", "1 0 0"),
        }
    return out


def test_joint_transforms_drive_the_frames_the_urdf_loader_created(run_dir: Path) -> None:
    slave = run_dir / "rerun" / "slave.rrd"
    urdf = _urdf_joints(run_dir / "two_link.urdf")
    # Frames the built-in URDF importer logged for the joint origins.
    tf_static = _table(slave, "/tf_static")
    loader_frames = {
        (p[0], c[0])
        for p, c in zip(
            tf_static.column("Transform3D:parent_frame").to_pylist(),
            tf_static.column("Transform3D:child_frame").to_pylist(),
            strict=True,
        )
    }
    assert {(j["parent"], j["child"]) for j in urdf.values()} == loader_frames
    # The importer's geometry sits under world/robot/<robot name>/.
    entities = describe_recording(slave).entity_paths
    assert "/world/robot/two_link/visual_geometries/link1/visual_0" in entities
    for k, name in enumerate(JOINTS):
        t = _table(slave, f"/{JOINT_TRANSFORMS_ENTITY}/{name}")
        assert t.num_rows == 300
        parents = {p[0] for p in t.column("Transform3D:parent_frame").to_pylist()}
        children = {c[0] for c in t.column("Transform3D:child_frame").to_pylist()}
        assert (parents, children) == ({urdf[name]["parent"]}, {urdf[name]["child"]})
        # Value at tick 123: joint origin, then the rotation q about the joint axis (URDF semantics).
        i = 123
        q = (0.01, -0.005)[k] * i
        assert t.column("time").cast("int64").to_pylist()[i] == T0_NS + i * DT_NS
        expected = Rotation.from_euler("xyz", urdf[name]["rpy"]) * Rotation.from_rotvec(
            q * np.asarray(urdf[name]["axis"])
        )
        quat = np.asarray(t.column("Transform3D:quaternion").to_pylist()[i][0])
        assert abs(np.dot(quat, expected.as_quat())) == pytest.approx(1.0, abs=1e-6)
        trans = t.column("Transform3D:translation").to_pylist()[i][0]
        np.testing.assert_allclose(trans, urdf[name]["xyz"], atol=1e-7)


def test_path_is_a_bounded_throttled_line_strip(tmp_path: Path) -> None:
    path = tmp_path / "p.rrd"
    with RunLog(RUN_ID, "slave", path, path_max_points=50, path_every=5, path_min_step_m=1e-3) as viz:
        for i in range(200):
            viz.set_time_ns(T0_NS + i * DT_NS)
            viz.log_path_point("ee", [0.002 * i, 0.0, 0.0])  # 2 mm apart: every point kept
            viz.log_path_point("ee", [0.002 * i + 1e-4, 0.0, 0.0])  # 0.1 mm on: dropped
    t = _table(path, "/world/ee_path")
    strips = [row[0] for row in t.column("LineStrips3D:strips").to_pylist()]
    assert len(strips) == 1 + 200 // 5  # first pair, then every 5th new point
    assert max(len(s) for s in strips) == 50
    np.testing.assert_allclose(strips[-1][-1], [0.002 * 199, 0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(strips[-1][0], [0.002 * 150, 0.0, 0.0], atol=1e-7)


def test_verify_raises_on_corrupt_or_truncated_files(tmp_path: Path, run_dir: Path) -> None:
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(RuntimeError, match="rerun rrd verify"):
        verify_recording(junk)
    good = (run_dir / "rerun" / "master.rrd").read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(good[: len(good) // 2])  # a station that died mid-run: no footer
    with pytest.raises(RuntimeError, match="footer"):
        verify_recording(cut)
    with pytest.raises(FileNotFoundError):
        verify_recording(tmp_path / "missing.rrd")
    # ...but a cut file still merges, so the rest of the run stays viewable.
    merged = merge_recordings([run_dir / "rerun" / "slave.rrd", cut], tmp_path / "merged.rrd")
    verify_recording(merged)
    for compact in (True, False):
        with pytest.raises(RuntimeError, match="rerun rrd"):
            merge_recordings([junk], tmp_path / "bad.rrd", compact=compact)


def test_bad_input_raises(tmp_path: Path, run_dir: Path) -> None:
    with pytest.raises(ValueError):
        merge_recordings([], tmp_path / "x.rrd")
    with pytest.raises(FileNotFoundError):
        merge_recordings([tmp_path / "none.rrd"], tmp_path / "x.rrd")
    with pytest.raises(ValueError):
        RunLog("", "master", None)
    with RunLog(RUN_ID, "slave", tmp_path / "v.rrd") as viz:
        with pytest.raises(RuntimeError, match="set_time_ns"):
            viz.log_scalar("a", 1.0)
        viz.set_time_ns(T0_NS)
        with pytest.raises(RuntimeError, match="log_robot_urdf"):
            viz.log_joint_positions([0.0, 0.0])
        with pytest.raises(ValueError):
            viz.log_robot_urdf(run_dir / "two_link.urdf", ["joint1", "nope"])
        with pytest.raises(ValueError, match="fixed"):
            viz.log_robot_urdf(run_dir / "two_link.urdf", ["joint1", "tool_joint"])
        viz.log_robot_urdf(run_dir / "two_link.urdf", JOINTS)
        with pytest.raises(ValueError):
            viz.log_joint_positions([0.0])
        with pytest.raises(ValueError):
            viz.log_vector("v", [1.0, 2.0], ["x"])
        with pytest.raises(ValueError):
            viz.log_position("p", [1.0, 2.0])
        with pytest.raises(ValueError):
            viz.log_text("log", "x", level="LOUD")


def test_analytics_opt_out_reaches_the_cli(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, run_dir: Path
) -> None:
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.delenv("FORCE_RERUN_ANALYTICS", raising=False)
    monkeypatch.delenv("XDG_CONFIG_HOME", raising=False)
    monkeypatch.delenv("XDG_DATA_HOME", raising=False)
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    disable_analytics()
    assert os.environ["CI"] == "1"
    verify_recording(run_dir / "rerun" / "master.rrd")
    # Without the opt-out the CLI writes ~/.config/rerun/analytics.json on its first run.
    assert list(home.rglob("*")) == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="display detection is for Linux")
def test_no_display_spawn_warns_and_keeps_saving(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    path = tmp_path / "s.rrd"
    with caplog.at_level(logging.WARNING, logger="common.rerun_log"):
        with RunLog(RUN_ID, "master", path, spawn_viewer=True) as viz:
            viz.set_time_ns(T0_NS)
            viz.log_scalar("a", 1.0)
    assert "viewer not spawned" in caplog.text
    verify_recording(path)
    assert _table(path, "/a").num_rows == 1


@pytest.mark.parametrize("worker", [False, True], ids=["in_process", "worker"])
def test_serve_streams_over_grpc_and_web_while_saving(tmp_path: Path, worker: bool) -> None:
    grpc_port, web_port = _free_port(), _free_port()
    path = tmp_path / "served.rrd"
    viz = RunLog(
        RUN_ID,
        "slave",
        path,
        serve=True,
        grpc_port=grpc_port,
        web_port=web_port,
        bind_ip="127.0.0.1",
        worker=worker,
    )
    try:
        assert viz.grpc_url == f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        with socket.create_connection(("127.0.0.1", grpc_port), timeout=2.0):
            pass
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=5.0) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
        for i in range(100):  # 1 s of shared clock: five live flush periods of 0.2 s, far below 200 ticks
            viz.set_time_ns(T0_NS + i * DT_NS)
            viz.log_scalar("a", float(i))
    finally:
        viz.close()
    verify_recording(path)
    assert _table(path, "/a").num_rows == 100
    import rerun as rr

    chunks = [c.num_rows for c in rr.chunk.RrdReader(path).stream() if c.entity_path == "/a"]
    assert len(chunks) >= 4, chunks  # sent every flush period, not only at close


def test_size_of_2000_ticks_of_20_scalars(tmp_path: Path) -> None:
    """A 1 kHz-like load: 2000 ticks of 20 scalars stays a small file (~1.4 MB, ~34 B a sample)."""
    path = tmp_path / "bench.rrd"
    values = np.random.default_rng(0).normal(size=(2000, 20))
    labels = [f"s{k}" for k in range(20)]
    with RunLog(RUN_ID, "bench", path) as viz:
        viz.set_t0_ns(T0_NS)
        for i in range(2000):
            viz.set_time_ns(T0_NS + i * 1_000_000)
            viz.log_vector("sig", values[i], labels)
    verify_recording(path)
    size = path.stat().st_size
    assert 0.5e6 < size < 2.5e6
    assert _table(path, "/sig/s7").num_rows == 2000


def test_worker_mode_writes_the_same_recording(run_dir: Path, worker_run_dir: Path) -> None:
    """Entities, timelines and every value (scalars, points, strips, joint transforms, texts, the URDF's
    static data) equal the in-process recording's."""
    import rerun as rr

    for station in ("master", "slave"):
        ours, theirs = run_dir / "rerun" / f"{station}.rrd", worker_run_dir / "rerun" / f"{station}.rrd"
        verify_recording(theirs)
        assert describe_recording(theirs) == describe_recording(ours)
        a, b = _contents(ours), _contents(theirs)
        assert a.keys() == b.keys()
        for entity in a:
            assert a[entity] == b[entity], entity
    assert len(_contents(worker_run_dir / "rerun" / "slave.rrd")[f"/{JOINT_TRANSFORMS_ENTITY}/joint2"]) == 300
    # The same batches: the same chunks.
    for station, entity in (
        ("master", "/loop/master/step_us"),
        ("slave", f"/{JOINT_TRANSFORMS_ENTITY}/joint1"),
    ):
        sizes = [
            sorted(
                c.num_rows
                for c in rr.chunk.RrdReader(d / "rerun" / f"{station}.rrd").stream()
                if c.entity_path == entity
            )
            for d in (run_dir, worker_run_dir)
        ]
        assert sizes[0] == sizes[1] == [100, 200], (station, sizes)


def test_worker_mode_station_side_never_imports_rerun(tmp_path: Path) -> None:
    urdf = tmp_path / "two_link.urdf"
    urdf.write_text(URDF)
    path = tmp_path / "w.rrd"
    code = f"""
import os, sys
from common.rerun_log import RunLog
v = RunLog("r", "slave", {str(path)!r}, worker=True)
v.log_robot_urdf({str(urdf)!r}, ["joint1", "joint2"])
v.set_t0_ns(10**18)
for i in range(450):
    v.set_time_ns(10**18 + i * 10**7)
    v.log_vector("f", [1.0, 2.0], ["x", "y"])
    v.log_position("ee", [0.01 * i, 0.0, 0.0])
    v.log_path_point("ee", [0.01 * i, 0.0, 0.0])
    v.log_joint_positions([0.01 * i, 0.0])
v.log_text("log", "end")
pid = v._worker.pid
v.flush()  # waits for the worker (nice 10), which a busy machine may keep past close's 8 s deadline
v.close()
gone = not os.path.exists(f"/proc/{{pid}}") or open(f"/proc/{{pid}}/stat").read().split()[2] == "Z"
print("rerun" in sys.modules, "pyarrow" in sys.modules, v.dropped_batches, gone)
"""
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.split() == ["False", "False", "0", "True"], out.stderr
    verify_recording(path)
    assert _table(path, "/f/y").num_rows == 450
    assert _table(path, f"/{JOINT_TRANSFORMS_ENTITY}/joint1").num_rows == 450


def _stop_worker(viz: RunLog, sig: int) -> None:
    assert viz._worker is not None
    os.kill(viz._worker.pid, sig)


def test_full_outbox_drops_and_counts_instead_of_blocking(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A worker that does not read (stopped): the pipe and then the outbox fill, later batches are dropped
    whole and counted, and no call waits for the worker."""
    import signal
    import threading
    import time

    path = tmp_path / "stalled.rrd"
    viz = RunLog(
        RUN_ID, "slave", path, worker=True, flush_ticks=10, path_every=1, worker_outbox_bytes=300_000
    )
    viz.flush()  # the worker has started (so the close below does not also pay for its start)
    _stop_worker(viz, signal.SIGSTOP)
    # A write that blocked on the stopped worker would hang for ever: resume it after 30 s, so that such a
    # write shows as a ~30 s tick below instead of a hung test.
    rescue = threading.Timer(30.0, _stop_worker, (viz, signal.SIGCONT))
    rescue.start()
    worst_s, n = 0.0, 800
    try:
        with caplog.at_level(logging.WARNING, logger="common.rerun_log"):
            for i in range(n):
                t = time.perf_counter()
                viz.set_time_ns(T0_NS + i * DT_NS)
                worst_s = max(worst_s, time.perf_counter() - t)
                viz.log_scalar("a", float(i))
                viz.log_path_point("ee", [0.002 * i, 0.0, 0.0])  # ~4 MB of strips: > pipe + outbox
            dropped = viz.dropped_batches
    finally:
        rescue.cancel()
        _stop_worker(viz, signal.SIGCONT)
    assert dropped > 0
    assert caplog.text.count("dropping batches") == 1
    # No write waited for the worker (that would take 30 s); generous, for a loaded 2-core machine.
    assert worst_s < 2.0, worst_s
    viz.close()  # waits for the worker: the last batch is not dropped
    assert viz.dropped_batches == dropped
    verify_recording(path)
    # Whole batches of 10 ticks went missing, nothing else: the rest arrived intact.
    assert _table(path, "/a").num_rows == n - 10 * dropped


def test_killed_worker_leaves_the_station_running_and_close_reports_it(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    import signal

    path = tmp_path / "killed.rrd"
    viz = RunLog(RUN_ID, "slave", path, worker=True, flush_ticks=10)
    assert viz._worker is not None
    for i in range(20):
        viz.set_time_ns(T0_NS + i * DT_NS)
        viz.log_scalar("a", float(i))
    viz.flush()  # these 20 are in the file
    _stop_worker(viz, signal.SIGKILL)
    viz._worker._proc.wait(timeout=10)
    with caplog.at_level(logging.WARNING, logger="common.rerun_log"):
        for i in range(20, 120):
            viz.set_time_ns(T0_NS + i * DT_NS)
            viz.log_scalar("a", float(i))
            viz.log_text("log", "still here")
    assert caplog.text.count("is gone") == 1
    assert viz.dropped_batches >= 9
    with pytest.raises(
        RuntimeError, match="died .*may not have written the last ones.*killed.rrd is incomplete"
    ):
        viz.close()
    viz.close()  # once is enough: the second call does nothing
    verify_recording(path, check_footers=False)  # what it wrote before it died is readable
    with pytest.raises(RuntimeError, match="footer"):
        verify_recording(path)
    assert _table(path, "/a").num_rows == 20


_POLICY_CODE = """
import os, sys
from pathlib import Path
from common.rerun_log import RunLog, verify_recording
policy = getattr(os, sys.argv[1])
try:
    os.sched_setscheduler(0, policy, os.sched_param(1 if policy == os.SCHED_FIFO else 0))
except PermissionError:
    print("refused")
    raise SystemExit(0)
viz = RunLog("r", "slave", Path(sys.argv[2]), worker=True)
if policy == os.SCHED_FIFO:
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # only the worker's start needed it
viz.set_time_ns(10**18)
viz.log_scalar("a", 1.0)
viz.flush()
worker_policy = os.sched_getscheduler(viz._worker.pid)
viz.close()
verify_recording(Path(sys.argv[2]))
print(worker_policy)
"""


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="needs sched_setscheduler")
@pytest.mark.parametrize(("inherited", "expected"), [("SCHED_FIFO", "SCHED_OTHER")])
def test_worker_leaves_a_real_time_policy(tmp_path: Path, inherited: str, expected: str) -> None:
    """A station that starts the worker under SCHED_FIFO: the worker drops it (never preempts the loop).
    (SCHED_IDLE is checked on the policy logic below: a real SCHED_IDLE worker gets no CPU at all while
    both CPUs are busy, so it cannot start within any deadline on a loaded machine.)"""
    out = subprocess.run(
        [sys.executable, "-c", _POLICY_CODE, inherited, str(tmp_path / "p.rrd")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    if out.stdout.strip() == "refused":
        pytest.skip(f"{inherited} not permitted here")
    assert out.stdout.split()[-1] == str(getattr(os, expected)), out.stderr


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="needs sched_setscheduler")
@pytest.mark.parametrize(
    ("inherited", "left"),
    [("SCHED_FIFO", True), ("SCHED_RR", True), ("SCHED_IDLE", False), ("SCHED_BATCH", False)],
)
def test_the_worker_leaves_only_real_time_policies(monkeypatch, inherited: str, left: bool) -> None:
    """The worker's start drops FIFO and RR (it must never preempt a real-time loop) and keeps IDLE and BATCH
    (they already yield; leaving IDLE needs CAP_SYS_NICE)."""
    import common.rerun_log

    calls = []
    monkeypatch.setattr(common.rerun_log.os, "sched_getscheduler", lambda pid: getattr(os, inherited))
    monkeypatch.setattr(common.rerun_log.os, "sched_setscheduler", lambda pid, pol, prm: calls.append(pol))
    assert common.rerun_log._leave_realtime() is None
    assert calls == ([os.SCHED_OTHER] if left else [])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_worker_is_opted_out_of_analytics_and_yields_to_the_loop(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import common.rerun_log

    monkeypatch.delenv("CI", raising=False)
    with RunLog(RUN_ID, "slave", tmp_path / "a.rrd", worker=True) as viz:
        assert viz._worker is not None
        viz.flush()  # answered once the worker has read its configuration
        pid = viz._worker.pid
        env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        ours = os.getpriority(os.PRIO_PROCESS, 0)
        nice = os.getpriority(os.PRIO_PROCESS, pid)
    assert b"CI=1" in env
    assert common.rerun_log.WORKER_NICE > 0
    assert nice == min(19, ours + common.rerun_log.WORKER_NICE)


def test_urdf_with_a_transmission_loads(tmp_path: Path) -> None:
    """ROS URDFs name their joints again in <transmission> (no type): only <robot>'s own joints count."""
    urdf = tmp_path / "trans.urdf"
    urdf.write_text(
        URDF.replace(
            "</robot>",
            """  <transmission name="t1"><type>transmission_interface/SimpleTransmission</type>
    <joint name="joint1">
      <hardwareInterface>hardware_interface/PositionJointInterface</hardwareInterface>
    </joint>
    <actuator name="m1"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
</robot>""",
        )
    )
    path = tmp_path / "t.rrd"
    with RunLog(RUN_ID, "slave", path) as viz:
        viz.log_robot_urdf(urdf, JOINTS)
        viz.set_time_ns(T0_NS)
        viz.log_joint_positions([0.1, 0.2])
    assert _table(path, f"/{JOINT_TRANSFORMS_ENTITY}/joint1").num_rows == 1


def test_close_keeps_one_deadline_and_says_when_it_killed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A stopped worker with megabytes to read: close gives up at its one deadline (shortened here), kills
    the worker and says so, instead of waiting for each step in turn."""
    import signal
    import time

    import common.rerun_log as rl

    monkeypatch.setattr(rl, "WORKER_CLOSE_TIMEOUT_S", 3.0)
    monkeypatch.setattr(rl, "WORKER_FINISH_S", 1.0)
    viz = RunLog(RUN_ID, "slave", tmp_path / "c.rrd", worker=True, flush_ticks=10, path_every=1)
    viz.flush()
    _stop_worker(viz, signal.SIGSTOP)
    for i in range(400):
        viz.set_time_ns(T0_NS + i * DT_NS)
        viz.log_scalar("a", 1.0)
        viz.log_path_point("ee", [0.002 * i, 0.0, 0.0])
    assert viz._worker is not None and viz._worker.backlog
    t = time.monotonic()
    with pytest.raises(RuntimeError, match=r"killed after [34]\.\d s of closing; \d+ batches dropped"):
        viz.close()
    assert time.monotonic() - t < 3.0 + 2.0  # the deadline, and a loaded machine's kill and reap


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_worker_pipes_are_not_inherited_by_what_it_spawns(tmp_path: Path) -> None:
    """The worker's ends of both pipes are close-on-exec: a viewer it spawns must not hold them open."""
    with RunLog(RUN_ID, "slave", tmp_path / "f.rrd", worker=True) as viz:
        viz.flush()
        w = viz._worker
        assert w is not None
        ours = {os.readlink(f"/proc/self/fd/{fd}") for fd in (w._fd, w._reply)}
        theirs = {}
        for fd in os.listdir(f"/proc/{w.pid}/fd"):
            target = os.readlink(f"/proc/{w.pid}/fd/{fd}")
            if target in ours:
                info = Path(f"/proc/{w.pid}/fdinfo/{fd}").read_text()
                flags = int(next(x for x in info.splitlines() if x.startswith("flags:")).split()[1], 8)
                theirs[target] = flags & os.O_CLOEXEC
    assert theirs.keys() == ours
    assert all(theirs.values()), theirs


@pytest.mark.parametrize("mode", ["file", "serve", "serve_no_file"])
def test_a_worker_that_does_not_start_stops_the_recording_not_the_station(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, mode: str
) -> None:
    import common.rerun_log as rl

    monkeypatch.setattr(rl, "_WORKER_CODE", "import sys; sys.exit(3)")
    path = None if mode == "serve_no_file" else tmp_path / "x.rrd"
    with caplog.at_level(logging.WARNING, logger="common.rerun_log"):
        viz = RunLog(RUN_ID, "slave", path, serve=mode != "file", grpc_port=_free_port(), worker=True)
        assert viz.grpc_url is None
        for i in range(50):
            viz.set_time_ns(T0_NS + i * DT_NS)
            viz.log_scalar("a", float(i))
        if mode == "serve_no_file":
            assert not viz.enabled  # nothing left to record to
            assert "the live view lacks the rest" in caplog.text  # no "None is incomplete"
            viz.close()
        else:
            with pytest.raises(RuntimeError, match="died"):
                viz.close()
    if mode != "file":  # file-only: the death shows at the first write after it, here perhaps only at close
        assert caplog.text.count("is gone") == 1


def test_a_full_outbox_still_delivers_the_urdf_and_texts(tmp_path: Path) -> None:
    """The outbox bound drops sample batches, never the robot model nor the text logs riding with them."""
    urdf = tmp_path / "two_link.urdf"
    urdf.write_text(URDF)
    path = tmp_path / "u.rrd"
    viz = RunLog(RUN_ID, "slave", path, worker=True, flush_ticks=10, worker_outbox_bytes=1)  # always full
    viz.set_time_ns(T0_NS)
    viz.log_scalar("a", 0.0)
    viz.log_robot_urdf(urdf, JOINTS)
    for i in range(1, 50):
        viz.set_time_ns(T0_NS + i * DT_NS)
        viz.log_scalar("a", float(i))
        viz.log_joint_positions([0.0, 0.0])
        if i == 25:
            viz.log_text("log", "mid-run")
    dropped = viz.dropped_batches
    viz.flush()  # the worker is up and has everything before close's deadline starts (slow CI)
    viz.close()
    assert dropped >= 4
    verify_recording(path)
    entities = describe_recording(path).entity_paths
    assert {"/tf_static", "/log"} <= entities
    assert "/world/robot/two_link/visual_geometries/link1/visual_0" in entities


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_worker_keeps_the_environment_and_finds_the_package_from_anywhere(tmp_path: Path) -> None:
    """Started from a folder where `common` is not importable as this checkout's (not at all, or, in a venv
    with another checkout installed in editable mode, only as that one's) and without PYTHONPATH, the
    worker still runs this checkout's code, and its PYTHONPATH is left as it was: a package root inside
    site-packages (a non-editable install) must not precede the standard library."""
    path = tmp_path / "e.rrd"
    code = f"""
import sys
sys.path.insert(0, {str(REPO)!r})
from pathlib import Path
from common.rerun_log import RunLog
v = RunLog("r", "slave", Path({str(path)!r}), worker=True)
v.set_time_ns(10**18)
v.log_scalar("a", 1.0)
v.flush()
env = Path(f"/proc/{{v._worker.pid}}/environ").read_bytes().split(b"\\0")
v.close()
print(any(e.startswith(b"PYTHONPATH=") for e in env))
"""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False"], out.stderr
    verify_recording(path)
    assert _table(path, "/a").num_rows == 1


def test_off_posix_worker_mode_falls_back_to_in_process(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import common.rerun_log as rl

    monkeypatch.setattr(rl, "_WORKER_SUPPORTED", False)
    path = tmp_path / "n.rrd"
    with caplog.at_level(logging.INFO, logger="common.rerun_log"):
        with RunLog(RUN_ID, "slave", path, worker=True) as viz:
            assert viz._worker is None
            viz.set_time_ns(T0_NS)
            viz.log_scalar("a", 1.0)
    assert caplog.text.count("worker mode needs POSIX") == 1
    assert _table(path, "/a").num_rows == 1


def test_a_stale_flush_answer_does_not_confirm_a_later_flush(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The answer to an earlier request that timed out is in the reply pipe; a stopped worker cannot answer
    the new one, so the new flush must time out, not take the old answer."""
    import signal
    import time

    with RunLog(RUN_ID, "slave", tmp_path / "s.rrd", worker=True) as viz:
        viz.flush()
        w = viz._worker
        assert w is not None
        w._seq += 1
        w._enqueue(("flush", w._seq), force=True, batch=False)  # a request whose answer nobody reads
        w.pump()
        deadline = time.monotonic() + 10.0
        while not select_readable(w._reply) and time.monotonic() < deadline:
            time.sleep(0.01)
        _stop_worker(viz, signal.SIGSTOP)
        try:
            with caplog.at_level(logging.WARNING, logger="common.rerun_log"):
                w.flush(time.monotonic() + 0.5)
        finally:
            _stop_worker(viz, signal.SIGCONT)
        assert "did not confirm a flush" in caplog.text
        viz.flush()  # and the next one gets its own answer
    assert caplog.text.count("did not confirm a flush") == 1


def select_readable(fd: int) -> bool:
    import select

    return bool(select.select([fd], [], [], 0)[0])


def test_worker_outlives_sigint_and_sigterm_and_exits_quietly_on_a_broken_reply_pipe(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """SIGINT/SIGTERM (a Ctrl-C or a stop sent to the whole group) do not cut the file; a station that
    stopped reading replies makes no "Exception ignored" noise at the worker's exit."""
    import signal

    path = tmp_path / "q.rrd"
    viz = RunLog(RUN_ID, "slave", path, worker=True, flush_ticks=10)
    viz.flush()
    assert viz._worker is not None
    for sig in (signal.SIGINT, signal.SIGTERM):
        _stop_worker(viz, sig)
    w = viz._worker
    os.close(w._reply)  # the station no longer reads: the worker's next answer hits a broken pipe
    w._reply, closed_end = os.pipe()  # something to wait on and close that reads as EOF at once
    os.close(closed_end)
    for i in range(30):
        viz.set_time_ns(T0_NS + i * DT_NS)
        viz.log_scalar("a", float(i))
    viz.flush()  # answered into the broken pipe
    viz.close()
    assert w._proc.returncode == 0
    verify_recording(path)
    assert _table(path, "/a").num_rows == 30
    assert "Exception ignored" not in capfd.readouterr().err


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_worker_peak_rss_is_read_while_it_runs(tmp_path: Path) -> None:
    with RunLog(RUN_ID, "slave", tmp_path / "m.rrd", worker=True) as viz:
        viz.flush()  # the worker has imported Rerun by now
        peak = viz.worker_peak_rss_mb()
    assert peak is not None and 20.0 < peak < 4000.0
    assert viz.worker_peak_rss_mb() is None  # exited
    with RunLog(RUN_ID, "slave", tmp_path / "i.rrd") as viz:
        assert viz.worker_peak_rss_mb() is None  # in-process: no worker


def test_batched_columns_have_the_arrow_types_of_the_sdk(tmp_path: Path) -> None:
    """Issue 18: the viewer matches a component by its physical Arrow type, so each column the batching path
    writes (scalars, points, line strips, joint transforms) has exactly the type `rr.send_columns` writes
    for that archetype (a nullable or float64 coordinate made the viewer drop every Points3D)."""
    from types import SimpleNamespace

    import rerun as rr

    from common.rerun_log import _POINT, _SCALAR, _STRIP, _Back, component_column

    def sdk_types(columns) -> dict[str, object]:
        return {str(c.component_descriptor()): c.as_arrow_array().type for c in columns.partition([1, 1])}

    strips = [np.zeros((3, 3)), np.ones((2, 3))]
    cases = (
        (_SCALAR, [1.0, 2.0], rr.Scalars.columns(scalars=[1.0, 2.0])),
        (_POINT, [(1.0, 2.0, 3.0), (4.0, 5.0, 6.0)], rr.Points3D.columns(positions=[[1, 2, 3], [4, 5, 6]])),
        (_STRIP, strips, rr.LineStrips3D.columns(strips=strips)),
    )
    for kind, values, sdk in cases:
        desc, arr = component_column(kind, values)
        assert arr.type == sdk_types(sdk)[str(desc)], (kind, arr.type, sdk_types(sdk))
        assert len(arr) == 2
    urdf = tmp_path / "two_link.urdf"
    urdf.write_text(URDF)
    back = SimpleNamespace(_urdf_tree=rr.urdf.UrdfTree.from_file_path(urdf), _joint_names=JOINTS)
    sdk = sdk_types(
        rr.Transform3D.columns(
            translation=np.zeros((2, 3)),
            quaternion=np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)),
            parent_frame=["a", "b"],
            child_frame=["c", "d"],
        )
    )
    columns = _Back._joint_columns(back, np.zeros((2, len(JOINTS))))
    assert len(columns) == 4 * len(JOINTS)
    for entity, desc, arr in columns:
        assert arr.type == sdk[str(desc)], (entity, desc, arr.type, sdk[str(desc)])
