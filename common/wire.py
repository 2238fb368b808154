"""The quadnav wire format, schema version 3: every byte that crosses the network (SPEC §3).

A message is ONE msgpack value (https://github.com/msgpack/msgpack/blob/master/spec.md; weights
are a msgpack header and raw data, below): a map with string keys holding exactly the fields of
its kind, no more and no fewer (a new field means a new `SCHEMA_VERSION`; decoders reject
unknown fields rather than guess). Field order is not significant. No pickle, no extension
types. Field types below:

- ``int``: a msgpack integer in [0, 2**63 - 1] unless a range is given. Never a bool.
- ``float``: a msgpack float (encoders write float 64; decoders also accept an integer); always
  finite (NaN and +-inf are rejected).
- ``bool``: msgpack true/false. ``str``: msgpack str, UTF-8. ``nil``: msgpack nil.
- ``bin(N)``: msgpack bin of exactly N bytes. Arrays travel as raw bytes in C (row-major) order;
  multi-byte numbers are little-endian (IEEE 754 binary32 for float32).

Every message has ``"v"`` (int, = 3) and ``"kind"`` (str, one of the kinds below). The other
fields, per kind (`MAX_BYTES` is the largest message of each kind a receiver accepts):

``"transitions"`` (key ``ns/transitions/<actor>``, <= 1 MiB): n = 1..64 consecutive env steps of
ONE episode of one actor. Let F = 80*80 = 6400 bytes (one depth frame, 80 rows of 80 uint8
pixels, 0 = near .. 255 = 20 m).
  - ``actor`` int: the actor id (the key's id). ``episode`` int: the actor's episode counter.
  - ``seq`` int: the actor's number of the first transition of this batch. An actor process
    numbers its transitions 0, 1, 2, ... from its start; the next batch has seq + n. A receiver
    that sees a seq above the one it expects has lost transitions; one below: the actor restarted.
  - ``first_frame`` bin(F) or nil: the frame of the reset observation, present iff this batch
    starts the episode. Observation stacks are 4 frames, at reset this frame repeated 4 times.
  - ``frames`` bin(n*F): frame i (bytes [i*F, (i+1)*F)) is the new frame seen after step i.
    Each frame travels once; the receiver rebuilds obs/next_obs stacks from the episode's frames.
  - ``actions`` bin(n): uint8 each, action i, in [0, 13).
  - ``rewards`` bin(4*n): float32 little-endian each, reward of step i, finite.
  - ``terminated``, ``truncated`` bin(n) each: uint8 0 or 1 per step (Gymnasium's flags).
    Only the last step of a batch may have either set; a batch that sets one ends the episode.

``"episode"`` (key ``ns/episodes/<actor>``, <= 64 KiB): an actor's summary of a finished episode.
  ``actor`` int, ``episode`` int, ``steps`` int (env steps in the episode), ``episode_return``
  float (sum of rewards), ``collided``, ``reached_goal``, ``truncated`` bool, ``transitions_sent``
  int (transitions this actor process published so far, this episode included),
  ``weights_version`` int >= -1 (the weights the actor flew with; -1: none received yet),
  ``epsilon`` float in [0, 1], ``steps_per_s`` float >= 0 (the actor's env steps per second),
  ``weights_rejected`` int (malformed weights messages this actor process dropped so far).

``"weights"`` (key ``ns/weights`` and query ``ns/weights/latest``, <= 16 MiB) is the one kind
that is not a single msgpack value, so that its 3.6 MB of float32 are checked and loaded straight
from the payload, never copied by a decoder: a msgpack map (the *header*, <= 2 MiB), then zero
bytes up to the next multiple of 16 bytes from the start of the payload (0..15 of them, so that
the data is aligned), then the tensors' data, concatenated in order, to the end of the payload.
The header's fields:
  - ``version`` int (increases with each publication of a learner run), ``env_steps`` int (env
    steps the learner had ingested), ``epsilon`` float in [0, 1] (the ε actors should use now),
    ``env_steps_allowed`` int (the env-step count, all actors together, beyond which training
    would fall behind the replay ratio: actors that pace themselves wait before it; 2**63 - 1
    when the learner does not ask for pacing).
  - ``tensors``: array (at most 1024) of maps, each exactly ``{"name": str (1..256 chars, unique),
    "shape": array of at most 8 ints in [0, 2**31)}``. Tensor i's data is the next
    4 * product(shape) bytes after tensor i-1's: float32 little-endian, finite, C order. The
    data of all tensors must end exactly at the end of the payload.
  - ``checksum`` bin(8): XXH3-64 (seed 0, as uint64 LE) over, for each tensor in order: name
    length in UTF-8 bytes (uint32 LE), the name's UTF-8 bytes, ndim (uint32 LE), each dim
    (uint64 LE), then its data bytes. It catches corruption and truncation, not tampering:
    authenticity is the transport's job (TLS and access control, docs/deployment.md). Version 1
    used BLAKE2b-128, version 2 CRC-32 (and carried each tensor's data as a msgpack bin in its
    map); XXH3 checks 3.6 MB in 0.05 ms against CRC-32's 0.85 ms (docs/benchmarks.md).

``"checkpoint"`` (key ``ns/checkpoints``, <= 64 KiB): ``path`` str (1..4096 chars, where the
learner wrote it), ``flights`` int (training flights so far), ``env_steps`` int,
``weights_version`` int.

``"eval_report"`` (key ``ns/eval_reports``, <= 256 KiB): ``checkpoint`` str (1..4096 chars),
``flights_trained`` int, ``metrics`` map (at most 256) of str (1..128 chars) to float.

A decoder checks, in this order: size (before unpacking), msgpack well-formedness, top-level
map (for weights: the header), version, kind, field set, then each field; the first failure
raises `WireError` with a `reason` from `REASONS`. Decoded arrays, `Weights.tensors` included,
are read-only views over the payload's bytes: nothing is copied until a receiver loads them.
"""

