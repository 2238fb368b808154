"""The key space of a cluster and the route of every message, in one place (docs/design.md §3.1).

Every key lives under a namespace (`--namespace`, default `quadnav`), so that two clusters on
one network never see each other's data. For namespace `ns`:

==================================  ======================  ====================  ==========
key                                 carries                 published by          congestion
==================================  ======================  ====================  ==========
``ns/transitions/<actor id>``       `wire.TransitionBatch`  each actor            BLOCK
``ns/episodes/<actor id>``          `wire.EpisodeSummary`   each actor            BLOCK
``ns/weights``                      `wire.Weights`          the learner           BLOCK
``ns/weights/latest`` (queryable)   `wire.Weights`          the learner           (reply)
``ns/checkpoints``                  `wire.CheckpointAnn..`  the learner           BLOCK
``ns/finished``                     `wire.RunFinished`      the learner           BLOCK
``ns/eval_reports``                 `wire.EvalReport`       the evaluator         BLOCK
``ns/policy`` (queryable)           `wire.PolicyRequest`    the policy service    (reply)
``ns/policy/info`` (queryable)      `wire.PolicyInfo`       the policy service    (reply)
``ns/alive/learner``                liveliness token        the learner
``ns/alive/actor/<actor id>``       liveliness token        each actor
``ns/alive/evaluator``              liveliness token        the evaluator
``ns/alive/policy``                 liveliness token        the policy service
==================================  ======================  ====================  ==========

BLOCK is Zenoh's `CongestionControl.BLOCK`: a congested publisher waits instead of dropping
(Zenoh's default, DROP, loses messages silently even well below capacity). The actor id is a
decimal integer >= 0 without sign or leading zeros, so that a key names exactly one actor.
`ns/weights` and `ns/weights/latest` are distinct keys: a subscriber of `ns/weights` never
receives query replies, and the queryable never sees publications.

A `Route` is one topic: its key, its codec and its congestion policy. Its `subscribe` hands
the receiver checked, typed messages and hands rejections (with the reason the receiver
counts) to a second callback; on a per-actor topic a message must name the actor of its key.
"""

from __future__ import annotations

import re
import secrets
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from common.contracts import Closeable, MessageHandler, TokenHandler, Transport, WeightsSource
from common.protocol import wire

DEFAULT_NAMESPACE = "quadnav"

# One chunk of a namespace: the characters that are safe in a Zenoh key, a file name and a
# shell word alike. Zenoh reserves `*`, `$`, `#`, `?` (wildcards, DSL, selectors); we exclude
# everything else that is not plain too, so a namespace can never widen a subscription.
_CHUNK = re.compile(r"[A-Za-z0-9_-]+")
_ACTOR_ID = re.compile(r"0|[1-9][0-9]*")

M = TypeVar("M")


def check_namespace(ns: str) -> str:
    """Return `ns` if it is a valid namespace, else raise `ValueError` saying why."""
    if not isinstance(ns, str) or not ns:
        raise ValueError(f"namespace must be a non-empty string, got {ns!r}")
    for chunk in ns.split("/"):
        if not _CHUNK.fullmatch(chunk):
            raise ValueError(
                f"invalid namespace {ns!r}: each '/'-separated part must be non-empty and use "
                "only letters, digits, '_' and '-'"
            )
    return ns


def check_actor_id(actor_id: int) -> int:
    """Return `actor_id` if it can name an actor in a key (an int >= 0), else `ValueError`."""
    if isinstance(actor_id, bool) or not isinstance(actor_id, int) or actor_id < 0:
        raise ValueError(f"actor id must be an int >= 0, got {actor_id!r}")
    return actor_id


def new_actor_id() -> int:
    """A random id for an actor given none: unique with high probability (2**31 ids: 32
    actors share one in about 4 million clusters)."""
    return secrets.randbelow(2**31)


def everything(ns: str) -> str:
    """Every key of the namespace (for tools that watch a whole cluster)."""
    return f"{check_namespace(ns)}/**"


@dataclass(frozen=True)
class _Topic:
    """A key under the namespace; `per_actor` keys end in the actor's id."""

    path: str
    per_actor: bool = False

    def key(self, ns: str, actor: int | None = None) -> str:
        """The concrete key in namespace `ns` (for `actor`, on a per-actor topic)."""
        base = f"{check_namespace(ns)}/{self.path}"
        if not self.per_actor:
            if actor is not None:
                raise ValueError(f"{self.path} is not a per-actor key")
            return base
        if actor is None:
            raise ValueError(f"{self.path}/<actor id> needs an actor id")
        return f"{base}/{check_actor_id(actor)}"

    def pattern(self, ns: str) -> str:
        """What a receiver subscribes to: the key, or every actor's."""
        return f"{check_namespace(ns)}/{self.path}" + ("/*" if self.per_actor else "")


