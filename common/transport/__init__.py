"""Implementations of `common.contracts.Transport`.

- `zenoh_transport`: over a Zenoh session, what every process uses;
- `memory`: an in-process bus, so a whole cluster can run in one Python process (tests, and
  `deploy.inprocess`).
"""

from __future__ import annotations

import re

import zenoh


def parse_key_expr(expr: str, *, concrete: bool = False) -> zenoh.KeyExpr:
    """`expr` as a `zenoh.KeyExpr`; `ValueError` if Zenoh refuses it, or if it has wildcards
    and a `concrete` key (one to publish on, or a token's) was wanted."""
    if not isinstance(expr, str):
        raise ValueError(f"key expression must be a string, got {expr!r}")
    try:
        parsed = zenoh.KeyExpr(expr)
    except zenoh.ZError as e:
        raise ValueError(f"invalid key expression {expr!r}: {e}") from None
    if concrete and "*" in expr:
        raise ValueError(f"{expr!r} has wildcards: not a concrete key")
    return parsed


def check_payload(payload: object, *, optional: bool = False) -> None:
    """`TypeError` unless `payload` is bytes (or None, when `optional`): Zenoh takes bytes,
    and a memoryview there is an error deep inside it."""
    if not (isinstance(payload, bytes) or (optional and payload is None)):
        raise TypeError(f"payload must be bytes, got {type(payload).__name__}")


_ENDPOINT = re.compile(r"(?P<proto>[a-z][a-z0-9-]*)/(?P<address>[^#]+)(#.*)?")
_HOST_PORT = re.compile(r"(?P<host>\[[0-9A-Fa-f:.]+\]|[^:\[\]/]+):(?P<port>[^:]*)")
_INET = ("tcp", "udp", "tls", "quic", "ws")
"""Protocols whose address is host:port (the others, e.g. unixsock-stream, take a path)."""


def check_endpoint(endpoint: object) -> str:
    """`endpoint` if it is a well-formed Zenoh endpoint, e.g. ``tcp/10.0.0.1:7447`` or
    ``tls/learner:7447``, else `ValueError` saying what is wrong. Zenoh itself takes a
    malformed one silently and retries it forever; whether the address answers is another
    matter (a warning, not an error: the learner may start later)."""
    m = _ENDPOINT.fullmatch(endpoint) if isinstance(endpoint, str) else None
    if m is None:
        raise ValueError(f"bad Zenoh endpoint {endpoint!r}: want PROTOCOL/ADDRESS, "
                         "e.g. tcp/10.0.0.1:7447")
    if m["proto"] in _INET:
        hp = _HOST_PORT.fullmatch(m["address"])
        port = hp["port"] if hp else ""
        if hp is None or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"bad Zenoh endpoint {endpoint!r}: {m['proto']} wants HOST:PORT "
                             "with a port number 0..65535, e.g. tcp/10.0.0.1:7447")
    return endpoint
