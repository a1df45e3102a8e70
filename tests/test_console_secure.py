"""The console under the secure profile: HTTPS with the run's CA, a credential per pilot, and off loopback
only that way.

The console's server runs as it does in a station (`ConsoleDriver`), for one pilot, on this machine's
non-loopback address when it has one. Chromium is made to trust the run's CA through its own certificate
store (an NSS database in a scratch HOME, written with certutil); nothing ignores certificate errors, and a
browser without the CA is refused by its own verification (the negative control).
"""

from __future__ import annotations

import base64
import os
import shutil
import ssl
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from harness import STRICT, need_chromium

from teleop.certs import console_files, generate, read_console_pilots
from teleop.snapshot import chromium_path
from teleoperators.console.config import ConsoleConfig
from teleoperators.console.driver import ConsoleDriver, ConsoleError
from teleoperators.live import LiveOperator, MappingConfig

MAPPING = MappingConfig(1.0, (0.25, -0.4, 0.18), (0.85, 0.4, 0.7), 0.25, 0.01)


def _lan_address() -> str:
    """This machine's first non-loopback IPv4 address, else 127.0.0.1."""
    out = subprocess.run(["hostname", "-I"], capture_output=True, text=True, check=False).stdout.split()
    return next((a for a in out if "." in a and not a.startswith("127.")), "127.0.0.1")


def _need_certutil() -> None:
    if shutil.which("certutil") is None:
        reason = "needs certutil (apt-get install libnss3-tools; .ci/run installs it)"
        if STRICT:
            pytest.fail(f"CI: {reason}")
        pytest.skip(reason)


def _hello() -> dict:
    return {"path_m": None, "workspace_min_m": [0.25, -0.4, 0.18], "workspace_max_m": [0.85, 0.4, 0.7],
            "start_m": [0.55, 0.0, 0.3], "view_center_m": [0.55, 0.0], "view_half_width_m": 0.2,
            "scale": 1.0, "heartbeat_timeout_ms": 100.0}  # fmt: skip


