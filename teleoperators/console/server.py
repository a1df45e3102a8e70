"""The console's web server: a child process of the station that hosts the pilots (Starlette + uvicorn).

`python -m teleoperators.console.server CONFIG.json` serves `GET /pilot/<name>?token=T` (the page) and
`WS /ws/<name>?token=T` (its messages). Each pilot has a token in the printed URL; the WebSocket also
checks the Origin, so no other website open in the pilot's browser can drive the robot. Every frame is
validated (`protocol.parse_frame`) and rate-limited here, in its own process, so a flooding page costs the
station's loop nothing but CPU; an accepted sample goes to the pilot's `SampleSlot`, the view the station
writes to the pilot's `BlobSlot` goes back to the page. One tab per pilot: a second is refused unless it
asks to take over, and the first tab is told. Every message and connection is logged to
`live/<pilot>.events.jsonl`; counts go to `live/<pilot>.counts.json` every second and at exit.
"""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import os
import secrets
import signal
import socket
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from teleoperators.console.protocol import PageEstop, Refused, TokenBucket, parse_frame
from teleoperators.slot import BlobSlot, SampleSlot

log = logging.getLogger("teleoperators.console")

PAGE = Path(__file__).with_name("page.html")
REFUSALS_LOGGED = 200
"""Refused connections and frames logged per pilot (all are counted)."""
REFUSAL_COUNTERS = ("refused_unauthorized", "refused_unauthenticated", "refused_second_tab")
ESTOP_RATE_HZ, ESTOP_BURST = 20.0, 10
"""Stop and reset presses have their own rate limit: a page over the samples' limit can still stop."""
VIEW_POLL_S = 1 / 60
"""How often a connected page's sender looks for a new view."""


@dataclass
class Pilot:
    name: str
    token: str
    slot: SampleSlot
    view: BlobSlot
    hello: dict
    events: object  # a text file
    counts_path: Path
    max_rate_hz: float
    max_burst: int
    counts: Counter = field(default_factory=Counter)
    rejected: Counter = field(default_factory=Counter)
    active: object | None = None  # the WebSocket of the tab that drives
    last_seq: int = -1
    estop_requests: int = 0
    estop_engage: bool = False
    last: tuple = ((0.0, 0.0, 0.0), False, False)  # device, enable, drag of the latest sample
    last_recv_ns: int = 0  # when it arrived: its age is the heartbeat (an e-stop press is none)
    password: str | None = None  # the secure profile: the pilot's credential (HTTP Basic, over TLS)

    def log_event(self, **what) -> None:
        self.events.write(json.dumps({"recv_ns": time.time_ns(), **what}) + "\n")

    def write_slot(self, seq: int, connected: bool) -> None:
        device, enable, drag = self.last
        self.slot.write(
            seq,
            self.last_recv_ns,
            device,
            enable,
            not drag,
            connected,
            self.estop_requests,
            self.estop_engage,
        )

    def write_counts(self) -> None:
        body = {"pilot": self.name, **self.counts, "rejected": dict(self.rejected)}
        tmp = self.counts_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(body, sort_keys=True))
        tmp.replace(self.counts_path)


