"""The whole Zenoh key space of a cluster, in one place (SPEC §3).

Every key lives under a namespace (`--namespace`, default `quadnav`) so that two clusters on
one network never see each other's data (SPEC §7). The layout, for namespace `ns`:

======================================  ======================  ===============================
key                                     carries                 published by
======================================  ======================  ===============================
``ns/transitions/<actor id>``           `wire.TransitionBatch`  actor, BLOCK (must arrive)
``ns/episodes/<actor id>``              `wire.EpisodeSummary`   actor, at each episode end
``ns/weights``                          `wire.Weights`          learner, each new version
``ns/weights/latest``                   `wire.Weights`          learner's queryable (late join)
``ns/checkpoints``                      `wire.CheckpointAnn..`  learner, each checkpoint
``ns/eval_reports``                     `wire.EvalReport`       evaluator
``ns/alive/learner``                    liveliness token        learner
``ns/alive/actor/<actor id>``           liveliness token        each actor
``ns/alive/evaluator``                  liveliness token        evaluator
======================================  ======================  ===============================

The actor id is a decimal integer >= 0 without sign or leading zeros, so that a key names
exactly one actor. `ns/weights` and `ns/weights/latest` are distinct keys: a subscriber of
`ns/weights` never receives query replies, and the queryable never sees publications.
"""

from __future__ import annotations

import re

DEFAULT_NAMESPACE = "quadnav"

# One chunk of a namespace: the characters that are safe in a Zenoh key, a file name and a
# shell word alike. Zenoh reserves `*`, `$`, `#`, `?` (wildcards, DSL, selectors); we exclude
# everything else that is not plain too, so a namespace can never widen a subscription.
_CHUNK = re.compile(r"[A-Za-z0-9_-]+")
_ACTOR_ID = re.compile(r"0|[1-9][0-9]*")
#: The key segments that are followed by an actor id.
_ACTOR_KEYED = ("transitions", "episodes", "actor")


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


def _check_actor_id(actor_id: int) -> int:
    if isinstance(actor_id, bool) or not isinstance(actor_id, int) or actor_id < 0:
        raise ValueError(f"actor id must be an int >= 0, got {actor_id!r}")
    return actor_id


def transitions(ns: str, actor_id: int) -> str:
    """Where actor `actor_id` publishes its transition batches."""
    return f"{check_namespace(ns)}/transitions/{_check_actor_id(actor_id)}"


def all_transitions(ns: str) -> str:
    """The learner's subscription: the transitions of every actor."""
    return f"{check_namespace(ns)}/transitions/*"


def episodes(ns: str, actor_id: int) -> str:
    """Where actor `actor_id` publishes its episode summaries."""
    return f"{check_namespace(ns)}/episodes/{_check_actor_id(actor_id)}"


def all_episodes(ns: str) -> str:
    """The episode summaries of every actor."""
    return f"{check_namespace(ns)}/episodes/*"


def weights(ns: str) -> str:
    """Where the learner publishes each new weights version."""
    return f"{check_namespace(ns)}/weights"


def weights_latest(ns: str) -> str:
    """The learner's queryable answering with the latest weights (actors that join late)."""
    return f"{check_namespace(ns)}/weights/latest"


def checkpoints(ns: str) -> str:
    """Where the learner announces each checkpoint it wrote (the evaluator's `--follow`)."""
    return f"{check_namespace(ns)}/checkpoints"


def eval_reports(ns: str) -> str:
    """Where the evaluator publishes its reports."""
    return f"{check_namespace(ns)}/eval_reports"


def alive_learner(ns: str) -> str:
    """The learner's liveliness token."""
    return f"{check_namespace(ns)}/alive/learner"


def alive_actor(ns: str, actor_id: int) -> str:
    """Actor `actor_id`'s liveliness token."""
    return f"{check_namespace(ns)}/alive/actor/{_check_actor_id(actor_id)}"


def all_alive_actors(ns: str) -> str:
    """The liveliness tokens of every actor (the learner's membership view)."""
    return f"{check_namespace(ns)}/alive/actor/*"


def alive_evaluator(ns: str) -> str:
    """The evaluator's liveliness token."""
    return f"{check_namespace(ns)}/alive/evaluator"


def everything(ns: str) -> str:
    """Every key of the namespace (for tools that watch a whole cluster)."""
    return f"{check_namespace(ns)}/**"


def actor_id_from_key(key: str) -> int:
    """The actor id in a concrete transitions, episodes or actor-liveliness key.

    Parsed from the end, so it works whatever the namespace. Raises `ValueError` for any other
    key (a receiver must never trust an id it could not parse: it keys per-actor counters).
    """
    if not isinstance(key, str):
        raise ValueError(f"key must be a string, got {key!r}")
    parts = key.split("/")
    if len(parts) < 3 or parts[-2] not in _ACTOR_KEYED or not _ACTOR_ID.fullmatch(parts[-1]):
        raise ValueError(f"not an actor key: {key!r}")
    if parts[-2] == "actor" and (len(parts) < 4 or parts[-3] != "alive"):
        raise ValueError(f"not an actor key: {key!r}")
    head = parts[:-3] if parts[-2] == "actor" else parts[:-2]
    try:
        check_namespace("/".join(head))
    except ValueError:
        raise ValueError(f"not an actor key (bad namespace): {key!r}") from None
    return int(parts[-1])