from __future__ import annotations

import io
import math
import struct
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
import xxhash

SCHEMA_VERSION = 3
FRAME_SHAPE = (80, 80)
FRAME_BYTES = FRAME_SHAPE[0] * FRAME_SHAPE[1]
NUM_ACTIONS = 13
MAX_BATCH = 64
MAX_INT = 2**63 - 1
MAX_BYTES = {"transitions": 1 << 20, "episode": 64 << 10, "weights": 16 << 20,
             "checkpoint": 64 << 10, "eval_report": 256 << 10}
#: Why a message was rejected; receivers count rejections by these (SPEC §3 validation).
REASONS = frozenset({"garbage", "version", "kind", "schema", "shape", "value", "oversized",
                     "checksum"})
_MAX_TENSORS, _MAX_NDIM, _MAX_NAME, _MAX_PATH, _MAX_METRICS = 1024, 8, 256, 4096, 256
_WEIGHTS_HEADER_MAX, _ALIGN = 2 << 20, 16


class WireError(ValueError):
    """A message that must be dropped; `reason` (one of `REASONS`) is what receivers count."""

    def __init__(self, reason: str, detail: str) -> None:
        assert reason in REASONS, reason
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# --- field checks, shared by construction (a sender's bug) and decoding (a bad message)

def _int(name: str, x: Any, lo: int = 0, hi: int = MAX_INT) -> int:
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)):
        raise WireError("schema", f"{name} must be an int, got {type(x).__name__}")
    if not lo <= x <= hi:
        raise WireError("value", f"{name}={x} outside [{lo}, {hi}]")
    return int(x)