def build_app(pilots: dict[str, Pilot], origins: set[str], limits: dict):
    """The Starlette app over `pilots` (name → Pilot), accepting WebSockets from `origins` only."""
    from starlette.applications import Starlette
    from starlette.responses import HTMLResponse, PlainTextResponse, Response
    from starlette.routing import Route, WebSocketRoute
    from starlette.websockets import WebSocket, WebSocketDisconnect

    page_html = PAGE.read_text()

    def pilot_for(name: str, token: str | None) -> Pilot | None:
        p = pilots.get(name)
        if p is None or token is None or not secrets.compare_digest(token.encode(), p.token.encode()):
            return None
        return p

    def authenticated(p: Pilot, headers) -> bool:
        """Without the secure profile, the token is the credential; with it, also the pilot's password."""
        if p.password is None:
            return True
        scheme, _, value = headers.get("authorization", "").partition(" ")
        if scheme.lower() != "basic":
            return False
        try:
            user, _, password = base64.b64decode(value, validate=True).decode().partition(":")
        except (ValueError, UnicodeDecodeError):
            return False
        return user == p.name and secrets.compare_digest(password.encode(), p.password.encode())

    def challenge(p: Pilot) -> Response:
        realm = {"WWW-Authenticate": f'Basic realm="teleop console {p.name}", charset="UTF-8"'}
        return PlainTextResponse("unauthorized: this pilot's credential is needed\n", 401, headers=realm)

    async def page(request):
        p = pilot_for(request.path_params["name"], request.query_params.get("token"))
        if p is None:
            return PlainTextResponse("unauthorized: this console needs the URL its station printed\n", 401)
        if not authenticated(p, request.headers):
            refused(p, "refused_unauthenticated", what="page")
            return challenge(p)
        return HTMLResponse(
            page_html, headers={"Cache-Control": "no-store", "Referrer-Policy": "no-referrer"}
        )

    async def send_views(ws: WebSocket, p: Pilot) -> None:
        seen = -1
        while True:
            n, data = p.view.read()
            if n != seen and data:
                seen = n
                await ws.send_text(data.decode())
            await asyncio.sleep(VIEW_POLL_S)

    def refused(p: Pilot, counter: str, **what) -> None:
        """Count a refusal; log the first REFUSALS_LOGGED of each pilot (a stranger cannot fill the disk)."""
        p.counts[counter] += 1
        if sum(p.counts[k] for k in REFUSAL_COUNTERS) <= REFUSALS_LOGGED:
            p.log_event(event=counter, **what)

    async def socket_endpoint(ws: WebSocket):
        name = ws.path_params["name"]
        p = pilot_for(name, ws.query_params.get("token"))
        origin = ws.headers.get("origin")
        if p is None or origin not in origins:
            if name in pilots:
                why = {"origin": str(origin)[:100], "token_ok": p is not None}
                refused(pilots[name], "refused_unauthorized", **why)
            await ws.close(code=1008)  # before accept: the handshake gets HTTP 403
            return
        if not authenticated(p, ws.headers):
            refused(p, "refused_unauthenticated", what="websocket")
            await ws.send_denial_response(challenge(p))  # the handshake gets HTTP 401
            return
        await ws.accept()
        if p.active is not None and ws.query_params.get("takeover") != "1":
            refused(p, "refused_second_tab")
            await ws.send_text(json.dumps({"type": "refused", "reason": "another tab drives this pilot"}))
            await ws.close(code=4001)
            return
        # This tab drives from here on (set before any await, so no third tab slips in between).
        old, p.active = p.active, ws
        p.last_seq = -1  # each tab counts its own messages
        p.write_slot(-1, False)  # released until this tab sends a sample (a take-over never inherits a hold)
        if old is not None:
            p.counts["takeovers"] += 1
            p.log_event(event="taken_over")
        p.counts["connections"] += 1
        p.log_event(event="connected")
        samples = TokenBucket(p.max_rate_hz, p.max_burst)
        stops = TokenBucket(ESTOP_RATE_HZ, ESTOP_BURST)  # never refused for the samples' rate
        sender = None
        try:
            if old is not None:
                try:
                    await old.send_text(json.dumps({"type": "taken_over"}))
                    await old.close(code=4002)
                except Exception:  # the old tab may be gone already
                    pass
            await ws.send_text(json.dumps({"type": "hello", **p.hello}))
            sender = asyncio.create_task(send_views(ws, p))
            while p.active is ws:
                message = await ws.receive()
                if message["type"] == "websocket.disconnect" or p.active is not ws:  # gone, or taken over
                    break
                text = message.get("text")
                if text is None:  # a binary frame
                    p.rejected["malformed"] += 1
                    continue
                bucket = stops if '"estop"' in text[:64] else samples
                if not bucket.take(time.monotonic()):
                    p.rejected["too_fast"] += 1  # counted only: a flood would fill the log
                    continue
                try:
                    msg = parse_frame(
                        text,
                        last_seq=p.last_seq,
                        max_bytes=limits["max_message_bytes"],
                        range_m=limits["device_range_m"],
                    )
                except Refused as exc:
                    p.rejected[exc.reason] += 1
                    if sum(p.rejected.values()) <= REFUSALS_LOGGED:
                        p.log_event(rejected=exc.reason)
                    continue
                if isinstance(msg, PageEstop):
                    p.estop_requests += 1
                    p.estop_engage = msg.engage
                    p.counts["estop_requests"] += 1
                    p.log_event(estop=msg.engage)
                    p.write_slot(p.last_seq, True)
                    continue
                p.last_seq, p.last_recv_ns = msg.seq, time.time_ns()
                p.last = (msg.device_m, msg.enable, msg.drag)
                p.write_slot(msg.seq, True)
                p.counts["accepted"] += 1
                x, y, z = msg.device_m
                p.log_event(seq=msg.seq, t_ms=msg.t_ms, x=x, y=y, z=z, enable=msg.enable, drag=msg.drag)
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            if sender is not None:
                sender.cancel()
            if p.active is ws:  # a closed tab releases its pilot at the station's next tick
                p.active = None
                p.write_slot(p.last_seq, False)
                p.log_event(event="closed")

    async def echo_endpoint(ws: WebSocket):
        """A bare echo for `teleop bench`: what a WebSocket round trip from the same page costs, beside the
        console's path. Needs a pilot's token and the console's Origin, as the console does."""
        token = ws.query_params.get("token") or ""
        owner = [p for p in pilots.values() if secrets.compare_digest(token.encode(), p.token.encode())]
        if not owner or ws.headers.get("origin") not in origins or not authenticated(owner[0], ws.headers):
            await ws.close(code=1008)
            return
        await ws.accept()
        bucket = TokenBucket(owner[0].max_rate_hz, owner[0].max_burst)
        try:
            while True:
                text = await ws.receive_text()
                if bucket.take(time.monotonic()):
                    await ws.send_text(text[:64])
        except (WebSocketDisconnect, RuntimeError):
            pass

    async def no_icon(request):
        return Response(status_code=204)

    routes = [
        Route("/pilot/{name}", page),
        WebSocketRoute("/ws/{name}", socket_endpoint),
        WebSocketRoute("/echo", echo_endpoint),
        Route("/favicon.ico", no_icon),
    ]
    return Starlette(routes=routes)


