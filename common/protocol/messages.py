"""The typed messages of the wire format, and the checks that make each one valid.

`common.protocol.wire` defines the format (its docstring) and encodes and decodes these; import
them from there. Every message checks its fields when it is constructed: a sender's bug fails
at the sender, and a decoder that builds one from a payload runs the same checks. A failed check
is a `WireError` with the `reason` receivers count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.spec import FLIGHT_STATE, FRAME_SHAPE, NO_ACTION, NUM_ACTIONS, STACK

MAX_BATCH = 64
"""Most transitions in one batch."""
MAX_INT = 2**63 - 1
"""The largest int on the wire."""
#: Why a message was rejected; receivers count rejections by these (the wire docstring says
#: what each means).
REASONS = frozenset({"garbage", "version", "kind", "schema", "shape", "value", "oversized",
                     "checksum"})
MAX_TENSORS, MAX_NDIM, MAX_NAME, MAX_PATH, MAX_METRICS = 1024, 8, 256, 4096, 256
MAX_STREAM, MAX_DETAIL, MAX_CARD = 128, 1024, 16_000
"""Limits: tensors in a weights message, dims of a tensor, chars of a tensor name, of a path,
metrics in a report; chars of a stream name, an error's detail, a policy card."""


class WireError(ValueError):
    """A message that must be dropped; `reason` (one of `REASONS`) is what receivers count."""

    def __init__(self, reason: str, detail: str) -> None:
        assert reason in REASONS, reason
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# --- field checks, shared by construction (a sender's bug) and decoding (a bad message)

def check_int(name: str, x: Any, lo: int = 0, hi: int = MAX_INT) -> int:
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)):
        raise WireError("schema", f"{name} must be an int, got {type(x).__name__}")
    if not lo <= x <= hi:
        raise WireError("value", f"{name}={x} outside [{lo}, {hi}]")
    return int(x)


