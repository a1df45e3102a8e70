"""Zenoh session configuration (this module exists for I/O; nothing else in common/ opens Zenoh).

Stations run in `client` mode against a router with multicast scouting and gossip off, so nothing is
discovered by accident; the one-machine default router is a Python session in `router` mode.
"""

from __future__ import annotations

import json
import logging
import socket
import time

log = logging.getLogger(__name__)

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


def _base_config(mode: str):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


def client_config(router: str = DEFAULT_ROUTER):
    """A client session that connects to `router` (e.g. `tcp/127.0.0.1:7447`) and nothing else."""
    conf = _base_config("client")
    conf.insert_json5("connect/endpoints", json.dumps([router]))
    # Keep retrying while the router starts (stations may come up first under compose).
    conf.insert_json5("connect/timeout_ms", "30000")
    return conf


def router_config(listen: str = DEFAULT_ROUTER):
    """A router session listening on `listen`; a Python session in router mode is a real router."""
    conf = _base_config("router")
    conf.insert_json5("listen/endpoints", json.dumps([listen]))
    return conf


def endpoint_host_port(endpoint: str) -> tuple[str, int]:
    """`tcp/127.0.0.1:7447` → ("127.0.0.1", 7447)."""
    try:
        proto, addr = endpoint.split("/", 1)
        host, port = addr.rsplit(":", 1)
        return host.strip("[]"), int(port)
    except ValueError:
        raise ValueError(f"endpoint {endpoint!r} is not of the form proto/host:port") from None


def wait_for_port(endpoint: str, timeout_s: float = 10.0) -> None:
    """Block until something accepts TCP connections on the endpoint, or raise TimeoutError."""
    host, port = endpoint_host_port(endpoint)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"nothing listens on {endpoint} after {timeout_s} s") from None
            time.sleep(0.05)


def free_tcp_endpoint() -> str:
    """A loopback endpoint on a port that is free right now (tests give each run its own port)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"
