"""`Transport` over a Zenoh session (eclipse-zenoh 1.10), docs/design.md §3.8.

What this module takes care of, so that the roles do not have to:

- **One copy for large payloads**: a payload of at least `SHM_MIN_BYTES` (the weights) is
  written once into a buffer of the session's own shared-memory pool and that buffer is put:
  subscribers on the same host map it, remote ones get it on the wire (Zenoh decides per
  link). A plain put of bytes copies them into Zenoh's pool once per local subscriber's link.
  When the pool is full, shared memory is unavailable, or the config turns it off
  (``transport/shared_memory/enabled``, on by default), the bytes are put as they are.
- **No silent loss**: `publish(block=True)` uses a cached publisher per key with
  `CongestionControl.BLOCK` (Zenoh's default, DROP, loses messages silently even well below
  capacity). `block=False` (DROP) is for data where only the newest matters.
- **Reconnection**: `make_zenoh_config` makes `connect` endpoints retry forever with a short
  back-off, so an actor started before its learner, or whose learner restarted, carries on by
  itself. A peer's `zenoh.open` returns at once and retries in the background; a client's
  cannot return before it reaches a router, so `ZenohTransport.open` retries it (interruptibly:
  a blocking open would ignore Ctrl-C).
- **Clean exit**: `close()` undeclares everything, then closes the session; an interpreter with
  a session left open hangs at exit (Zenoh's callback threads are never joined), so every
  transport still open at exit is closed from a `threading` exit hook as a last resort.
- **Handler errors** are logged (rate-limited) and never reach Zenoh's threads.
"""

from __future__ import annotations

import atexit
import json
import logging
import re
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import zenoh
import zenoh.shm

from common.contracts import Closeable, MessageHandler, QueryHandler, TokenHandler
from common.runtime import RateLimitedLog
from common.transport import check_endpoint, check_payload, parse_key_expr

log = logging.getLogger(__name__)

#: Back-off for connect endpoints (ms): retry after 0.5 s, doubling up to 2 s, forever. Short,
#: because a learner restart should cost the actors seconds, not Zenoh's default 4 s.
CONNECT_RETRY = {"period_init_ms": 500, "period_max_ms": 2000, "period_increase_factor": 2}
#: Payloads at least this large are put from shared memory (see the module docstring).
SHM_MIN_BYTES = 1 << 20
#: The session's shared-memory pool: room for several weights messages (3.6 MB) in flight.
#: A buffer returns to the pool when every local subscriber has dropped the sample.
SHM_POOL_BYTES = 32 << 20
#: How long one client-mode open waits for a router before `ZenohTransport.open` tries again.
CLIENT_OPEN_ATTEMPT_MS = 1000


def _message(e: BaseException) -> str:
    """Zenoh's error text without the Rust source locations (for one-line user errors)."""
    return " ".join(re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(e)).split())


def _is_set(config: zenoh.Config, key: str) -> bool:
    return json.loads(config.get_json(key)) is not None


def make_zenoh_config(
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    mode: str | None = None,
    multicast_scouting: bool | None = None,
) -> zenoh.Config:
    """A Zenoh config: `config_file` (JSON5: TLS, auth, router...) overridden by the arguments.

    `listen`/`connect` replace the file's endpoints when given; without a file, a process
    listens only where told (not Zenoh's peer default of every interface). `mode` and
    `multicast_scouting` default to the file's values, else `"peer"` and off (explicit
    endpoints, no multicast, even where Zenoh's own default is on: docs/design.md §6). Reconnection
    settings the file leaves unset are filled in: `connect/timeout_ms` -1 for peers (retry
    forever in the background) and a bounded try for clients (retried by
    `ZenohTransport.open`), `connect/exit_on_failure` false, and a short `connect/retry`
    back-off. Raises `ValueError` naming the file or the bad value.
    """
    if config_file is not None:
        try:
            config = zenoh.Config.from_file(str(config_file))
        except Exception as e:  # zenoh.ZError for bad JSON5 or an unknown key, OSError, ...
            raise ValueError(f"cannot load Zenoh config {config_file}: {_message(e)}") from None
    else:
        config = zenoh.Config()
    if mode is None:
        mode = json.loads(config.get_json("mode")) or "peer"
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"Zenoh mode must be peer, client or router, not {mode!r}")
    for endpoint in (*listen, *connect):
        check_endpoint(endpoint)
    settings: dict[str, Any] = {"mode": mode}
    if listen or config_file is None:
        settings["listen/endpoints"] = list(listen)
    if connect or config_file is None:
        settings["connect/endpoints"] = list(connect)
    if multicast_scouting is not None or not _is_set(config, "scouting/multicast/enabled"):
        settings["scouting/multicast/enabled"] = bool(multicast_scouting)
    defaults = {
        "connect/timeout_ms": CLIENT_OPEN_ATTEMPT_MS if mode == "client" else -1,
        "connect/exit_on_failure": False,
        "connect/retry": CONNECT_RETRY,
    }
    settings.update({k: v for k, v in defaults.items() if not _is_set(config, k)})
    for key, value in settings.items():
        try:
            config.insert_json5(key, json.dumps(value))
        except Exception as e:
            raise ValueError(f"bad Zenoh setting {key}={value!r}: {_message(e)}") from None
    return config


