"""An HAProxy configuration for several ``uvicorn ht_service:app`` replicas (docs/serving.md,
*Scale-out*).

What it sets up, and why:

- **Robot affinity**: ``balance hdr(X-HT-Robot)`` with ``hash-type consistent``. The streaming
  client sends ``X-HT-Robot`` on every WebSocket upgrade (its robot id, or a random id fixed for
  the client's lifetime), so a robot's session and all its reconnects hash to the same replica
  while that replica is up, with no state in the proxy: two HAProxy instances with the same
  server list route a robot alike. Consistent hashing moves only the robots of a replica that
  goes down (or comes back), not everyone's. A request without the header is balanced round
  robin (HAProxy's documented fallback for ``hdr``).
- **Health checks** on ``GET /readyz`` (``option httpchk``): a replica that is loading its
  bundle, failed to load it, or died is taken out; ``on-marked-down shutdown-sessions`` closes
  the tunnels of a replica that hangs without closing them, so its robots reconnect elsewhere.
- **Failover**: ``retries`` with ``option redispatch 1``: when the hashed replica refuses the
  connection (it died and its health check has not failed yet), every retry goes to another
  server at once. With the default (redispatch on the last retry only) a robot waited 2 s for
  a 502, because HAProxy pauses min(``timeout connect``, 1 s) before retrying the same server.
- **The robot's address**: ``option forwardfor`` passes it in ``X-Forwarded-For``, which
  uvicorn believes from 127.0.0.1 (its ``--forwarded-allow-ips`` default; set it, or
  ``FORWARDED_ALLOW_IPS``, to the proxy's address when the proxy runs on another machine), so a
  replica's loopback-only rule and per-address pending limits see the robot, not the proxy.
- **WebSocket timeouts**: ``timeout tunnel`` governs an upgraded connection; the client's
  keepalive pings (1 s) keep it busy, so the tunnel timeout only ends sessions that went silent.

HAProxy's documentation (configuration manual, sections 4.2 ``balance``, ``hash-type``,
``option httpchk``, ``http-check send``, ``timeout tunnel``, ``option redispatch``, and 5.2
``on-marked-down``): https://docs.haproxy.org/2.6/configuration.html
"""

from __future__ import annotations

import ipaddress
import re
import socket
from dataclasses import dataclass
from pathlib import Path

from client.contract import AFFINITY_HEADER  # the header the streaming client names its robot in

__all__ = ["AFFINITY_HEADER", "HAProxyOptions", "parse_replicas", "render_config", "server_status"]

_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_HOST = re.compile(r"^[A-Za-z0-9.-]{1,253}$")
_ENV = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")