def _float(name: str, x: Any, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise WireError("schema", f"{name} must be a float, got {type(x).__name__}")
    try:
        x = float(x)
    except OverflowError:
        x = math.inf
    if not (math.isfinite(x) and lo <= x <= hi):
        raise WireError("value", f"{name}={x} not finite or outside [{lo}, {hi}]")
    return x


def _bool(name: str, x: Any) -> bool:
    if not isinstance(x, (bool, np.bool_)):
        raise WireError("schema", f"{name} must be a bool, got {type(x).__name__}")
    return bool(x)


def _str(name: str, x: Any, max_len: int) -> str:
    if not isinstance(x, str):
        raise WireError("schema", f"{name} must be a str, got {type(x).__name__}")
    if not 1 <= len(x) <= max_len:
        raise WireError("value", f"{name} must have 1..{max_len} chars, has {len(x)}")
    return x


def _array(name: str, x: Any, kinds: str, shape: tuple[int, ...]) -> np.ndarray:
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

    def __post_init__(self) -> None:
        put = object.__setattr__
        for name in ("actor", "seq", "episode"):
            put(self, name, _int(name, getattr(self, name)))
        frames = np.asarray(self.frames)
        if frames.dtype != np.uint8:
            raise WireError("schema", f"frames have dtype {frames.dtype}, want uint8")
        n = frames.shape[0] if frames.ndim == 3 else 0
        if frames.shape[1:] != FRAME_SHAPE or not 1 <= n <= MAX_BATCH:
            raise WireError("shape", f"frames shape {frames.shape}, want (1..{MAX_BATCH}, 80, 80)")
        put(self, "frames", frames)
        if self.first_frame is not None:
            first = _array("first_frame", self.first_frame, "u", FRAME_SHAPE)
            if first.dtype != np.uint8:
                raise WireError("schema", f"first_frame has dtype {first.dtype}, want uint8")
            put(self, "first_frame", first)
        actions = _array("actions", self.actions, "ui", (n,))
        if n and not (actions.min() >= 0 and actions.max() < NUM_ACTIONS):
            raise WireError("value", f"actions outside [0, {NUM_ACTIONS}): {actions.tolist()}")
        put(self, "actions", actions.astype(np.uint8, copy=False))
        with np.errstate(over="ignore"):  # a float64 beyond float32's range becomes inf: caught
            rewards = _array("rewards", self.rewards, "fiu", (n,)).astype(np.float32, copy=False)
        if not np.isfinite(rewards).all():
            raise WireError("value", f"non-finite reward: {rewards.tolist()}")
        put(self, "rewards", rewards)
        for name in ("terminated", "truncated"):
            flags = _array(name, getattr(self, name), "biu", (n,))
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

    def __post_init__(self) -> None:
        put = object.__setattr__
        for name in ("actor", "episode", "steps", "transitions_sent", "weights_rejected"):
            put(self, name, _int(name, getattr(self, name)))
        put(self, "weights_version", _int("weights_version", self.weights_version, lo=-1))
        put(self, "episode_return", _float("episode_return", self.episode_return))
        put(self, "epsilon", _float("epsilon", self.epsilon, 0.0, 1.0))
        put(self, "steps_per_s", _float("steps_per_s", self.steps_per_s, 0.0))
        for name in ("collided", "reached_goal", "truncated"):
            put(self, name, _bool(name, getattr(self, name)))


@dataclass(frozen=True, eq=False)
class Weights:
    """A version of the value network: named float32 tensors, in state-dict order."""

    version: int
    tensors: dict[str, np.ndarray]
    env_steps: int
    epsilon: float
    env_steps_allowed: int = MAX_INT

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "version", _int("version", self.version))
        put(self, "env_steps", _int("env_steps", self.env_steps))
        put(self, "env_steps_allowed", _int("env_steps_allowed", self.env_steps_allowed))
        put(self, "epsilon", _float("epsilon", self.epsilon, 0.0, 1.0))
        if not isinstance(self.tensors, dict) or len(self.tensors) > _MAX_TENSORS:
            raise WireError("schema", f"tensors must be a dict of at most {_MAX_TENSORS}")
        tensors = {}
        for name, t in self.tensors.items():
            _str("tensor name", name, _MAX_NAME)
            a = np.asarray(t)
            if a.dtype.kind != "f":
                raise WireError("schema", f"tensor {name!r} has dtype {a.dtype}, want float")
            if a.ndim > _MAX_NDIM or any(d >= 2**31 for d in a.shape):
                raise WireError("shape", f"tensor {name!r} has shape {a.shape}")
            with np.errstate(over="ignore"):
                a = np.ascontiguousarray(a, dtype=np.float32)
            if not np.isfinite(a).all():
                raise WireError("value", f"tensor {name!r} has NaN or inf")
            tensors[name] = a
        put(self, "tensors", tensors)

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """The tensors' shapes: what a receiver passes as `expected_shapes`."""
        return {name: tuple(t.shape) for name, t in self.tensors.items()}