class _Handle:
    """A `Closeable` over one Zenoh entity; closing twice, or after the session, is a no-op."""

    def __init__(self, entity: Any, forget: Callable[[_Handle], None]) -> None:
        self._entity: Any = entity
        self._forget = forget

    def close(self) -> None:
        entity, self._entity = self._entity, None
        if entity is None:
            return
        self._forget(self)
        try:
            entity.undeclare()
        except zenoh.ZError as e:  # session already closed: nothing left to undeclare
            log.debug("undeclare after close: %s", e)


# Strong references: a transport dropped without `close()` must still be closed at exit.
_open_transports: set[ZenohTransport] = set()


_sessions_opened = 0
"""Zenoh sessions this process has opened (`sessions_opened`)."""


def sessions_opened() -> int:
    """How many Zenoh sessions this process has opened so far: once one has, Zenoh's runtime
    threads live until the process ends (`common.cli.run_main` ends such a process itself)."""
    return _sessions_opened


def _close_all_at_exit() -> None:
    for transport in list(_open_transports):
        log.warning("Zenoh transport left open at exit; closing it")
        transport.close()


# `threading._register_atexit` hooks run before the interpreter joins non-daemon threads; plain
# `atexit` runs after, too late: Zenoh's callback threads would keep it waiting forever.
getattr(threading, "_register_atexit", atexit.register)(_close_all_at_exit)