@pytest.fixture(scope="module")
def secure_console(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("secure-console")
    host = _lan_address()
    generate(tmp / "certs", console_hosts=("localhost", "127.0.0.1", host), console_pilots=("master_1",))
    files = console_files(tmp / "certs")
    tls = {"cert": str(files["cert"]), "key": str(files["key"])}
    password = read_console_pilots(files["pilots"])["master_1"]
    op = LiveOperator("master_1", MAPPING, (0.55, 0.0, 0.3))
    cfg = ConsoleConfig(host=host, port=0)
    names, hello = ("localhost", "127.0.0.1", host), {"master_1": _hello()}
    driver = ConsoleDriver(
        [op], cfg, tmp / "run", hello, tls=tls, passwords={"master_1": password}, tls_names=names
    )
    url = driver.start()["master_1"]
    try:
        yield {
            "driver": driver,
            "url": url,
            "password": password,
            "ca": files["ca"],
            "host": host,
            "tmp": tmp,
        }
    finally:
        driver.close()


def test_off_loopback_without_the_secure_profile_does_not_start(tmp_path) -> None:
    op = LiveOperator("master_1", MAPPING, (0.55, 0.0, 0.3))
    with pytest.raises(ConsoleError, match="secure profile"):
        ConsoleDriver([op], ConsoleConfig(host="0.0.0.0", port=0), tmp_path, {"master_1": _hello()})


def test_https_verified_by_the_run_ca_and_the_pilot_credential_is_required(secure_console) -> None:
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    url, ca = secure_console["url"], secure_console["ca"]
    assert url.startswith(f"https://{secure_console['host']}:")
    context = ssl.create_default_context(cafile=str(ca))  # verifies the chain and the host name

    def get(password: str | None) -> int:
        req = urllib.request.Request(url)
        if password is not None:
            req.add_header(
                "Authorization", "Basic " + base64.b64encode(f"master_1:{password}".encode()).decode()
            )
        try:
            return urllib.request.urlopen(req, context=context, timeout=10).status
        except urllib.error.HTTPError as exc:
            assert exc.code != 401 or "Basic" in exc.headers["WWW-Authenticate"]
            return exc.code

    assert [get(None), get("wrong"), get(secure_console["password"])] == [401, 401, 200]
    with pytest.raises(urllib.error.URLError, match="CERTIFICATE_VERIFY_FAILED"):  # without the run's CA
        urllib.request.urlopen(url, context=ssl.create_default_context(), timeout=10)
    base = url.split("/pilot/")[0]
    ws = base.replace("https", "wss") + "/ws/master_1?token=" + url.split("token=")[1]
    with pytest.raises(InvalidStatus) as exc:
        with connect(ws, origin=base, ssl=context, open_timeout=10):
            pass
    assert exc.value.response.status_code == 401
    assert secure_console["driver"].latest("master_1").seq == -1  # nothing reached the station


def _browser_home(tmp: Path, ca: Path | None) -> Path:
    """A scratch HOME whose NSS database (Chromium's certificate store on Linux) trusts `ca`."""
    home = tmp / ("home-ca" if ca else "home-empty")
    db = home / ".pki" / "nssdb"
    db.mkdir(parents=True)
    subprocess.run(["certutil", "-N", "-d", f"sql:{db}", "--empty-password"], check=True)
    if ca is not None:
        add = ["certutil", "-A", "-d", f"sql:{db}", "-n", "teleop-run-ca", "-t", "C,,", "-i", str(ca)]
        subprocess.run(add, check=True)
    return home


def test_a_browser_trusting_the_run_ca_drives_with_its_credential_and_not_without(secure_console) -> None:
    need_chromium()
    _need_certutil()
    from playwright.sync_api import Error, sync_playwright

    url, tmp = secure_console["url"], secure_console["tmp"]
    driver = secure_console["driver"]
    with sync_playwright() as p:
        env = os.environ | {"HOME": str(_browser_home(tmp, None))}
        untrusting = p.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox"], env=env)
        with pytest.raises(Error, match="ERR_CERT_AUTHORITY_INVALID"):
            untrusting.new_page().goto(url)
        untrusting.close()
        env = os.environ | {"HOME": str(_browser_home(tmp, secure_console["ca"]))}
        browser = p.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox"], env=env)
        anonymous = browser.new_page()  # no credential: the server's 401 challenge, and the page never loads
        with pytest.raises(Error, match="ERR_INVALID_AUTH_CREDENTIALS"):
            anonymous.goto(url)
        anonymous.close()
        assert driver.latest("master_1").seq == -1
        pilot = browser.new_context(
            http_credentials={"username": "master_1", "password": secure_console["password"]}
        )
        page = pilot.new_page()
        response = page.goto(url)
        assert response.status == 200
        assert response.security_details()["issuer"] == "teleop-ca"
        page.wait_for_function("window.teleopConsole.status === 'connected'", timeout=30_000)
        page.keyboard.down("Space")
        page.wait_for_function("window.teleopConsole.sent > 5", timeout=30_000)
        reading = driver.latest("master_1")
        assert reading.seq >= 0 and reading.enable and reading.connected
        browser.close()
    events = tmp / "run" / "live" / "master_1.events.jsonl"  # flushed once a second
    deadline = time.monotonic() + 30
    while '"event": "refused_unauthenticated", "what": "page"' not in events.read_text():
        assert time.monotonic() < deadline, "the anonymous browser's 401 is not in the event log"
        time.sleep(0.1)


def test_every_bad_frame_through_the_real_server_is_counted_by_reason_and_never_handed_over(tmp_path) -> None:
    """Through a running console (loopback, plain): one frame of each kind of wrong, then a burst beyond the
    rate limit; the station's slot only ever holds the good samples, and the counts name every reason."""
    import json as _json
    import math

    from websockets.sync.client import connect

    op = LiveOperator("master_1", MAPPING, (0.55, 0.0, 0.3))
    driver = ConsoleDriver([op], ConsoleConfig(port=0), tmp_path, {"master_1": _hello()})
    url = driver.start()["master_1"]
    base, token = url.split("/pilot/")[0], url.split("token=")[1]

    def frame(seq, **over) -> str:
        msg = {"type": "sample", "seq": seq, "t_ms": 0.0, "x": 0.1, "y": 0.2, "z": 0.0, "enable": True}
        msg |= {"drag": True} | over
        return _json.dumps(msg)

    bad = {
        "oversized": "x" * 600,
        "malformed": "{not json",
        "non_finite": frame(7, x=math.nan),
        "out_of_range": frame(8, y=1e308),
    }
    huge = frame(9).replace('"x": 0.1', '"x": ' + "9" * 400)  # an integer no float holds
    try:
        with connect(base.replace("http", "ws") + f"/ws/master_1?token={token}", origin=base) as ws:
            ws.send(frame(5))
            for text in bad.values():
                ws.send(text)
            ws.send(frame(4))  # out of order after 5
            ws.send(huge)
            ws.send(b"\x00binary")  # not a text frame
            deadline = time.monotonic() + 30
            while driver.latest("master_1").seq != 5:
                assert time.monotonic() < deadline
                time.sleep(0.01)
            for k in range(400):  # far beyond the burst: most are refused as too fast
                ws.send(frame(100 + k, x=0.3))
            ws.send('{"type": "estop", "engage": true}')  # a stop is never refused for the samples' rate
            deadline = time.monotonic() + 30
            while not driver.latest("master_1").estop_requests:
                assert time.monotonic() < deadline, "the stop was refused"
                time.sleep(0.01)
            assert driver.latest("master_1").estop_engage
        deadline = time.monotonic() + 30
        while (reading := driver.latest("master_1")).connected:  # the server saw the socket close
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert reading.device_m == (0.3, 0.2, 0.0) and reading.seq >= 100  # the last good sample
    finally:
        driver.close()
    counts = driver.counts()["master_1"]
    rejected = counts["rejected"]
    expected = {"oversized": 1, "malformed": 2, "non_finite": 1, "out_of_range": 2}
    assert {k: rejected.get(k) for k in bad} == expected  # + the binary frame, + the huge integer
    assert rejected["out_of_order"] == 1
    assert rejected["too_fast"] >= 300 and counts["accepted"] == 1 + (400 - rejected["too_fast"])