@dataclass(frozen=True)
class CheckpointAnnouncement:
    """The learner wrote a checkpoint at `path` (the evaluator's `--follow` picks it up)."""

    path: str
    flights: int
    env_steps: int
    weights_version: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", _str("path", self.path, _MAX_PATH))
        for name in ("flights", "env_steps", "weights_version"):
            object.__setattr__(self, name, _int(name, getattr(self, name)))


@dataclass(frozen=True)
class EvalReport:
    """The evaluator's test-flight results for one checkpoint (SPEC §4)."""

    checkpoint: str
    flights_trained: int
    metrics: dict[str, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "checkpoint", _str("checkpoint", self.checkpoint, _MAX_PATH))
        object.__setattr__(self, "flights_trained", _int("flights_trained", self.flights_trained))
        if not isinstance(self.metrics, dict) or len(self.metrics) > _MAX_METRICS:
            raise WireError("schema", f"metrics must be a map of at most {_MAX_METRICS}")
        metrics = {_str("metric name", k, 128): _float(f"metric {k!r}", v)
                   for k, v in self.metrics.items()}
        object.__setattr__(self, "metrics", metrics)


Message = TransitionBatch | EpisodeSummary | Weights | CheckpointAnnouncement | EvalReport
_FIELDS = {
    "transitions": ("actor", "seq", "episode", "first_frame", "frames", "actions", "rewards",
                    "terminated", "truncated"),
    "episode": ("actor", "episode", "steps", "episode_return", "collided", "reached_goal",
                "truncated", "transitions_sent", "weights_version", "epsilon", "steps_per_s",
                "weights_rejected"),
    "weights": ("version", "env_steps", "epsilon", "env_steps_allowed", "tensors", "checksum"),
    "checkpoint": ("path", "flights", "env_steps", "weights_version"),
    "eval_report": ("checkpoint", "flights_trained", "metrics"),
}


def _checksum(tensors: list[tuple[str, tuple[int, ...], Any]]) -> bytes:
    h = xxhash.xxh3_64()
    for name, shape, data in tensors:
        raw = name.encode("utf-8")
        h.update(struct.pack("<I", len(raw)) + raw + struct.pack(
            f"<I{len(shape)}Q", len(shape), *shape))
        h.update(data)
    return struct.pack("<Q", h.intdigest())


def frame_weights(header: dict[str, Any], data: list[Any]) -> bytes:
    """The weights framing: the msgpack `header`, zero padding to a multiple of 16 bytes, then
    each of `data` (bytes-like) in order. `encode` uses it; tests build bad messages with it."""
    head = msgpack.packb(header, use_bin_type=True)
    return b"".join([head, bytes(-len(head) % _ALIGN), *data])


def encode(msg: Message) -> bytes:
    """The wire bytes of `msg` (validated when it was constructed)."""
    head: dict[str, Any] = {"v": SCHEMA_VERSION}
    if isinstance(msg, TransitionBatch):
        first = None if msg.first_frame is None else msg.first_frame.tobytes()
        rewards = msg.rewards.astype("<f4", copy=False).tobytes()
        body = {"kind": "transitions", "actor": msg.actor, "seq": msg.seq,
                "episode": msg.episode, "first_frame": first, "frames": msg.frames.tobytes(),
                "actions": msg.actions.tobytes(), "rewards": rewards,
                "terminated": msg.terminated.view(np.uint8).tobytes(),
                "truncated": msg.truncated.view(np.uint8).tobytes()}
    elif isinstance(msg, Weights):
        # Views, not copies: the one copy of each tensor's bytes is into the payload.
        raw = [(n, t.shape, memoryview(t.astype("<f4", copy=False).reshape(-1).view(np.uint8)))
               for n, t in msg.tensors.items()]
        return frame_weights({
            **head, "kind": "weights", "version": msg.version, "env_steps": msg.env_steps,
            "epsilon": msg.epsilon, "env_steps_allowed": msg.env_steps_allowed,
            "checksum": _checksum(raw),
            "tensors": [{"name": n, "shape": list(s)} for n, s, _ in raw]}, [d for *_, d in raw])
    elif isinstance(msg, (EpisodeSummary, CheckpointAnnouncement, EvalReport)):
        kind = {EpisodeSummary: "episode", CheckpointAnnouncement: "checkpoint",
                EvalReport: "eval_report"}[type(msg)]
        body = {"kind": kind, **{f: getattr(msg, f) for f in _FIELDS[kind]}}
    else:
        raise TypeError(f"not a wire message: {type(msg).__name__}")
    return msgpack.packb({**head, **body}, use_bin_type=True)


