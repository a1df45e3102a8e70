"""Zenoh session configuration (this module exists for I/O; nothing else in common/ opens Zenoh).

Stations run in `client` mode against a router with multicast scouting and gossip off, so nothing is
discovered by accident; the one-machine default router is a Python session in `router` mode.
"""

from __future__ import annotations

import json
import logging
import socket
import time
from dataclasses import dataclass
from pathlib import Path

from common import keys

log = logging.getLogger(__name__)

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
SECURE_ROUTER = "tls/127.0.0.1:7447"
"""The one-machine router of the secure profile (`teleop up --secure DIR`)."""


LEASE_MS = 1000
"""Session lease: a station that stops answering (frozen, cut off) is declared gone, and its liveliness
token dropped, within about this long (Zenoh's default is 10 s). Keep-alives go 4 times per lease."""

CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}
"""How a client retries its router (`connect/retry`), first and after the router died: every 0.1 s, backing
off to every 0.5 s, so a restarted router is rejoined within about 0.5 s whatever the outage. Zenoh's
default (1 s doubling to 4 s) took 4.0 s after a router down for 3 s (measured); issue 5 asks for 2 s."""


MAX_MESSAGE_BYTES = 64 * 1024
"""Zenoh's receive cap (`transport/link/rx/max_message_size`, "maximum size of the defragmentation buffer
at receiver end ... fragmented messages that are larger than the configured size will be dropped"; default
1 GiB), in every session and router. Only a message larger than one batch (~48-64 KiB on TCP) is fragmented,
so the cap is set to the batch size: above it nothing is delivered. Our decoders reject anything above
`common.messages.MAX_PAYLOAD_BYTES` (16 KiB) as "oversized" (tests/test_zenoh.py). Shared memory is off
because its transport optimisation hands large payloads over outside the links and so past this cap
(measured: a 200 kB put reached a subscriber whose router and session capped at 20 kB)."""


def _base_config(mode: str):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("transport/link/tx/lease", str(LEASE_MS))
    conf.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES))
    conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


def client_config(router: str = DEFAULT_ROUTER):
    """A client session that connects to `router` (e.g. `tcp/127.0.0.1:7447`) and nothing else."""
    conf = _base_config("client")
    conf.insert_json5("connect/endpoints", json.dumps([router]))
    # Keep retrying while the router starts (stations may come up first under compose).
    conf.insert_json5("connect/timeout_ms", "30000")
    conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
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


def wait_for_port(endpoint: str, timeout_s: float = 10.0, alive=None) -> None:
    """Block until something accepts TCP connections on the endpoint, or raise TimeoutError.

    With `alive` (a `subprocess.Popen` of the listening process) stop waiting as soon as it has exited.
    """
    host, port = endpoint_host_port(endpoint)
    deadline = time.monotonic() + timeout_s
    while True:
        if alive is not None and alive.poll() is not None:
            return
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


# ---------------------------------------------------------------- secure profile (TLS + usrpwd + ACL)
#
# Every deployment beyond one machine: the router listens on `tls/host:port` with mutual TLS (a station must
# show a certificate of the run's CA), user/password authentication (`transport/auth/usrpwd`), and access
# control with `default_permission: "deny"`. Each station is a subject matched by both its certificate's
# common name and its username (= its role), so a stolen password alone or a stolen certificate alone is
# not enough. `teleop certs` writes the files; the layout is `SecureFiles`.

ACL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
"""The message kinds of Zenoh 1.10's `access_control` rules (what the installed zenoh accepts)."""

STATION_ROLES = ("master", "copilot", "slave")


class SecurityConfigError(ValueError):
    """The secure profile cannot be built (missing or unreadable file, wrong endpoint); says which."""


@dataclass(frozen=True)
class SecureFiles:
    """Where one identity's files lie in a certs folder (`teleop certs --out ROOT` writes them)."""

    root: Path
    name: str

    @property
    def dir(self) -> Path:
        return Path(self.root) / self.name

    @property
    def ca(self) -> Path:
        return self.dir / "ca.pem"

    @property
    def cert(self) -> Path:
        return self.dir / "cert.pem"

    @property
    def key(self) -> Path:
        return self.dir / "key.pem"

    @property
    def credentials(self) -> Path:
        """`user:password` of a station."""
        return self.dir / "credentials"

    @property
    def dictionary(self) -> Path:
        """The router's usrpwd dictionary: one `user:password` a line."""
        return self.dir / "usrpwd.txt"


def read_credentials(path: Path) -> tuple[str, str]:
    """(user, password) from a one-line `user:password` file."""
    try:
        text = Path(path).read_text().strip()
    except OSError as exc:
        raise SecurityConfigError(f"cannot read credentials {path}: {exc.strerror}") from None
    user, sep, password = text.partition(":")
    if not sep or not user or not password or "\n" in text:
        raise SecurityConfigError(f"credentials {path} must hold one line `user:password`")
    return user, password


def _require(*paths: Path) -> None:
    for p in paths:
        if not Path(p).is_file():
            raise SecurityConfigError(f"secure profile: {p} is missing (run `teleop certs --out DIR`)")


def _tls_endpoint(endpoint: str) -> str:
    if not endpoint.startswith("tls/"):
        raise SecurityConfigError(f"the secure profile needs a tls/host:port endpoint, not {endpoint!r}")
    endpoint_host_port(endpoint)
    return endpoint


def _any_run(key_fn, *args: str) -> str:
    """A key expression of `common.keys` with the run id chunk replaced by `*` (the ACL holds for any run)."""
    marker = "RUNID"
    key = key_fn(marker, *args)
    prefix = keys.run_root(marker) + "/"
    if not key.startswith(prefix):
        raise ValueError(f"{key!r} does not lie under {prefix!r}")
    return f"{keys.ROOT}/*/{key[len(prefix) :]}"