def check_float(name: str, x: Any, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise WireError("schema", f"{name} must be a float, got {type(x).__name__}")
    try:
        x = float(x)
    except OverflowError:
        x = math.inf
    if not (math.isfinite(x) and lo <= x <= hi):
        raise WireError("value", f"{name}={x} not finite or outside [{lo}, {hi}]")
    return x


def check_bool(name: str, x: Any) -> bool:
    if not isinstance(x, (bool, np.bool_)):
        raise WireError("schema", f"{name} must be a bool, got {type(x).__name__}")
    return bool(x)


def check_str(name: str, x: Any, max_len: int) -> str:
    if not isinstance(x, str):
        raise WireError("schema", f"{name} must be a str, got {type(x).__name__}")
    if not 1 <= len(x) <= max_len:
        raise WireError("value", f"{name} must have 1..{max_len} chars, has {len(x)}")
    return x


def check_array(name: str, x: Any, kinds: str, shape: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(x)
    if a.dtype.kind not in kinds:
        raise WireError("schema", f"{name} has dtype {a.dtype}, want kind {kinds!r}")
    if a.shape != shape:
        raise WireError("shape", f"{name} has shape {a.shape}, want {shape}")
    return a


@dataclass(frozen=True, eq=False)
class TransitionBatch:
    """n consecutive env steps of one episode of one actor; each frame travels once."""

    actor: int
    seq: int
    episode: int
    first_frame: np.ndarray | None
    frames: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    weights_version: int = -1
    """The weights the actor flew the batch's last step with (-1: none yet)."""
    first_state: np.ndarray | None = None
    """float32 (3,): the flight state (`common.spec.FLIGHT_STATE`) at the reset, with
    `first_frame`; None there means zeros (a peer that knows no flight state)."""
    states: np.ndarray | None = None
    """float32 (n, 3): the flight state after each step; None means zeros."""
    experts: np.ndarray | None = None
    """uint8 (n,): the action the planner that knows the layout would take at each step's
    observation, `common.spec.NO_ACTION` where it gave none; None means none at all. A
    demonstration flight's are its actions (`demo_fraction`), a labelled step's the planner's
    advice (`expert_labels`)."""

    def __post_init__(self) -> None:
        put = object.__setattr__
        for name in ("actor", "seq", "episode"):
            put(self, name, check_int(name, getattr(self, name)))
        put(self, "weights_version", check_int("weights_version", self.weights_version, lo=-1))
        frames = np.asarray(self.frames)
        if frames.dtype != np.uint8:
            raise WireError("schema", f"frames have dtype {frames.dtype}, want uint8")
        n = frames.shape[0] if frames.ndim == 3 else 0
        if frames.shape[1:] != FRAME_SHAPE or not 1 <= n <= MAX_BATCH:
            raise WireError("shape", f"frames shape {frames.shape}, want (1..{MAX_BATCH}, "
                                     f"{FRAME_SHAPE[0]}, {FRAME_SHAPE[1]})")
        put(self, "frames", frames)
        if self.first_frame is not None:
            first = check_array("first_frame", self.first_frame, "u", FRAME_SHAPE)
            if first.dtype != np.uint8:
                raise WireError("schema", f"first_frame has dtype {first.dtype}, want uint8")
            put(self, "first_frame", first)
        size = len(FLIGHT_STATE)
        first_state = None
        if self.first_frame is not None:
            first_state = _flight_states("first_state", self.first_state, (size,))
        elif self.first_state is not None:
            raise WireError("value", "first_state without first_frame")
        put(self, "first_state", first_state)
        put(self, "states", _flight_states("states", self.states, (n, size)))
        actions = check_array("actions", self.actions, "ui", (n,))
        if n and not (actions.min() >= 0 and actions.max() < NUM_ACTIONS):
            raise WireError("value", f"actions outside [0, {NUM_ACTIONS}): {actions.tolist()}")
        put(self, "actions", actions.astype(np.uint8, copy=False))
        experts = np.full(n, NO_ACTION, np.uint8)
        if self.experts is not None:
            experts = check_array("experts", self.experts, "ui", (n,))
            if not (((experts >= 0) & (experts < NUM_ACTIONS)) | (experts == NO_ACTION)).all():
                raise WireError("value", f"experts outside [0, {NUM_ACTIONS}) and "
                                         f"{NO_ACTION}: {experts.tolist()}")
        put(self, "experts", experts.astype(np.uint8, copy=False))
        put(self, "rewards", _finite_float32("rewards", self.rewards, (n,)))
        for name in ("terminated", "truncated"):
            flags = check_array(name, getattr(self, name), "biu", (n,))
            if flags.dtype != np.bool_:
                if ((flags != 0) & (flags != 1)).any():
                    raise WireError("value", f"{name} must be 0/1: {flags.tolist()}")
                flags = flags.astype(np.bool_)
            if flags[:-1].any():
                raise WireError("value", f"{name} set before the last step of the batch")
            put(self, name, flags)

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    @property
    def done(self) -> bool:
        """Whether this batch ends its episode (terminated or truncated on the last step)."""
        return bool(self.terminated[-1] or self.truncated[-1])


def _finite_float32(name: str, x: Any, shape: tuple[int, ...]) -> np.ndarray:
    """`x` as finite float32 of `shape`, or `WireError`."""
    with np.errstate(over="ignore"):  # a float64 beyond float32's range becomes inf: caught
        a = check_array(name, x, "fiu", shape).astype(np.float32, copy=False)
    if not np.isfinite(a).all():
        raise WireError("value", f"non-finite {name}: {a.tolist()}")
    return a


def _flight_states(name: str, x: Any, shape: tuple[int, ...]) -> np.ndarray:
    """Finite float32 flight states of `shape` (zeros for None)."""
    return np.zeros(shape, np.float32) if x is None else _finite_float32(name, x, shape)


@dataclass(frozen=True)
class EpisodeSummary:
    """An actor's account of one finished episode (for the learner's stats and logs)."""

    actor: int
    episode: int
    steps: int
    episode_return: float
    collided: bool
    reached_goal: bool
    truncated: bool
    transitions_sent: int
    weights_version: int
    epsilon: float
    steps_per_s: float
    weights_rejected: int = 0
    demonstration: bool = False
    """The planner that knows the layout flew it (`demo_fraction`), not the network."""

    def __post_init__(self) -> None:
        put = object.__setattr__
        for name in ("actor", "episode", "steps", "transitions_sent", "weights_rejected"):
            put(self, name, check_int(name, getattr(self, name)))
        put(self, "weights_version", check_int("weights_version", self.weights_version, lo=-1))
        put(self, "episode_return", check_float("episode_return", self.episode_return))
        put(self, "epsilon", check_float("epsilon", self.epsilon, 0.0, 1.0))
        put(self, "steps_per_s", check_float("steps_per_s", self.steps_per_s, 0.0))
        for name in ("collided", "reached_goal", "truncated", "demonstration"):
            put(self, name, check_bool(name, getattr(self, name)))


@dataclass(frozen=True, eq=False)
class Weights:
    """A version of the value network: named float32 tensors, in state-dict order."""

    version: int
    tensors: dict[str, np.ndarray]
    env_steps: int
    epsilon: float
    env_steps_allowed: int = MAX_INT
    actors: tuple[int, ...] = ()
    """The ids of the actors alive at the learner, increasing (their ranks)."""

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "version", check_int("version", self.version))
        if not isinstance(self.actors, (tuple, list)) or len(self.actors) > MAX_TENSORS:
            raise WireError("schema", f"actors must be an array of at most {MAX_TENSORS}")
        actors = tuple(check_int("actor id", a) for a in self.actors)
        if any(a >= b for a, b in zip(actors, actors[1:], strict=False)):
            raise WireError("value", f"actors must be strictly increasing: {list(actors)}")
        put(self, "actors", actors)
        put(self, "env_steps", check_int("env_steps", self.env_steps))
        put(self, "env_steps_allowed", check_int("env_steps_allowed", self.env_steps_allowed))
        put(self, "epsilon", check_float("epsilon", self.epsilon, 0.0, 1.0))
        if not isinstance(self.tensors, dict) or len(self.tensors) > MAX_TENSORS:
            raise WireError("schema", f"tensors must be a dict of at most {MAX_TENSORS}")
        tensors = {}
        for name, t in self.tensors.items():
            check_str("tensor name", name, MAX_NAME)
            a = np.asarray(t)
            if a.dtype.kind != "f":
                raise WireError("schema", f"tensor {name!r} has dtype {a.dtype}, want float")
            if a.ndim > MAX_NDIM or any(d >= 2**31 for d in a.shape):
                raise WireError("shape", f"tensor {name!r} has shape {a.shape}")
            with np.errstate(over="ignore"):
                a = np.ascontiguousarray(a, dtype=np.float32)
            if not np.isfinite(a).all():
                raise WireError("value", f"tensor {name!r} has NaN or inf")
            tensors[name] = a
        put(self, "tensors", tensors)

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """The tensors' names and shapes, in order."""
        return {name: tuple(t.shape) for name, t in self.tensors.items()}

    def check_shapes(self, expected: dict[str, tuple[int, ...]]) -> None:
        """`WireError` ("shape") unless the tensors are exactly `expected` (name -> shape of
        the receiver's network): a learner/actor network mismatch is a counted rejection,
        not a crash in `load_state_dict`."""
        got, want = self.shapes(), {k: tuple(v) for k, v in expected.items()}
        if got != want:
            bad = sorted(k for k in got.keys() | want.keys() if got.get(k) != want.get(k))
            raise WireError("shape", "tensors differ from the expected network: " + ", ".join(
                f"{k}: got {got.get(k)}, want {want.get(k)}" for k in bad[:8]))


@dataclass(frozen=True)
class CheckpointAnnouncement:
    """The learner wrote a checkpoint at `path` (the evaluator's `--follow` picks it up)."""

    path: str
    flights: int
    env_steps: int
    weights_version: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", check_str("path", self.path, MAX_PATH))
        for name in ("flights", "env_steps", "weights_version"):
            object.__setattr__(self, name, check_int(name, getattr(self, name)))


@dataclass(frozen=True)
class RunFinished:
    """The learner trained all its flights; `checkpoint` is its last (everyone may stop)."""

    flights: int
    env_steps: int
    checkpoint: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "checkpoint", check_str("checkpoint", self.checkpoint,
                                                         MAX_PATH))
        for name in ("flights", "env_steps"):
            object.__setattr__(self, name, check_int(name, getattr(self, name)))