def _origins(host: str, port: int, scheme: str, names: list[str]) -> set[str]:
    """The console's own origins: the pages it serves, on the names it is reached by (and, under the secure
    profile, those its certificate is valid for)."""
    all_names = {host, "127.0.0.1", "localhost", *names}
    return {f"{scheme}://{n}:{port}" for n in all_names}


async def _housekeeping(server, pilots: dict[str, Pilot], parent_pid: int) -> None:
    """Counts every second; stop when the station that started this process is gone."""
    while not server.should_exit:
        await asyncio.sleep(1.0)
        for p in pilots.values():
            p.events.flush()
            p.write_counts()
        if os.getppid() != parent_pid:
            server.should_exit = True


def main(argv: list[str] | None = None) -> int:
    import uvicorn

    logging.basicConfig(level=logging.INFO, format="%(asctime)s [console] %(levelname)s %(message)s")
    cfg = json.loads(Path((argv or sys.argv[1:])[0]).read_text())
    pilots = {}
    for p in cfg["pilots"]:
        Path(p["events"]).parent.mkdir(parents=True, exist_ok=True)
        pilots[p["name"]] = Pilot(
            name=p["name"],
            token=p["token"],
            slot=SampleSlot(p["slot"]),
            view=BlobSlot(p["view"]),
            hello=p["hello"],
            events=open(p["events"], "a", buffering=1 << 16),  # noqa: SIM115 (closed at exit)
            counts_path=Path(p["counts"]),
            password=p.get("password"),
            max_rate_hz=cfg["max_rate_hz"],
            max_burst=cfg["max_burst"],
        )
    tls = cfg.get("tls")
    scheme = "https" if tls else "http"
    sock = socket.socket(socket.AF_INET6 if ":" in cfg["host"] else socket.AF_INET)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((cfg["host"], cfg["port"]))
    port = sock.getsockname()[1]
    app = build_app(pilots, _origins(cfg["host"], port, scheme, cfg.get("names", [])), cfg)
    kwargs = {}
    if tls:
        kwargs = {"ssl_certfile": tls["cert"], "ssl_keyfile": tls["key"]}
    config = uvicorn.Config(
        app, log_level="warning", ws="websockets", ws_max_size=1 << 16, lifespan="off", **kwargs
    )
    server = uvicorn.Server(config)
    parent = os.getppid()

    async def announce() -> None:  # readiness: printed once the server accepts connections
        while not server.started:
            await asyncio.sleep(0.01)
        print(f"console listening on {scheme}://{cfg['host']}:{port}", flush=True)

    async def serve() -> None:
        tasks = [asyncio.create_task(_housekeeping(server, pilots, parent)), asyncio.create_task(announce())]
        await server.serve(sockets=[sock])
        for task in tasks:
            task.cancel()

    # uvicorn stops on SIGTERM/SIGINT and then raises the signal again under the handler it found: a no-op
    # here, so the counts below are still written (the default handler would end the process first).
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: None)
    try:
        asyncio.run(serve())
    finally:
        for p in pilots.values():
            p.events.close()
            p.write_counts()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