def acl_table() -> dict[str, dict[str, list[str]]]:
    """Per role: the key expressions it may publish, subscribe to, hold a liveliness token on, and watch.

    A station publishes only its own role's keys (the master also announces t0), declares a liveliness token
    only for its own identity, and subscribes to what its station reads (`common.assembly.station_inputs`).
    """
    alive_all = _any_run(keys.alive_all)
    estop = _any_run(keys.estop)  # any station may raise and must hear the emergency stop
    return {
        "master": {
            "publish": [_any_run(keys.master_commands), _any_run(keys.start), estop],
            "subscribe": [_any_run(keys.slave_states), estop],
            "token": [_any_run(keys.alive, "master", "**")],
            "watch": [alive_all],
        },
        "copilot": {
            "publish": [_any_run(keys.copilot_commands), estop],
            # slave states: a live co-pilot's console shows the robot beside it (LAN, undelayed)
            "subscribe": [_any_run(keys.slave_states), _any_run(keys.start), estop],
            "token": [_any_run(keys.alive, "copilot", "**")],
            "watch": [alive_all],
        },
        "slave": {
            "publish": [_any_run(keys.slave_states), estop],
            "subscribe": [
                _any_run(keys.master_commands),
                _any_run(keys.copilot_commands),
                _any_run(keys.start),
                estop,
            ],
            "token": [_any_run(keys.alive, "slave", "**")],
            "watch": [alive_all],
        },
    }


def acl_config() -> dict:
    """The router's `access_control` section: deny by default, allow per role what `acl_table` lists.

    Rules are checked at the router on both flows: `ingress` (what a station sends to it) and `egress`
    (what it forwards to a station). A publisher also receives (egress) the declarations of matching
    subscribers, and a watcher receives (egress) the tokens it watches and the replies to its history query.
    """
    rules, subjects, policies = [], [], []
    for role, allowed in acl_table().items():
        grants = [
            ("publish", ["put"], "ingress", allowed["publish"]),
            ("publish-interest", ["declare_subscriber"], "egress", allowed["publish"]),
            ("subscribe", ["declare_subscriber"], "ingress", allowed["subscribe"]),
            ("receive", ["put"], "egress", allowed["subscribe"]),
            ("token", ["liveliness_token"], "ingress", allowed["token"]),
            ("watch", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", allowed["watch"]),
            ("watch-receive", ["liveliness_token", "reply"], "egress", allowed["watch"]),
        ]
        ids = []
        for name, messages, flow, key_exprs in grants:
            rule_id = f"{role}-{name}"
            rules.append(
                {
                    "id": rule_id,
                    "permission": "allow",
                    "flows": [flow],
                    "messages": messages,
                    "key_exprs": key_exprs,
                }
            )
            ids.append(rule_id)
        subjects.append({"id": role, "cert_common_names": [role], "usernames": [role]})
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def secure_router_dict(certs_dir: Path | str, listen: str, *, check_files: bool = True) -> dict:
    """The secure router's whole configuration as plain data (also the compose router's json5 file)."""
    ident = SecureFiles(Path(certs_dir), "router")
    if check_files:
        _require(ident.ca, ident.cert, ident.key, ident.dictionary)
    return {
        "mode": "router",
        "listen": {"endpoints": [_tls_endpoint(listen)]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "tx": {"lease": LEASE_MS},
                "rx": {"max_message_size": MAX_MESSAGE_BYTES},
                "tls": {
                    "root_ca_certificate": str(ident.ca),
                    "listen_private_key": str(ident.key),
                    "listen_certificate": str(ident.cert),
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                },
            },
            "auth": {"usrpwd": {"dictionary_file": str(ident.dictionary)}},
            "shared_memory": {"enabled": False},
        },
        "access_control": acl_config(),
    }


def _from_dict(d: dict):
    import zenoh

    try:
        return zenoh.Config.from_json5(json.dumps(d))
    except zenoh.ZError as exc:
        raise SecurityConfigError(f"zenoh rejects the secure configuration: {exc}") from None


def secure_router_config(certs_dir: Path | str, listen: str):
    """A router on `listen` (tls/host:port) enforcing mutual TLS, usrpwd and the ACL, from a certs folder."""
    return _from_dict(secure_router_dict(certs_dir, listen))


def secure_client_config(certs_dir: Path | str, role: str, router: str, *, connect_timeout_ms: int = 30000):
    """A station `role` connecting to `router` (tls/host:port) with its certificate and credentials."""
    if role not in STATION_ROLES:
        raise SecurityConfigError(f"unknown station role {role!r}; expected one of {STATION_ROLES}")
    ident = SecureFiles(Path(certs_dir), role)
    _require(ident.ca, ident.cert, ident.key, ident.credentials)
    user, password = read_credentials(ident.credentials)
    return _from_dict(
        {
            "mode": "client",
            "connect": {
                "endpoints": [_tls_endpoint(router)],
                "timeout_ms": connect_timeout_ms,
                "retry": CONNECT_RETRY,
            },
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {
                "link": {
                    "tx": {"lease": LEASE_MS},
                    "rx": {"max_message_size": MAX_MESSAGE_BYTES},
                    "tls": {
                        "root_ca_certificate": str(ident.ca),
                        "connect_private_key": str(ident.key),
                        "connect_certificate": str(ident.cert),
                        "enable_mtls": True,
                        "verify_name_on_connect": True,
                    },
                },
                "auth": {"usrpwd": {"user": user, "password": password}},
                "shared_memory": {"enabled": False},
            },
        }
    )