@dataclass(frozen=True)
class Replica:
    name: str
    host: str
    port: int

    @property
    def address(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"


@dataclass(frozen=True)
class HAProxyOptions:
    bind: str = "127.0.0.1:8080"
    check_interval_ms: int = 500
    fall: int = 2
    rise: int = 2
    connect_timeout_ms: int = 1000
    tunnel_timeout_s: int = 3600
    http_timeout_s: int = 60
    retries: int = 3
    token_env: str | None = None  # the environment variable holding the servers' HT_TOKEN
    stats_socket: str | None = None
    maxconn: int = 4096


def _port(text: str, what: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        raise ValueError(f"{what}: port must be 1..65535, got {text!r}")
    return int(text)


def _split_host_port(item: str, what: str) -> tuple[str, int]:
    if item.startswith("["):  # [v6]:port
        host, sep, rest = item[1:].partition("]:")
        if not sep:
            raise ValueError(f"{what}: expected [ipv6]:port, got {item!r}")
        ipaddress.IPv6Address(host)
        return host, _port(rest, what)
    host, sep, port = item.rpartition(":")
    if not sep or not host:
        raise ValueError(f"{what}: expected host:port, got {item!r}")
    if not _HOST.match(host):
        raise ValueError(f"{what}: bad host {host!r}")
    return host, _port(port, what)


def parse_replicas(spec: str | list[str]) -> list[Replica]:
    """``host:port,host:port`` (or a list of them), each optionally ``name=host:port``."""
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out: list[Replica] = []
    for i, raw in enumerate(x.strip() for x in items):
        if not raw:
            continue
        name, sep, addr = raw.partition("=")
        if not sep:
            name, addr = f"replica{i}", raw
        if not _NAME.match(name):
            raise ValueError(f"replica {raw!r}: name must be 1-64 of [A-Za-z0-9_.-]")
        host, port = _split_host_port(addr, f"replica {raw!r}")
        out.append(Replica(name, host, port))
    if not out:
        raise ValueError("no replicas given (expected host:port,host:port,...)")
    names = [r.name for r in out]
    if len(set(names)) != len(names):
        raise ValueError(f"replica names must be unique, got {names}")
    addrs = [r.address for r in out]
    if len(set(addrs)) != len(addrs):
        raise ValueError(f"a replica address is listed twice: {addrs}")
    return out


def render_config(replicas: list[Replica], options: HAProxyOptions | None = None) -> str:
    """The haproxy.cfg text (HAProxy 2.6 or newer, Debian 12's package)."""
    o = options or HAProxyOptions()
    if not replicas:
        raise ValueError("no replicas given")
    _split_host_port(o.bind, "bind")
    for field, low in (
        ("check_interval_ms", 50),
        ("fall", 1),
        ("rise", 1),
        ("connect_timeout_ms", 50),
        ("tunnel_timeout_s", 1),
        ("http_timeout_s", 1),
        ("maxconn", 1),
    ):
        if int(getattr(o, field)) < low:
            raise ValueError(f"{field} must be at least {low}, got {getattr(o, field)}")
    if not 0 <= o.retries <= 10:
        raise ValueError(f"retries must be 0..10, got {o.retries}")
    if o.token_env is not None and not _ENV.match(o.token_env):
        raise ValueError(f"token_env must be an environment variable name, got {o.token_env!r}")
    if o.stats_socket is not None and (not o.stats_socket.startswith("/") or " " in o.stats_socket):
        raise ValueError(
            f"stats_socket must be an absolute path without spaces: {o.stats_socket!r}"
        )

    check = "    http-check send meth GET uri /readyz ver HTTP/1.1 hdr Host ht-replica"
    if o.token_env:
        # HAProxy expands "${VAR}" inside double quotes when it reads the file: the token stays
        # in the proxy's environment, out of the file.
        check += f' hdr Authorization "Bearer ${{{o.token_env}}}"'
    lines = [
        "# generated by `ht serve haproxy-config` (docs/serving.md, Scale-out)",
        "global",
        f"    maxconn {o.maxconn}",
    ]
    if o.stats_socket:
        lines.append(f"    stats socket {o.stats_socket} mode 600 level user")
    lines += [
        "",
        "defaults",
        "    mode http",
        "    option http-keep-alive",
        f"    timeout connect {o.connect_timeout_ms}ms",
        f"    timeout client {o.http_timeout_s}s",
        f"    timeout server {o.http_timeout_s}s",
        "    timeout http-request 10s",
        f"    timeout tunnel {o.tunnel_timeout_s}s",
        "    timeout client-fin 5s",
        f"    retries {o.retries}",
        # every retry goes to another server (the last only, by default: a second later, as
        # HAProxy waits min(timeout connect, 1 s) before retrying the same server)
        "    option redispatch 1",
        "    retry-on conn-failure",  # only what never reached a replica is retried
        "",
        "frontend ht",
        f"    bind {o.bind}",
        # the robot's address for the replica (uvicorn trusts it from 127.0.0.1 by default):
        # its loopback-only rule and per-address limits then see the robot, not the proxy
        "    option forwardfor",
        "    default_backend ht_replicas",
        "",
        "backend ht_replicas",
        f"    balance hdr({AFFINITY_HEADER})",
        "    hash-type consistent",
        "    option httpchk",
        check,
        "    http-check expect status 200",
        f"    default-server inter {o.check_interval_ms}ms fastinter "
        f"{max(50, o.check_interval_ms // 2)}ms downinter {o.check_interval_ms}ms "
        f"fall {o.fall} rise {o.rise} on-marked-down shutdown-sessions",
    ]
    lines += [f"    server {r.name} {r.address} check" for r in replicas]
    return "\n".join(lines) + "\n"


def server_status(stats_socket: str | Path) -> dict[str, str]:
    """Server name -> status (UP, DOWN, ...) of the ``ht_replicas`` backend, read from HAProxy's
    runtime API (``show stat`` on the stats socket that ``HAProxyOptions.stats_socket`` adds)."""
    with socket.socket(socket.AF_UNIX) as s:
        s.settimeout(2)
        s.connect(str(stats_socket))
        s.sendall(b"show stat\n")
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    rows = [line.split(",") for line in data.decode().splitlines() if line and line[0] != "#"]
    return {r[1]: r[17] for r in rows if r[0] == "ht_replicas" and r[1] != "BACKEND"}
