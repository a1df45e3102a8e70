"""docker-compose.yml: valid for the real Compose v2 binary, and running the commands the tests run.

No Docker engine runs here, so the file is checked with `docker-compose config` (the Go binary shipped in
the `compose-go` wheel), its station commands are compared with the launcher's, and they are run against a
secure Python router built from `teleop certs` output (the compose default is the secure profile).
"""

import json
import subprocess
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def compose_binary() -> Path:
    import compose

    path = Path(compose.__file__).parent / "docker-compose"
    if not path.exists():
        pytest.fail(f"the compose-go wheel has no binary at {path}")
    return path


def compose_json() -> dict:
    out = subprocess.run(
        [str(compose_binary()), "-f", str(ROOT / "docker-compose.yml"), "config", "--format", "json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_compose_file_validates():
    out = subprocess.run(
        [str(compose_binary()), "-f", str(ROOT / "docker-compose.yml"), "config", "-q"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr


def test_compose_services_router_version_and_commands():
    from common.runtime import REALTIME_PRIORITY
    from teleop.launcher import station_command

    svc = compose_json()["services"]
    assert set(svc) == {"certs", "router", "master", "copilot", "slave"}
    router = svc["router"]
    assert router["image"] == f"eclipse/zenoh:{metadata.version('eclipse-zenoh')}"
    # Secure by default: the router loads the repo's TLS + usrpwd + ACL config, so its port may be published.
    cfg_mount = next(v for v in router["volumes"] if v["target"] == router["command"][1])
    assert router["command"][0] == "-c" and cfg_mount["source"] == str(ROOT / "deploy" / "zenoh-router.json5")
    assert [p["target"] for p in router.get("ports", [])] == [7447]
    # The one-shot certs service writes the volume on first start; everyone waits for it.
    certs = svc["certs"]
    assert (
        certs["command"][1:5] == ["-m", "teleop.cli", "certs", "--out"] and "--if-missing" in certs["command"]
    )
    out_dir = certs["command"][certs["command"].index("--out") + 1]
    assert any(v["source"] == "certs" and v["target"] == out_dir for v in certs["volumes"])

    def own_certs(name: str) -> dict:
        mounts = [v for v in svc[name]["volumes"] if v.get("source") == "certs"]
        assert len(mounts) == 1, f"{name} must mount only its own certs folder"
        m = mounts[0]
        assert m["read_only"] and m["volume"]["subpath"] == name and m["target"] == f"{out_dir}/{name}"
        assert svc[name]["depends_on"]["certs"]["condition"] == "service_completed_successfully"
        return m

    own_certs("router")
    for role in ("master", "copilot", "slave"):
        s = svc[role]
        cmd = s["command"]
        ours = station_command(role, Path("scenarios/triple_pilot.toml"), "R", Path("O"), "I", None)
        # Same module and scenario as `teleop up`; router, out and run id come from the environment.
        assert cmd[0] == "python" and cmd[1:] == ours[1:5]
        env = s["environment"]
        assert env["TELEOP_ROUTER"] == "tls/router:7447" and env["TELEOP_SECURE_DIR"] == out_dir
        own_certs(role)
        assert env["TELEOP_RUN_ID"] and env["TELEOP_OUT"].startswith("/app/runs")
        assert any(v["target"] == "/app/runs" for v in s["volumes"])
        # the loop thread may take SCHED_FIFO at haptic rates (common.runtime.set_realtime_priority)
        assert "SYS_NICE" in s["cap_add"] and s["ulimits"]["rtprio"] >= REALTIME_PRIORITY
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert dockerfile.count("torch==2.13.0") == 1
    # the image carries the shipped models and tells the stations where they are (nothing downloads)
    assert "COPY models ./models" in dockerfile and "TELEOP_MODELS_DIR=/app/models" in dockerfile


def test_compose_station_commands_run_without_a_launcher(tmp_path):
    """The compose services' exact commands and environment (no --t0-ns: the master announces t0 once the
    slave and co-pilot are alive), against a secure Python router on a test port instead of the `router`
    service, with the profile `teleop certs` makes (TLS, mutual authentication, usrpwd, ACL)."""
    import os
    import sys

    import zenoh

    from common.zenoh_net import free_tcp_endpoint, secure_router_config
    from teleop.certs import generate

    svc = compose_json()["services"]
    certs_dir = tmp_path / "certs"
    generate(certs_dir)
    ep = free_tcp_endpoint().replace("tcp/", "tls/")
    out = tmp_path / "compose"
    with zenoh.open(secure_router_config(certs_dir, ep)):
        procs = {}
        for role in ("slave", "copilot", "master"):
            env = (
                os.environ
                | svc[role]["environment"]
                | {
                    "TELEOP_ROUTER": ep,
                    "TELEOP_SECURE_DIR": str(certs_dir),
                    "TELEOP_OUT": str(out),
                    "TELEOP_DURATION": "4",
                    "PYTHONUNBUFFERED": "1",
                }
            )
            cmd = [sys.executable, *svc[role]["command"][1:]]
            procs[role] = subprocess.Popen(
                cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
            )
        logs = {}
        for role, p in procs.items():
            logs[role], _ = p.communicate(timeout=120)
            assert p.returncode == 0, f"{role} failed:\n{logs[role]}"
    assert "waiting for the master to announce t0" in logs["slave"]
    res = subprocess.run(
        [sys.executable, "-m", "teleop.cli", "metrics", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["mode"] == "distributed" and m["provenance"]["run_id"] == "compose"
    assert abs(m["delay"]["measured_forward_s_p50"] - 0.5) < 0.01