def _unpack(data: bytes, kind: str) -> dict[str, Any]:
    """The checked top-level map of a `kind` message: size, msgpack, version, kind, fields."""
    _check_size(data, kind)
    try:
        m = msgpack.unpackb(data, **_unpack_limits(MAX_BYTES[kind]))
    except Exception as e:  # msgpack raises ValueError subclasses, TypeError, UnicodeError
        raise _not_msgpack(e) from None
    return _checked_map(m, kind)


def _unpack_weights_header(data: bytes) -> tuple[dict[str, Any], int]:
    """The checked header map of a weights message and the offset where it ends. Only the
    header is read (from a stream over `data`, in chunks): the tensor data is not copied."""
    _check_size(data, "weights")
    unpacker = msgpack.Unpacker(io.BytesIO(data), read_size=16 << 10,
                                **_unpack_limits(_WEIGHTS_HEADER_MAX))
    try:
        m = unpacker.unpack()
    except Exception as e:  # as `_unpack`, plus OutOfData for a header cut short
        raise _not_msgpack(e) from None
    if unpacker.tell() > _WEIGHTS_HEADER_MAX:
        raise WireError("oversized", f"weights header of {unpacker.tell()} bytes > "
                                     f"{_WEIGHTS_HEADER_MAX}")
    return _checked_map(m, "weights"), unpacker.tell()


def _check_size(data: bytes, kind: str) -> None:
    if len(data) > MAX_BYTES[kind]:
        raise WireError("oversized", f"{kind} message of {len(data)} bytes > {MAX_BYTES[kind]}")


def _unpack_limits(max_bin: int) -> dict[str, Any]:
    return {"raw": False, "strict_map_key": True, "use_list": True, "max_bin_len": max_bin,
            "max_str_len": 4 * _MAX_PATH, "max_ext_len": 0, "max_array_len": _MAX_TENSORS,
            "max_map_len": _MAX_METRICS}


def _not_msgpack(e: Exception) -> WireError:
    reason = "oversized" if "exceeds max" in str(e) else "garbage"
    return WireError(reason, f"not a msgpack message: {type(e).__name__}: {e}")


def _checked_map(m: Any, kind: str) -> dict[str, Any]:
    if not isinstance(m, dict):
        raise WireError("schema", f"top level is a {type(m).__name__}, not a map")
    if type(m.get("v")) is not int:
        raise WireError("schema", f"no int schema version 'v': {m.get('v')!r}")
    if m["v"] != SCHEMA_VERSION:
        raise WireError("version", f"schema version {m['v']}, this build reads {SCHEMA_VERSION}")
    if m.get("kind") != kind:
        raise WireError("kind", f"kind {m.get('kind')!r}, expected {kind!r}")
    want = {"v", "kind", *_FIELDS[kind]}
    if set(m) != want:
        missing, extra = sorted(want - set(m)), sorted(set(m) - want, key=str)
        raise WireError("schema", f"{kind}: missing fields {missing}, unexpected {extra}")
    return m


def _bin(m: dict[str, Any], name: str, size: int | None = None) -> bytes:
    x = m[name]
    if not isinstance(x, bytes):
        raise WireError("schema", f"{name} must be bin, got {type(x).__name__}")
    if size is not None and len(x) != size:
        raise WireError("shape", f"{name} has {len(x)} bytes, want {size}")
    return x


