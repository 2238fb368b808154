"""Implementations of `common.contracts.Transport`.

- `zenoh_transport`: over a Zenoh session, what every process uses;
- `memory`: an in-process bus, so a whole cluster can run in one Python process (tests, and
  `deploy.inprocess`).
"""

from __future__ import annotations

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
