"""The contracts between the roles, on one screen (STYLE.md §1).

The Zenoh transport (`common.zenoh_transport`) and the in-memory transport
(`common.transport`) implement `Transport`; the actor and the learner only ever see this
interface, so a whole cluster can also run inside one process for tests (as Acme's
`run_experiment` vs `make_distributed_experiment`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

#: Called with (key, payload) for every message received on a subscription.
MessageHandler = Callable[[str, bytes], None]
#: Called with the key of a liveliness token that appeared or disappeared.
TokenHandler = Callable[[str], None]
#: Answers a query: returns the payload to reply with, or None for "nothing yet".
QueryHandler = Callable[[], "bytes | None"]


class Closeable(Protocol):
    def close(self) -> None: ...


class Transport(Protocol):
    """Publish/subscribe, request/reply and liveliness: all the roles need from a network.

    Keys are plain strings built by `common.keys` (Zenoh key expressions: `/`-separated, `*`
    matches one chunk, `**` any number). Payloads are `bytes` encoded by `common.wire`.
    """

    def publish(self, key: str, payload: bytes, *, block: bool = True) -> None:
        """Send `payload` to every subscriber of `key`.

        `block=True` applies backpressure instead of dropping when the network is congested
        (Zenoh `CongestionControl.BLOCK`); used for data that must arrive (transitions).
        """

    def subscribe(self, key_expr: str, handler: MessageHandler) -> Closeable:
        """Call `handler(key, payload)` for each message on `key_expr`, from a transport thread."""

    def serve(self, key: str, handler: QueryHandler) -> Closeable:
        """Answer queries on `key` with `handler()` (a Zenoh queryable)."""

    def query(self, key: str, timeout: float) -> bytes | None:
        """Ask the server of `key` for its payload; None when nobody answered in `timeout` s."""

    def declare_token(self, key: str) -> Closeable:
        """Announce this process as alive under `key` until the token is closed."""

    def watch_tokens(
        self, key_expr: str, on_join: TokenHandler, on_leave: TokenHandler
    ) -> Closeable:
        """Report tokens matching `key_expr` appearing (also those already alive) and leaving."""

    def close(self) -> None:
        """Release everything this transport declared. Idempotent."""