@dataclass(frozen=True)
class Rejected:
    """A message a receiver must drop and count: on `key`, for `error.reason`."""

    key: str
    error: wire.WireError

    @property
    def reason(self) -> str:
        return self.error.reason


@dataclass(frozen=True, kw_only=True)
class Route(_Topic, Generic[M]):
    """One topic: where a kind of message goes, how it is decoded, whether it may be dropped."""

    decode: Callable[[bytes], M]
    block: bool = True
    """Congestion control BLOCK (wait for room) rather than DROP."""

    def publish(self, transport: Transport, ns: str, msg: M) -> None:
        """Encode `msg` and put it on its key (a per-actor message's own actor's key)."""
        actor = getattr(msg, "actor", None) if self.per_actor else None
        transport.publish(self.key(ns, actor), wire.encode(msg), block=self.block)

    def handler(self, ns: str, on_message: Callable[[M], Any],
                on_reject: Callable[[Rejected], Any]) -> MessageHandler:
        """The transport handler that decodes each payload, checks it belongs on its key,
        and calls `on_message(msg)` or `on_reject(Rejected)`."""
        def handle(key: str, payload: bytes) -> None:
            try:
                msg = self.decode(payload)
                actor = getattr(msg, "actor", None)
                if self.per_actor and key != self.key(ns, actor):
                    raise wire.WireError("value", f"{self.path} of actor {actor} on key {key}")
            except wire.WireError as e:
                on_reject(Rejected(key, e))
                return
            on_message(msg)
        return handle

    def subscribe(self, transport: Transport, ns: str, on_message: Callable[[M], Any],
                  on_reject: Callable[[Rejected], Any]) -> Closeable:
        """Receive this topic's messages (every actor's, on a per-actor topic), checked."""
        return transport.subscribe(self.pattern(ns), self.handler(ns, on_message, on_reject))

    def serve(self, transport: Transport, ns: str,
              answer: Callable[[bytes | None], bytes | None]) -> Closeable:
        """Answer queries on this key with `answer(request payload)` (None: no reply)."""
        return transport.serve(self.key(ns), answer)

    def serve_latest(self, transport: Transport, ns: str, source: WeightsSource) -> Closeable:
        """Answer every query on this key with the source's newest message (none yet: no
        reply); the request's payload, if any, is ignored."""
        return self.serve(transport, ns, lambda _request: source.latest())


@dataclass(frozen=True)
class Token(_Topic):
    """A liveliness token: a process is alive while it holds its key."""

    def declare(self, transport: Transport, ns: str, actor: int | None = None) -> Closeable:
        return transport.declare_token(self.key(ns, actor))

    def watch(self, transport: Transport, ns: str, on_join: Callable[[int], Any],
              on_leave: Callable[[int], Any]) -> Closeable:
        """Report actors (by id) whose token appears (also those already alive) or goes;
        a key that does not name an actor is ignored."""
        prefix = self.pattern(ns)[:-1]  # "ns/alive/actor/"

        def ids(callback: Callable[[int], Any]) -> TokenHandler:
            def on_key(key: str) -> None:
                rest = key[len(prefix):] if key.startswith(prefix) else ""
                if _ACTOR_ID.fullmatch(rest):
                    callback(int(rest))
            return on_key

        if not self.per_actor:
            raise ValueError("only per-actor tokens are watched by id")
        return transport.watch_tokens(self.pattern(ns), ids(on_join), ids(on_leave))


TRANSITIONS: Route[wire.TransitionBatch] = Route(
    "transitions", per_actor=True, decode=wire.decode_transitions)
EPISODES: Route[wire.EpisodeSummary] = Route(
    "episodes", per_actor=True, decode=wire.decode_episode)
WEIGHTS: Route[wire.Weights] = Route("weights", decode=wire.decode_weights)
WEIGHTS_LATEST: Route[wire.Weights] = Route("weights/latest", decode=wire.decode_weights)
"""The learner's queryable: it answers with the newest weights (the `WEIGHTS` message)."""
CHECKPOINTS: Route[wire.CheckpointAnnouncement] = Route(
    "checkpoints", decode=wire.decode_checkpoint)
FINISHED: Route[wire.RunFinished] = Route("finished", decode=wire.decode_finished)
"""The learner's word that the run is over: actors and a following evaluator end."""
EVAL_REPORTS: Route[wire.EvalReport] = Route("eval_reports", decode=wire.decode_eval_report)
POLICY: Route[wire.PolicyRequest] = Route("policy", decode=wire.decode_policy_request)
"""The policy service's queryable: a request in, a `PolicyReply` or `PolicyError` out."""
POLICY_INFO: Route[wire.PolicyInfo] = Route("policy/info", decode=wire.decode_policy_info)
"""The policy service's queryable for what it flies (no request payload)."""
ALIVE_LEARNER = Token("alive/learner")
ALIVE_ACTOR = Token("alive/actor", per_actor=True)
ALIVE_EVALUATOR = Token("alive/evaluator")
ALIVE_POLICY = Token("alive/policy")