@dataclass(frozen=True)
class EvalReport:
    """The evaluator's test-flight results for one checkpoint (docs/design.md §4)."""

    checkpoint: str
    flights_trained: int
    metrics: dict[str, float]

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "checkpoint", check_str("checkpoint", self.checkpoint, MAX_PATH))
        put(self, "flights_trained", check_int("flights_trained", self.flights_trained))
        if not isinstance(self.metrics, dict) or len(self.metrics) > MAX_METRICS:
            raise WireError("schema", f"metrics must be a map of at most {MAX_METRICS}")
        metrics = {check_str("metric name", k, 128): check_float(f"metric {k!r}", v)
                   for k, v in self.metrics.items()}
        object.__setattr__(self, "metrics", metrics)


@dataclass(frozen=True, eq=False)
class PolicyRequest:
    """A question to the policy service: which action, for this stack (or this stream's)?"""

    frames: np.ndarray
    """uint8 (k, 80, 80): a whole stack (k = 4, oldest first), or a stream's new frame (k = 1)."""
    navigator_turn_deg: float
    """The navigator's turn to face the goal now, degrees, left positive."""
    stream: str | None = None
    """A name the client gives one flight; the service keeps its stack. None: no stream."""
    reset: bool = False
    """The stream starts afresh: its stack becomes this frame 4 times (a flight's start)."""
    flight_state: np.ndarray | None = None
    """float32 (3,), `common.spec.FLIGHT_STATE` now; None: the client sends none (a policy
    trained with it cannot answer then)."""

    def __post_init__(self) -> None:
        put = object.__setattr__
        if self.flight_state is not None:
            put(self, "flight_state",
                _flight_states("flight_state", self.flight_state, (len(FLIGHT_STATE),)))
        frames = np.asarray(self.frames)
        if frames.dtype != np.uint8:
            raise WireError("schema", f"frames have dtype {frames.dtype}, want uint8")
        if frames.ndim != 3 or frames.shape[1:] != FRAME_SHAPE or len(frames) not in (1, STACK):
            raise WireError("shape", f"frames shape {frames.shape}, want 1 or {STACK} frames")
        put(self, "frames", frames)
        put(self, "navigator_turn_deg",
            check_float("navigator_turn_deg", self.navigator_turn_deg, -180.0, 180.0))
        put(self, "reset", check_bool("reset", self.reset))
        if self.stream is None:
            if len(frames) != STACK or self.reset:
                raise WireError("value", f"without a stream, send all {STACK} frames, no reset")
        else:
            put(self, "stream", check_str("stream", self.stream, MAX_STREAM))


