"""The contracts between the roles, on one screen.

The Zenoh transport (`common.transport.zenoh_transport`) and the in-memory one
(`common.transport.memory`) implement `Transport`; the roles only ever see this interface, so
a whole cluster can also run inside one process (`deploy.inprocess`). The learner, the actor
and the following evaluator are each a `Role`. The learner's weights publisher is the
`WeightsSource` that late-joining actors query. The learner's trainer and ledger are each a
`Saveable`, which makes up its checkpoint.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, Protocol

#: Called with (key, payload) for every message received on a subscription.
MessageHandler = Callable[[str, bytes], None]
#: Called with the key of a liveliness token that appeared or disappeared.
TokenHandler = Callable[[str], None]
#: Answers a query, given its payload (None: the query carried none): returns the payload to
#: reply with, or None for no reply ("nothing yet").
QueryHandler = Callable[["bytes | None"], "bytes | None"]


class Closeable(Protocol):
    def close(self) -> None: ...


class Transport(Protocol):
    """Publish/subscribe, request/reply and liveliness: all the roles need from a network.

    Keys are Zenoh key expressions built by `common.protocol.routes` (`/`-separated chunks,
    `*` matches one chunk, `**` any number). Payloads are `bytes` from `common.protocol.wire`.
    """

    def publish(self, key: str, payload: bytes, *, block: bool = True) -> None:
        """Send `payload` to every subscriber of `key`. `block=True` applies backpressure
        instead of dropping when the network is congested (Zenoh `CongestionControl.BLOCK`)."""

    def subscribe(self, key_expr: str, handler: MessageHandler) -> Closeable:
        """Call `handler(key, payload)` for each message on `key_expr`, from a transport thread."""

    def serve(self, key: str, handler: QueryHandler) -> Closeable:
        """Answer queries on `key` with `handler(request)` (a Zenoh queryable). Handlers may
        be called from several transport threads at once."""

    def query(self, key: str, timeout: float, payload: bytes | None = None) -> bytes | None:
        """Ask the server of `key`, sending `payload`; its reply, or None when nobody answered
        in `timeout` s."""

    def declare_token(self, key: str) -> Closeable:
        """Announce this process as alive under `key` until the token is closed."""

    def watch_tokens(
        self, key_expr: str, on_join: TokenHandler, on_leave: TokenHandler
    ) -> Closeable:
        """Report tokens matching `key_expr` appearing (also those already alive) and leaving."""

    def close(self) -> None:
        """Release everything this transport declared. Idempotent."""


class Role(Protocol):
    """A learner, an actor or a following evaluator: `start()`, `run(stop)`, `close()`."""

    def start(self) -> None:
        """Declare subscriptions, queryables and the liveliness token; returns at once."""

    def run(self, stop: threading.Event) -> None:
        """Do the role's work until `stop` is set or the work is done."""

    def close(self) -> None:
        """Flush and save what must survive, undeclare everything. Called once, always."""


def run_role(role: Role, stop: threading.Event) -> None:
    """A role's whole life: start, run until done or `stop`, and close, whatever happened."""
    try:
        role.start()
        role.run(stop)
    finally:
        role.close()


class WeightsSource(Protocol):
    """Where the newest weights can be had (Acme's VariableSource)."""

    def latest(self) -> bytes | None:
        """The newest `wire.Weights` message, or None before the first one."""


class Saveable(Protocol):
    """A part whose state goes into a checkpoint and comes back with `--resume`."""

    def state_dict(self) -> dict[str, Any]:
        """A consistent copy of the state: tensors, numbers, strings, lists and dicts only
        (it must load with `torch.load(weights_only=True)`)."""

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `state_dict()`'s output; raises `ValueError`/`KeyError` if it does not fit."""
