"""An in-process `Transport`: a whole cluster inside one Python process (`deploy.inprocess`).

`InMemoryBus` plays the network; each role gets its own `InMemoryTransport(bus)` (as each
process would open its own Zenoh session). Semantics follow Zenoh where the roles can tell:

- keys are Zenoh key expressions, checked and matched by `zenoh.KeyExpr` itself;
- `publish` delivers synchronously, in the publisher's thread, to every matching subscriber
  (of every transport on the bus, the publisher's own included, as Zenoh does);
- a handler's exception is logged and swallowed: a receiver's bug never reaches a publisher;
- `query` asks the first matching queryable; None when there is none or it has nothing;
- liveliness is per key: the first token on a key is a join, the last one closed a leave;
  `watch_tokens` first reports the tokens already alive (Zenoh's `history=True`);
- `close()` undeclares everything the transport declared, so its tokens leave.

Handlers run outside the bus lock, so a handler may publish, subscribe or close.
"""

from __future__ import annotations

import itertools
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from common.contracts import Closeable, MessageHandler, QueryHandler, TokenHandler
from common.transport import check_payload, parse_key_expr

log = logging.getLogger(__name__)


@dataclass
class _Entry:
    expr: zenoh.KeyExpr
    callback: Callable[..., object]
    on_leave: Callable[[str], object] | None = None

    def matches(self, key: zenoh.KeyExpr) -> bool:
        return self.expr.intersects(key)


@dataclass
class _Handle:
    """A `Closeable` for one declaration; closing twice is a no-op."""

    release: Callable[[], None]
    _done: bool = field(default=False, repr=False)

    def close(self) -> None:
        if not self._done:
            self._done = True
            self.release()


def _safe_call(what: str, fn: Callable[..., object], *args: object) -> object:
    try:
        return fn(*args)
    except Exception:
        log.exception("%s handler raised; ignored", what)
        return None


class InMemoryBus:
    """The shared "network" of in-memory transports: subscriptions, queryables, tokens."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._ids = itertools.count()
        self._subs: dict[int, _Entry] = {}
        self._queryables: dict[int, _Entry] = {}
        self._watchers: dict[int, _Entry] = {}
        self._tokens: dict[int, _Entry] = {}  # token id -> entry (expr = the token's key)

    def _add(self, table: dict[int, _Entry], entry: _Entry) -> int:
        with self._lock:
            ident = next(self._ids)
            table[ident] = entry
            return ident

    def subscribe(self, expr: str, handler: MessageHandler) -> int:
        return self._add(self._subs, _Entry(parse_key_expr(expr), handler))

    def serve(self, expr: str, handler: QueryHandler) -> int:
        return self._add(self._queryables, _Entry(parse_key_expr(expr), handler))

    def alive(self) -> set[str]:
        """The keys with at least one live token (for tests and debugging)."""
        with self._lock:
            return {str(e.expr) for e in self._tokens.values()}

    def publish(self, key: str, payload: bytes) -> None:
        concrete = parse_key_expr(key, concrete=True)
        with self._lock:
            targets = [e.callback for e in self._subs.values() if e.matches(concrete)]
        for callback in targets:
            _safe_call(f"subscriber of {key}", callback, key, payload)

    def query(self, key: str, payload: bytes | None) -> bytes | None:
        concrete = parse_key_expr(key, concrete=True)
        with self._lock:
            targets = [e.callback for e in self._queryables.values() if e.matches(concrete)]
        for callback in targets:
            reply = _safe_call(f"queryable for {key}", callback, payload)
            if reply is not None:
                return bytes(reply)
        return None

    def declare_token(self, key: str) -> int:
        concrete = parse_key_expr(key, concrete=True)
        with self._lock:
            joined = key not in self.alive()
            ident = self._add(self._tokens, _Entry(concrete, lambda: None))
            watchers = [e.callback for e in self._watchers.values() if e.matches(concrete)]
        if joined:
            for on_join in watchers:
                _safe_call(f"token join {key}", on_join, key)
        return ident

    def undeclare_token(self, ident: int) -> None:
        with self._lock:
            entry = self._tokens.pop(ident, None)
            if entry is None:
                return
            key = str(entry.expr)
            left = key not in self.alive()
            watchers = [e.on_leave for e in self._watchers.values()
                        if e.on_leave is not None and e.matches(entry.expr)]
        if left:
            for on_leave in watchers:
                _safe_call(f"token leave {key}", on_leave, key)

    def watch(self, expr: str, on_join: TokenHandler, on_leave: TokenHandler) -> int:
        entry = _Entry(parse_key_expr(expr), on_join, on_leave)
        with self._lock:
            ident = self._add(self._watchers, entry)
            present = sorted(k for k in self.alive() if entry.matches(zenoh.KeyExpr(k)))
        for key in present:
            _safe_call(f"token join {key}", on_join, key)
        return ident

    def remove(self, ident: int) -> None:
        """Forget a subscription, queryable or watcher (tokens: `undeclare_token`)."""
        with self._lock:
            for table in (self._subs, self._queryables, self._watchers):
                table.pop(ident, None)


class InMemoryTransport:
    """One role's view of an `InMemoryBus`; implements `common.contracts.Transport`."""

    def __init__(self, bus: InMemoryBus) -> None:
        self.bus = bus
        self._lock = threading.Lock()
        self._handles: dict[int, _Handle] = {}  # by id(handle); a closed handle leaves it
        self._closed = False

    def _track(self, release: Callable[[], None]) -> Closeable:
        def release_and_forget() -> None:
            with self._lock:
                self._handles.pop(id(handle), None)
            release()

        handle = _Handle(release_and_forget)
        with self._lock:
            if not self._closed:
                self._handles[id(handle)] = handle
                return handle
        release()  # closed while declaring: undo, as if never declared
        raise RuntimeError("transport is closed")

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("transport is closed")

    def publish(self, key: str, payload: bytes, *, block: bool = True) -> None:
        """Deliver to every matching subscriber now (`block` is moot: nothing is ever dropped)."""
        self._check_open()
        check_payload(payload)
        self.bus.publish(key, payload)

    def subscribe(self, key_expr: str, handler: MessageHandler) -> Closeable:
        self._check_open()
        ident = self.bus.subscribe(key_expr, handler)
        return self._track(lambda: self.bus.remove(ident))

    def serve(self, key: str, handler: QueryHandler) -> Closeable:
        self._check_open()
        ident = self.bus.serve(key, handler)
        return self._track(lambda: self.bus.remove(ident))

    def query(self, key: str, timeout: float, payload: bytes | None = None) -> bytes | None:
        """The first matching queryable's answer; never waits (it is all in this process)."""
        self._check_open()
        if timeout <= 0:
            raise ValueError(f"timeout must be > 0, got {timeout}")
        check_payload(payload, optional=True)
        return self.bus.query(key, payload)

    def declare_token(self, key: str) -> Closeable:
        self._check_open()
        ident = self.bus.declare_token(key)
        return self._track(lambda: self.bus.undeclare_token(ident))

    def watch_tokens(
        self, key_expr: str, on_join: TokenHandler, on_leave: TokenHandler
    ) -> Closeable:
        self._check_open()
        ident = self.bus.watch(key_expr, on_join, on_leave)
        return self._track(lambda: self.bus.remove(ident))

    def close(self) -> None:
        """Undeclare everything this transport declared, newest first; its tokens leave."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            handles = list(self._handles.values())
        for handle in reversed(handles):
            handle.close()

    def __enter__(self) -> InMemoryTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