@dataclass(frozen=True, eq=False)
class PolicyReply:
    """The policy service's answer: the action, its Q-values, and what the drone should do."""

    action: int
    q_values: np.ndarray
    """float32 (13,): Q(s, a) for every action."""
    turn_deg: float
    yaw_rate_deg_s: float
    climb_m_s: float
    """The action's climb; a policy whose card has a navigator climb adds it (docs/policy.md)."""
    forward_m_s: float
    policy_version: int
    """The weights version of the checkpoint the service flies (0: an untrained network)."""

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "action", check_int("action", self.action, 0, NUM_ACTIONS - 1))
        with np.errstate(over="ignore"):
            q = check_array("q_values", self.q_values, "f", (NUM_ACTIONS,)).astype(np.float32)
        if not np.isfinite(q).all():
            raise WireError("value", "non-finite Q-values")
        put(self, "q_values", q)
        for name in ("turn_deg", "yaw_rate_deg_s", "climb_m_s", "forward_m_s"):
            put(self, name, check_float(name, getattr(self, name)))
        put(self, "policy_version", check_int("policy_version", self.policy_version))


@dataclass(frozen=True)
class PolicyError:
    """The policy service could not answer a request: why (one of `REASONS`) and a detail."""

    reason: str
    detail: str

    def __post_init__(self) -> None:
        if self.reason not in REASONS:
            raise WireError("value", f"reason {self.reason!r} is not one of {sorted(REASONS)}")
        detail = self.detail[:MAX_DETAIL] if isinstance(self.detail, str) else self.detail
        object.__setattr__(self, "detail", check_str("detail", detail, MAX_DETAIL))


@dataclass(frozen=True)
class PolicyInfo:
    """What the policy service flies: `card` is the JSON of `common.spec.policy_card` plus
    where the policy came from."""

    card: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "card", check_str("card", self.card, MAX_CARD))


Message = (TransitionBatch | EpisodeSummary | Weights | CheckpointAnnouncement | RunFinished
           | EvalReport | PolicyRequest | PolicyReply | PolicyError | PolicyInfo)