def decode_transitions(data: bytes) -> TransitionBatch:
    """A checked `TransitionBatch`, or `WireError`; its arrays are read-only views."""
    m = _unpack(data, "transitions")
    n = len(_bin(m, "actions"))
    if not 1 <= n <= MAX_BATCH:
        raise WireError("shape", f"batch of {n} transitions, want 1..{MAX_BATCH}")
    first = None
    if m["first_frame"] is not None:
        first = np.frombuffer(_bin(m, "first_frame", FRAME_BYTES), np.uint8).reshape(FRAME_SHAPE)
    frames = np.frombuffer(_bin(m, "frames", n * FRAME_BYTES), np.uint8)
    return TransitionBatch(
        actor=m["actor"], seq=m["seq"], episode=m["episode"], first_frame=first,
        frames=frames.reshape(n, *FRAME_SHAPE), actions=np.frombuffer(m["actions"], np.uint8),
        rewards=np.frombuffer(_bin(m, "rewards", 4 * n), "<f4"),
        terminated=np.frombuffer(_bin(m, "terminated", n), np.uint8),
        truncated=np.frombuffer(_bin(m, "truncated", n), np.uint8))


def decode_episode(data: bytes) -> EpisodeSummary:
    """A checked `EpisodeSummary`, or `WireError`."""
    m = _unpack(data, "episode")
    return EpisodeSummary(**{f: m[f] for f in _FIELDS["episode"]})


def decode_weights(data: bytes,
                   expected_shapes: dict[str, tuple[int, ...]] | None = None) -> Weights:
    """Checked `Weights` (checksum verified), or `WireError`.

    `expected_shapes` (name -> shape of the receiver's network) turns a learner/actor network
    mismatch into a counted `"shape"` rejection instead of a crash in `load_state_dict`.
    """
    m, end = _unpack_weights_header(data)
    if not isinstance(m["tensors"], list):
        raise WireError("schema", "tensors must be an array")
    start = end + (-end % _ALIGN)
    if data[end:start] != bytes(start - end):
        raise WireError("garbage", "the padding after the header is not zero bytes")
    view, offset = memoryview(data), start
    raw: list[tuple[str, tuple[int, ...], memoryview]] = []
    for i, t in enumerate(m["tensors"]):
        if not isinstance(t, dict) or set(t) != {"name", "shape"}:
            raise WireError("schema", f"tensor {i} must be a map of name, shape")
        name = _str(f"tensor {i} name", t["name"], _MAX_NAME)
        shape = t["shape"]
        if not isinstance(shape, list) or len(shape) > _MAX_NDIM:
            raise WireError("schema", f"tensor {name!r} shape must be an array of <= {_MAX_NDIM}")
        shape = tuple(_int(f"tensor {name!r} dim", d, hi=2**31 - 1) for d in shape)
        size = 4 * math.prod(shape)
        raw.append((name, shape, view[offset:offset + size]))
        offset += size
    if offset != len(data):
        raise WireError("shape", f"{len(data) - start} bytes of tensor data, the shapes "
                                 f"need {offset - start}")
    if len({name for name, _, _ in raw}) != len(raw):
        raise WireError("schema", "duplicate tensor names")
    if _bin(m, "checksum", 8) != _checksum(raw):
        raise WireError("checksum", "tensor data does not match the checksum")
    tensors = {n: np.frombuffer(d, "<f4").reshape(s) for n, s, d in raw}
    weights = Weights(version=m["version"], tensors=tensors, env_steps=m["env_steps"],
                      epsilon=m["epsilon"], env_steps_allowed=m["env_steps_allowed"])
    if expected_shapes is not None:
        got = weights.shapes()
        want = {k: tuple(v) for k, v in expected_shapes.items()}
        if got != want:
            bad = sorted(k for k in got.keys() | want.keys() if got.get(k) != want.get(k))
            raise WireError("shape", "tensors differ from the expected network: " + ", ".join(
                f"{k}: got {got.get(k)}, want {want.get(k)}" for k in bad[:8]))
    return weights


def decode_checkpoint(data: bytes) -> CheckpointAnnouncement:
    """A checked `CheckpointAnnouncement`, or `WireError`."""
    m = _unpack(data, "checkpoint")
    return CheckpointAnnouncement(**{f: m[f] for f in _FIELDS["checkpoint"]})


def decode_eval_report(data: bytes) -> EvalReport:
    """A checked `EvalReport`, or `WireError`."""
    m = _unpack(data, "eval_report")
    return EvalReport(**{f: m[f] for f in _FIELDS["eval_report"]})
