"""The secure profile (issue 5, test 6): a real router (`python -m teleop.router --secure DIR`) on its own
port, certificates from `teleop certs` in tmp_path, client sessions in this process.

"Refused" is observed on both sides: `zenoh.open` raises ZError once its connect timeout (1 s here) passes
without a session, and the router's log names the reason. "0 delivered" is measured beside a positive control
on the same sessions: the allowed stream must arrive in full before the forbidden count is read.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from common import keys
from common.zenoh_net import (
    ACL_MESSAGES,
    SecureFiles,
    acl_config,
    acl_table,
    free_tcp_endpoint,
    read_credentials,
    secure_client_config,
    secure_router_dict,
    wait_for_port,
)
from teleop.certs import generate, is_complete

ROOT = Path(__file__).resolve().parent.parent
RUN = "sectest"
TIMEOUT_MS = 1000
N_MSGS = 20


@pytest.fixture(scope="module")
def profile(tmp_path_factory):
    """A good certs folder and a rogue one (another CA, same names)."""
    base = tmp_path_factory.mktemp("certs")
    generate(base / "good")
    generate(base / "rogue")
    return base / "good", base / "rogue"


@pytest.fixture(scope="module")
def router(profile, tmp_path_factory):
    """`python -m teleop.router --secure good` on a free port; yields (endpoint, log path)."""
    good, _ = profile
    ep = free_tcp_endpoint().replace("tcp/", "tls/")
    log_path = tmp_path_factory.mktemp("router") / "router.log"
    with open(log_path, "w") as log_file:
        proc = subprocess.Popen(
            [sys.executable, "-m", "teleop.router", "--secure", str(good), "--listen", ep],
            cwd=ROOT,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            env=os.environ | {"NO_COLOR": "1"},
        )
        try:
            wait_for_port(ep, timeout_s=15.0, alive=proc)
            assert proc.poll() is None, log_path.read_text()
            yield ep, log_path
        finally:
            proc.terminate()
            proc.wait(timeout=10)


def station(profile_dir: Path, role: str, ep: str):
    return secure_client_config(profile_dir, role, ep, connect_timeout_ms=TIMEOUT_MS)


def _counter():
    n = [0]
    lock = threading.Lock()

    def on_sample(_sample) -> None:
        with lock:
            n[0] += 1

    return n, on_sample


def _wait(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


# ---------------------------------------------------------------- certs and config (no network)


def check_secret_modes(root: Path) -> None:
    """Every file `teleop certs` wrote is a known one, and each key and credential is mode 0600."""
    from teleop.certs import console_files

    ids = [SecureFiles(root, n) for n in ("master", "copilot", "slave", "router")]
    console = console_files(root)  # the live console's identity and its pilots' credentials
    public = {p for f in ids for p in (f.ca, f.cert)} | {console["ca"], console["cert"]}
    secret = {f.key for f in ids} | {f.credentials for f in ids[:3]} | {ids[3].dictionary}
    secret |= {console["key"], console["pilots"]}
    assert {p for p in root.rglob("*") if p.is_file()} == public | secret
    loose = {str(p.relative_to(root)): oct(stat.S_IMODE(p.stat().st_mode)) for p in secret}
    assert {k: v for k, v in loose.items() if v != "0o600"} == {}


def test_certs_layout_identities_and_permissions(profile, tmp_path):
    good, rogue = profile
    assert is_complete(good)
    ca = x509.load_pem_x509_certificate(SecureFiles(good, "router").ca.read_bytes())
    for name in ("master", "copilot", "slave", "router"):
        f = SecureFiles(good, name)
        cert = x509.load_pem_x509_certificate(f.cert.read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        cert.verify_directly_issued_by(ca)
        assert f.ca.read_bytes() == SecureFiles(good, "router").ca.read_bytes()
        if name == "router":
            san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            assert {"router", "localhost"} <= set(san.get_values_for_type(x509.DNSName))
            assert "127.0.0.1" in {str(ip) for ip in san.get_values_for_type(x509.IPAddress)}
    rogue_cert = x509.load_pem_x509_certificate(SecureFiles(rogue, "master").cert.read_bytes())
    with pytest.raises(Exception):  # noqa: B017 (cryptography raises InvalidSignature or ValueError)
        rogue_cert.verify_directly_issued_by(ca)
    # The router's dictionary holds exactly each station's own credentials; no CA key is written.
    dictionary = SecureFiles(good, "router").dictionary.read_text().split()
    assert sorted(dictionary) == sorted(
        ":".join(read_credentials(SecureFiles(good, r).credentials)) for r in ("master", "copilot", "slave")
    )
    assert not [p for p in good.rglob("*") if "ca" in p.name and p.name != "ca.pem"]
    # `teleop certs`: refuses to overwrite, keeps with --if-missing (compose's first-start service).
    from teleop.cli import main

    out = tmp_path / "c"
    assert main(["certs", "--out", str(out)]) == 0 and is_complete(out)
    check_secret_modes(good)
    check_secret_modes(out)
    before = SecureFiles(out, "master").cert.read_bytes()
    assert main(["certs", "--out", str(out)]) == 2
    assert main(["certs", "--out", str(out), "--if-missing"]) == 0
    assert SecureFiles(out, "master").cert.read_bytes() == before
    SecureFiles(out, "slave").credentials.chmod(0o644)  # --force rewrites every file, private again
    assert main(["certs", "--out", str(out), "--force"]) == 0
    assert SecureFiles(out, "master").cert.read_bytes() != before
    check_secret_modes(out)


def test_acl_is_deny_by_default_and_each_role_publishes_only_its_keys():
    acl = acl_config()
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in acl["rules"])
    assert {m for r in acl["rules"] for m in r["messages"]} <= set(ACL_MESSAGES)
    rules = {r["id"]: r for r in acl["rules"]}
    for role, allowed in acl_table().items():
        pub = rules[f"{role}-publish"]
        assert pub["key_exprs"] == allowed["publish"]
        assert pub["messages"] == ["put"] and pub["flows"] == ["ingress"]
        for k in pub["key_exprs"]:
            # its own role's keys only, plus the t0 announcement (master) and the shared emergency stop
            assert f"/{role}/" in k or (role == "master" and k == "teleop/*/t0") or k == "teleop/*/estop", k
        assert rules[f"{role}-token"]["key_exprs"] == [f"teleop/*/alive/{role}/**"]
        policy = next(p for p in acl["policies"] if p["subjects"] == [role])
        assert set(policy["rules"]) == {r for r in rules if r.startswith(f"{role}-")}
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert all(s["cert_common_names"] == [i] and s["usernames"] == [i] for i, s in subjects.items())
    # The installed zenoh accepts it (it rejects unknown message kinds or fields).
    zenoh.Config.from_json5(json.dumps({"access_control": acl}))


def test_compose_router_config_file_is_the_generated_one():
    text = (ROOT / "deploy" / "zenoh-router.json5").read_text()
    body = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("//"))
    assert json.loads(body) == secure_router_dict("/certs", "tls/[::]:7447", check_files=False)
    zenoh.Config.from_json5(body)


# ---------------------------------------------------------------- live router


def test_valid_station_connects_and_a_message_passes(profile, router):
    good, _ = profile
    ep, _log = router
    t = time.monotonic()
    with zenoh.open(station(good, "slave", ep)) as slave, zenoh.open(station(good, "master", ep)) as master:
        connect_s = time.monotonic() - t
        n, on_sample = _counter()
        sub = slave.declare_subscriber(keys.master_commands(RUN), on_sample)
        pub = master.declare_publisher(keys.master_command(RUN))
        time.sleep(0.3)
        t = time.monotonic()
        for _ in range(N_MSGS):
            pub.put(b"cmd")
        assert _wait(lambda: n[0] == N_MSGS, 5.0), f"{n[0]} of {N_MSGS} arrived"
        print(
            f"\nsecurity: valid master+slave connected in {connect_s:.3f} s; {n[0]}/{N_MSGS} delivered in "
            f"{time.monotonic() - t:.3f} s over TLS"
        )
        sub.undeclare()


def _no_cert(conf, good, rogue):
    # A plain TLS client: it verifies the router but shows no certificate of its own.
    conf.insert_json5("transport/link/tls/enable_mtls", "false")
    conf.insert_json5("transport/link/tls/connect_private_key", "null")
    conf.insert_json5("transport/link/tls/connect_certificate", "null")


def _rogue_ca(conf, good, rogue):
    # A certificate with the right CN but signed by another CA (the station still trusts the real router).
    r = SecureFiles(rogue, "master")
    conf.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(r.key)))
    conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(r.cert)))


def _wrong_password(conf, good, rogue):
    conf.insert_json5("transport/auth/usrpwd/password", json.dumps("not-the-password"))


def _no_credentials(conf, good, rogue):
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": None, "password": None}))


@pytest.mark.parametrize(
    "case, tamper, router_says",
    [
        ("no certificate", _no_cert, "peer sent no certificates"),
        ("rogue CA", _rogue_ca, "invalid peer certificate"),
        ("wrong password", _wrong_password, None),
        ("no credentials", _no_credentials, None),
    ],
)
def test_refused(profile, router, case, tamper, router_says):
    good, rogue = profile
    ep, log_path = router
    conf = station(good, "master", ep)
    tamper(conf, good, rogue)
    offset = log_path.stat().st_size
    t = time.monotonic()
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(conf)
    refused_s = time.monotonic() - t
    if router_says is not None:  # TLS refusals are logged by the router; usrpwd ones close the handshake
        assert _wait(lambda: router_says in log_path.read_text()[offset:], 2.0), log_path.read_text()[offset:]
    print(
        f"\nsecurity: {case} → zenoh.open raised after {refused_s:.2f} s (timeout {TIMEOUT_MS} ms)"
        + (f"; router: {router_says!r}" if router_says else "")
    )
    # The same router still serves a valid station (the refusal came from the tampering, not the setup).
    with zenoh.open(station(good, "master", ep)):
        pass


def test_copilot_cannot_publish_master_commands_or_fake_a_master_token(profile, router):
    good, _ = profile
    ep, _log = router
    with (
        zenoh.open(station(good, "slave", ep)) as slave,
        zenoh.open(station(good, "copilot", ep)) as copilot,
    ):
        forged, on_forged = _counter()
        own, on_own = _counter()
        tokens: list[str] = []
        subs = [
            slave.declare_subscriber(keys.master_commands(RUN), on_forged),
            slave.declare_subscriber(keys.copilot_commands(RUN), on_own),
            slave.liveliness().declare_subscriber(
                keys.alive_all(RUN), lambda s: tokens.append(str(s.key_expr)), history=True
            ),
        ]
        forged_pub = copilot.declare_publisher(keys.master_command(RUN))  # the master's key
        own_pub = copilot.declare_publisher(keys.copilot_command(RUN))
        fake = copilot.liveliness().declare_token(keys.alive(RUN, "master", "master"))
        real = copilot.liveliness().declare_token(keys.alive(RUN, "copilot", "copilot"))
        time.sleep(0.3)
        for _ in range(N_MSGS):
            forged_pub.put(b"forged")
            copilot.put(keys.master_command(RUN), b"forged")
            own_pub.put(b"own")
        assert _wait(lambda: own[0] == N_MSGS, 5.0), f"own key: {own[0]} of {N_MSGS} arrived"
        assert _wait(lambda: keys.alive(RUN, "copilot", "copilot") in tokens, 2.0), tokens
        time.sleep(0.3)  # what the router would forward has had time to arrive
        assert forged[0] == 0
        assert keys.alive(RUN, "master", "master") not in tokens
        print(
            f"\nsecurity: co-pilot on the master key → {forged[0]} of {2 * N_MSGS} delivered "
            f"(own key {own[0]}/{N_MSGS}); fake master token seen by the slave: "
            f"{keys.alive(RUN, 'master', 'master') in tokens}"
        )
        fake.undeclare()
        real.undeclare()
        for s in subs:
            s.undeclare()


def test_identity_needs_both_certificate_and_password_of_one_role(profile, router):
    """A master certificate with the co-pilot's password matches no subject: nothing it sends passes."""
    good, _ = profile
    ep, _log = router
    conf = station(good, "master", ep)
    user, password = read_credentials(SecureFiles(good, "copilot").credentials)
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    with (
        zenoh.open(station(good, "slave", ep)) as slave,
        zenoh.open(station(good, "master", ep)) as master,
        zenoh.open(conf) as mixed,
    ):
        n, on_sample = _counter()
        sub = slave.declare_subscriber(keys.master_commands(RUN), on_sample)
        time.sleep(0.3)
        # Positive control: the real master's messages on the same key reach the slave through this router.
        for _ in range(N_MSGS):
            master.put(keys.master_command(RUN), b"ok")
        assert _wait(lambda: n[0] == N_MSGS, 5.0), f"real master: {n[0]} of {N_MSGS} arrived"
        for _ in range(N_MSGS):
            mixed.put(keys.master_command(RUN), b"x")
        time.sleep(0.6)  # what the router would forward has had time to arrive
        assert n[0] == N_MSGS, f"{n[0] - N_MSGS} messages of the mixed identity were delivered"
        sub.undeclare()