class ZenohTransport:
    """`common.contracts.Transport` over one Zenoh session; a context manager."""

    def __init__(self, session: zenoh.Session, *, shared_memory: bool = True) -> None:
        self._session = session
        self._lock = threading.Lock()
        self._publishers: dict[tuple[str, bool], zenoh.Publisher] = {}
        self._handles: dict[int, _Handle] = {}
        self._closed = False
        self.closed_event = threading.Event()
        """Set once `close` has begun."""
        self._errors = RateLimitedLog(log)
        self._shm: zenoh.shm.ShmProvider | None = None
        self._shm_failed = not shared_memory
        global _sessions_opened
        _sessions_opened += 1
        _open_transports.add(self)

    @classmethod
    def open(cls, config: zenoh.Config, *, timeout: float | None = None,
             stop: threading.Event | None = None) -> ZenohTransport:
        """Open a session. A client retries until it reaches a router (forever by default),
        or until `stop` is set (the process's SIGINT/SIGTERM event: its handler replaces
        Python's, so Ctrl-C would not interrupt the retries otherwise).

        Raises `ConnectionError` when the session cannot open (a listen port in use, no router
        within `timeout` s for a client, `stop` set before one was reached).
        """
        client = json.loads(config.get_json("mode")) == "client"
        shared_memory = json.loads(config.get_json("transport/shared_memory/enabled")) is True
        deadline = None if timeout is None else time.monotonic() + timeout
        attempts = 0
        while True:
            try:
                return cls(zenoh.open(config), shared_memory=shared_memory)
            except zenoh.ZError as e:
                attempts += 1
                retry = client and "Unable to connect" in str(e)
                if not retry or (deadline is not None and time.monotonic() >= deadline):
                    raise ConnectionError(f"cannot open Zenoh session: {_message(e)}") from None
                if stop is not None and stop.is_set():
                    raise ConnectionError("stopped before a Zenoh router was reached") from None
                if attempts == 1 or attempts % 30 == 0:
                    log.warning("no Zenoh router reachable yet; retrying (%s)", _message(e))
                if stop is not None:
                    stop.wait(0.2)
                else:
                    time.sleep(0.2)  # a Python sleep, so Ctrl-C is seen between attempts

    @property
    def session(self) -> zenoh.Session:
        """The underlying session (for diagnostics, e.g. `session.info.peers_zid()`)."""
        return self._session

    def links(self) -> int:
        """How many Zenoh peers and routers this session is connected to now."""
        info = self._session.info
        return len(list(info.peers_zid())) + len(list(info.routers_zid()))

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("transport is closed")

    def _track(self, entity: Any) -> Closeable:
        handle = _Handle(entity, self._forget)
        with self._lock:
            if not self._closed:
                self._handles[id(handle)] = handle
                return handle
        handle.close()
        raise RuntimeError("transport is closed")

    def _forget(self, handle: _Handle) -> None:
        with self._lock:
            self._handles.pop(id(handle), None)

    def _publisher(self, key: str, block: bool) -> zenoh.Publisher:
        with self._lock:
            self._check_open()
            pub = self._publishers.get((key, block))
            if pub is None:
                parse_key_expr(key, concrete=True)
                cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
                pub = self._session.declare_publisher(
                    key, congestion_control=cc, reliability=zenoh.Reliability.RELIABLE)
                self._publishers[(key, block)] = pub
            return pub

    def publish(self, key: str, payload: bytes, *, block: bool = True) -> None:
        """Put `payload` on `key`; with `block`, wait for queue space rather than drop."""
        check_payload(payload)
        publisher = self._publisher(key, block)
        shared = self._shared_copy(payload) if len(payload) >= SHM_MIN_BYTES else None
        publisher.put(payload if shared is None else shared)

    def _shared_copy(self, payload: bytes) -> zenoh.shm.ZShmMut | None:
        """`payload` in a buffer of the session's shared-memory pool, or None (pool full, too
        large for it, or no shared memory here: the caller puts the bytes instead)."""
        if self._shm_failed or len(payload) > SHM_POOL_BYTES // 4:
            return None
        with self._lock:
            try:
                if self._shm is None:
                    self._shm = zenoh.shm.ShmProvider.default_backend(SHM_POOL_BYTES)
            except zenoh.ZError as e:  # no shared memory on this host: never try again
                self._shm_failed = True
                log.info("no shared memory for large payloads (%s); putting bytes", _message(e))
                return None
            provider = self._shm
        try:
            buf = provider.alloc(len(payload), zenoh.shm.GarbageCollect())
        except zenoh.ZError:
            return None  # pool full: local subscribers still hold earlier buffers
        buf[:] = payload
        return buf

    def subscribe(self, key_expr: str, handler: MessageHandler) -> Closeable:
        what = f"subscriber of {key_expr}"

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            try:
                handler(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:
                self._errors.exception(what)

        self._check_open()
        expr = parse_key_expr(key_expr)
        return self._track(self._session.declare_subscriber(expr, on_sample))

    def serve(self, key: str, handler: QueryHandler) -> Closeable:
        what = f"queryable for {key}"

        def on_query(query: zenoh.Query) -> None:
            with query:  # dropping the query tells the asker there are no more replies
                try:
                    request = None if query.payload is None else query.payload.to_bytes()
                    payload = handler(request)
                except Exception:
                    self._errors.exception(what)
                    return
                if payload is not None:
                    query.reply(query.key_expr, bytes(payload))

        self._check_open()
        return self._track(self._session.declare_queryable(key, on_query))

    def query(self, key: str, timeout: float, payload: bytes | None = None) -> bytes | None:
        """The first reply's payload; None after `timeout` s or when no queryable answered."""
        self._check_open()
        check_payload(payload, optional=True)
        # No consolidation: the default would hold replies back until the query completes.
        replies = self._session.get(key, timeout=timeout, payload=payload,
                                    consolidation=zenoh.ConsolidationMode.NONE)
        for reply in replies:
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            log.debug("error reply to query %s: %s", key, reply.err)
        return None

    def declare_token(self, key: str) -> Closeable:
        self._check_open()
        return self._track(self._session.liveliness().declare_token(key))

    def watch_tokens(
        self, key_expr: str, on_join: TokenHandler, on_leave: TokenHandler
    ) -> Closeable:
        what = f"liveliness watcher of {key_expr}"

        def on_sample(sample: zenoh.Sample) -> None:
            callback = on_join if sample.kind == zenoh.SampleKind.PUT else on_leave
            try:
                callback(str(sample.key_expr))
            except Exception:
                self._errors.exception(what)

        self._check_open()
        # history=True: tokens already alive are reported as joins (the learner's membership).
        sub = self._session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        return self._track(sub)

    def close(self) -> None:
        """Undeclare everything this transport declared, then close the session. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self.closed_event.set()
            handles = list(self._handles.values())
            publishers = list(self._publishers.values())
            self._publishers.clear()
        for handle in reversed(handles):
            handle.close()
        for pub in publishers:
            try:
                pub.undeclare()
            except zenoh.ZError as e:
                log.debug("publisher undeclare: %s", e)
        self._session.close()
        self._shm = None  # the pool goes once local subscribers have dropped its buffers
        _open_transports.discard(self)

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
