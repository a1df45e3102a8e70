"""Issue 18: a run's recording opened in Rerun's real web viewer shows every entity, with no warning.

An offline run of triple_pilot writes its recording through the same batching path as the stations;
`teleop.snapshot.show_recording` serves it with `rerun --serve-web`, opens it in the system's Chromium
through Playwright (software WebGL), and returns every warning and error the viewer printed to the browser
console. The viewer-internal messages it sets aside (the software rasterizer, unhandled window commands, the
welcome screen's example downloads, which need a network) are `teleop.snapshot.IGNORED_CONSOLE`.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
from harness import need_chromium

from common.rerun_log import describe_recording
from teleop.snapshot import show_recording

ROOT = Path(__file__).resolve().parent.parent

# Every entity README's "What you see" lists (the robot's under world/robot/…).
README_ENTITIES = (
    "/world/ee",
    "/world/ee_path",
    "/world/target",
    "/world/target_path",
    "/world/master_1",
    "/world/master_2",
    "/world/master_fused",
    "/world/delayed",
    "/world/restored",
    "/world/copilot",
    "/world/final",
    *(f"/plots/position/{a}/{n}" for a in "xyz" for n in ("target", "master_fused", "final", "ee")),
    *(f"/weights/copilot/{a}" for a in "xyz"),
    *(f"/force/{k}/{a}" for k in ("measured", "received", "rendered") for a in "xyz"),
    "/delay/master_s",
    "/delay/copilot_s",
    "/authority",
)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("viewer") / "run"
    cmd = [sys.executable, "-m", "teleop.cli", "experiment", "scenarios/triple_pilot.toml", "--out", str(out)]
    res = subprocess.run([*cmd, "--duration", "6", "--no-plots"], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    return out


def test_the_recording_holds_every_entity_the_readme_lists(run_dir: Path) -> None:
    """Each entity is there, and the commands' frames reach the robot's: the URDF importer puts the links in
    frames named after them, the points sit in their entity paths' implicit frames (`tf#/world/...`), and
    without the edge between the two a 3-D view reports "no transform path" for every point (on the canvas
    only, not in the console the other test reads)."""
    import rerun as rr

    from common.rerun_log import WORLD_FRAME_ENTITY

    rrd = run_dir / "recording.rrd"
    entities = describe_recording(rrd).entity_paths
    missing = [e for e in README_ENTITIES if e not in entities]
    assert not missing, missing
    assert any(e.startswith("/world/robot/") for e in entities)
    edges: dict[str, set[tuple[str, str]]] = {}
    for chunk in rr.chunk.RrdReader(rrd).stream():
        batch = chunk.to_record_batch()
        if "Transform3D:parent_frame" in batch.schema.names:
            rows = zip(
                batch.column("Transform3D:parent_frame").to_pylist(),
                batch.column("Transform3D:child_frame").to_pylist(),
                strict=True,
            )
            edges.setdefault(chunk.entity_path, set()).update((p[0], c[0]) for p, c in rows)
    urdf_parents = {p for p, _ in edges["/tf_static"]} - {c for _, c in edges["/tf_static"]}
    assert edges[f"/{WORLD_FRAME_ENTITY}"] == {("tf#/world", root) for root in urdf_parents}, edges


def test_the_web_viewer_shows_the_recording_without_a_warning(run_dir: Path) -> None:
    """Skipped without Chromium, except under CI (`CI=true`), where .ci/run installs it: there it fails."""
    need_chromium()
    shot = run_dir / "viewer.png"
    report = show_recording(run_dir / "recording.rrd", shot)
    print("\n[viewer] ignored:", *report.ignored, sep="\n  ")
    assert report.loaded, "the viewer's picture never settled"
    assert not report.problems, "\n".join(report.problems)
    assert shot.stat().st_size > 50_000, "the screenshot is (nearly) empty"


def test_the_check_sees_an_error_the_viewer_draws_only_on_its_canvas(tmp_path: Path, monkeypatch) -> None:
    """Negative control: a recording without the frame edge makes the 3-D view report "no transform path"
    for every point, on the canvas only (its red "!"), never in the console; the check reports it."""
    need_chromium()
    import common.rerun_log as rl
    from common.viz_style import COMMANDS, SCALAR_STYLES
    from slave_station.robot import IiwaSim
    from teleop.snapshot import ERROR_RGB

    assert all(st.rgb != ERROR_RGB for st in (*COMMANDS.values(), *SCALAR_STYLES.values()))
    log_urdf = rl._Back._log_urdf

    def without_edge(self, urdf_path, joint_names):
        log = self._rec.log
        self._rec.log = lambda entity, *a, **k: (
            None if entity == rl.WORLD_FRAME_ENTITY else log(entity, *a, **k)
        )
        try:
            log_urdf(self, urdf_path, joint_names)
        finally:
            self._rec.log = log

    monkeypatch.setattr(rl._Back, "_log_urdf", without_edge)
    rrd = tmp_path / "no_edge.rrd"
    t0 = 1_800_000_000_000_000_000
    with rl.RunLog("no-edge", "slave", rrd, worker=False) as v:
        v.log_robot_urdf(IiwaSim.URDF_PATH, IiwaSim.JOINT_NAMES)
        v.set_t0_ns(t0)
        for k in range(200):
            v.set_time_ns(t0 + k * 10_000_000)
            v.log_joint_positions([0.3] * 7)
            v.log_position("final", [0.55, 0.05 * math.sin(k / 20), 0.1])
    report = show_recording(rrd)
    assert any("error icon" in p for p in report.problems), (report.error_px, report.problems)


def test_every_station_file_carries_the_blueprint(run_dir: Path) -> None:
    """Each station's file, and the merged one, holds the layout of common.rerun_log.viewer_blueprint,
    so a recording opens on the 3-D scene and the paper-shaped plots, not on the viewer's heuristic grid."""
    import rerun as rr

    views = {"robot and commands", "co-pilot weight W_m", "authority", "measured delays (s)"}
    views |= {f"position {a} (m)" for a in "xyz"} | {f"force {a} (N)" for a in "xyz"}
    for rrd in [*sorted((run_dir / "rerun").glob("*.rrd")), run_dir / "recording.rrd"]:
        reader = rr.chunk.RrdReader(rrd)
        stores = [b for b in reader.blueprints() if b.application_id == "teleop"]
        assert stores, f"{rrd.name}: no blueprint"
        names = set()
        for chunk in reader.stream(store=stores[0]):
            batch = chunk.to_record_batch()
            if "ViewBlueprint:display_name" in batch.schema.names:
                names.update(v[0] for v in batch.column("ViewBlueprint:display_name").to_pylist() if v)
        assert views <= names, (rrd.name, views - names)