def test_station_with_a_broken_secure_profile_exits_with_the_reason(tmp_path):
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "copilot_station",
            "--scenario",
            "scenarios/triple_pilot.toml",
            "--secure",
            str(tmp_path / "missing"),
            "--router",
            "tls/127.0.0.1:9",
            "--out",
            str(tmp_path / "out"),
            "--no-rerun",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode != 0
    assert "copilot/ca.pem is missing" in res.stderr, res.stderr


def test_estop_is_confirmed_for_the_master_role_and_unconfirmed_for_others(profile, router):
    """Under the ACL the master and the co-pilot (for a live co-pilot's console) may read slave states:
    `teleop estop --as master --secure` and `--as copilot` are confirmed by the slave's state, `--as slave`
    is heard (it may publish the stop) but cannot confirm."""
    from test_zenoh import stand_in_slave

    from teleop.estop import Outcome, send_estop

    good, _ = profile
    ep, _log = router
    with zenoh.open(station(good, "slave", ep)) as slave, stand_in_slave(slave, RUN) as (got, _):
        master = send_estop(ep, RUN, engaged=True, role="master", secure_dir=str(good))
        copilot = send_estop(ep, RUN, engaged=True, role="copilot", secure_dir=str(good))
        as_slave = send_estop(ep, RUN, engaged=True, role="slave", secure_dir=str(good))
    assert master == (Outcome.CONFIRMED, "slave") and copilot == (Outcome.CONFIRMED, "slave")
    assert as_slave == (Outcome.UNCONFIRMED, None)
    assert [m.station for m in got] == ["master"] * 3 + ["copilot"] * 3 + ["slave"] * 3
