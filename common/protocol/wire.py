"""The quadnav wire format: every byte that crosses the network.

This docstring is the format's definition: a peer in any language can be written from it
(`docs/design.md` §3 says why it is shaped so). The key each kind travels on is in
`common.protocol.routes`.

A message is ONE msgpack value (https://github.com/msgpack/msgpack/blob/master/spec.md; weights
are a msgpack header and raw data, below): a map with string keys holding exactly the fields of
its kind, no more and no fewer (a changed field means a new version of that kind, in
`SCHEMA_VERSIONS`; decoders reject unknown fields rather than guess). Field order is not
significant. No pickle, no extension types. Field types below:

- ``int``: a msgpack integer in [0, 2**63 - 1] unless a range is given. Never a bool.
- ``float``: a msgpack float (encoders write float 64; decoders also accept an integer); always
  finite (NaN and +-inf are rejected).
- ``bool``: msgpack true/false. ``str``: msgpack str, UTF-8. ``nil``: msgpack nil.
- ``bin(N)``: msgpack bin of exactly N bytes. Arrays travel as raw bytes in C (row-major) order;
  multi-byte numbers are little-endian (IEEE 754 binary32 for float32).

Every message has ``"kind"`` (str, one of the kinds below) and ``"v"`` (int, that kind's schema
version, `SCHEMA_VERSIONS`: 8 for ``"episode"``, 7 for every other kind now). Each kind has
its own version, so that a change to one kind leaves the peers that exchange only others
working (a drone's policy client and the training messages). The other fields, per kind
(`MAX_BYTES` is the largest message of each kind a receiver accepts):

``"transitions"`` (key ``ns/transitions/<actor>``, <= 1 MiB): n = 1..64 consecutive env steps of
ONE episode of one actor. Let F = 80*80 = 6400 bytes: one depth frame, 80 rows of 80 uint8
pixels, row-major, top row first; pixel p is a depth of p * 20 / 255 m along the camera axis
(0 = nearest, 255 = 20 m or farther).
  - ``actor`` int: the actor id (the key's id). ``episode`` int: the actor's episode counter.
  - ``weights_version`` int >= -1: the weights version the actor flew this batch's last step
    with (-1: none yet); the learner's policy-lag metrics come from it.
  - ``seq`` int: the actor's number of the first transition of this batch. An actor process
    numbers its transitions 0, 1, 2, ... from its start; the next batch has seq + n. A receiver
    that sees a seq above the one it expects has lost transitions; one below: the actor restarted.
  - ``first_frame`` bin(F) or nil: the frame of the reset observation, present iff this batch
    starts the episode.
  - ``frames`` bin(n*F): frame i (bytes [i*F, (i+1)*F)) is the new frame seen after step i.
    Each frame travels once; the receiver rebuilds the observations from the episode's frames.
    Number the episode's frames f_0 = first_frame, then f_1, f_2, ... in the order they arrive
    (the first batch's frame 0 is f_1). The observation after t steps is the stack of 4 frames
    (f_{t-3}, f_{t-2}, f_{t-1}, f_t), oldest first, where f_j for j < 0 is f_0 (at reset the
    first frame repeated 4 times). Step t + 1 goes from the observation after t steps to the
    one after t + 1.
  - ``first_state`` bin(12) or nil, present iff ``first_frame`` is: the flight state at the
    reset, 3 float32 little-endian, finite: the goal's height above the drone (m, negative
    below it), the horizontal distance to the goal (m), and the range straight down to
    whatever is below (m, at most 8) (`common.spec.FLIGHT_STATE`).
  - ``states`` bin(12*n): the flight state after step i (bytes [12i, 12(i+1))), as
    ``first_state``. The observation after t steps goes with the state after t steps. (A
    peer that knows no flight state sends zeros; a run whose network takes it needs them.)
  - ``actions`` bin(n): uint8 each, action i, in [0, 13) (the table in `common.spec`).
  - ``rewards`` bin(4*n): float32 little-endian each, reward of step i, finite.
  - ``terminated``, ``truncated`` bin(n) each: uint8 0 or 1 per step (Gymnasium's flags).
    Only the last step of a batch may have either set; a batch that sets one ends the episode.
  - ``experts`` bin(n): uint8 each, the action a planner that knows the layout would take at
    step i's observation, in [0, 13), or 255 (`common.spec.NO_ACTION`) where it gave none: a
    demonstration flight's actions (`demo_fraction`), the planner's advice on a labelled step
    of the network's flights (`expert_labels`). The learner's `demo_loss` applies to them.

``"episode"`` (key ``ns/episodes/<actor>``, <= 64 KiB): an actor's summary of a finished episode.
  ``actor`` int, ``episode`` int, ``steps`` int (env steps in the episode), ``episode_return``
  float (sum of rewards), ``collided``, ``reached_goal``, ``truncated`` bool, ``transitions_sent``
  int (transitions this actor process published so far, this episode included),
  ``weights_version`` int >= -1 (the weights the actor flew with; -1: none received yet),
  ``epsilon`` float in [0, 1], ``steps_per_s`` float >= 0 (the actor's env steps per second),
  ``weights_rejected`` int (malformed weights messages this actor process dropped so far),
  ``demonstration`` bool (the planner that knows the layout flew it, not the network).

``"weights"`` (key ``ns/weights`` and query ``ns/weights/latest``, <= 16 MiB) is the one kind
that is not a single msgpack value, so that its 3.6 MB of float32 are checked and loaded straight
from the payload, never copied by a decoder: a msgpack map (the *header*, <= 2 MiB), then zero
bytes up to the next multiple of 16 bytes from the start of the payload (0..15 of them, so that
the data is aligned), then the tensors' data, concatenated in order, to the end of the payload.
The header's fields:
  - ``version`` int: 1 for a learner run's first publication, one more for each after it. A
    learner resumed from a checkpoint (``--resume``) continues from the checkpoint's version;
    one started afresh numbers from 1 again (its ``env_steps`` are then lower).
  - ``env_steps`` int: the env steps of all actors the learner had received.
  - ``epsilon`` float in [0, 1]: the ε of the learner's schedule now. An actor flies with it or,
    when its preset sets ``per_actor_eps``, with epsilon ** (1 + 7 i / (N - 1)) for its rank i
    of N actors (Ape-X; rank 0 explores most).
  - ``actors`` array (at most 1024) of ints, strictly increasing: the ids of the actors whose
    liveliness tokens the learner sees. They give each actor its rank and the cluster size:
    an actor takes this list with its own id added (if missing), N = its length, i = its own
    id's position. Actors joining and leaving change the ranks from the next version on.
  - ``env_steps_allowed`` int: the env-step count of all actors together beyond which training
    would fall behind the replay ratio; 2**63 - 1 when the learner does not ask for pacing. An
    actor that paces itself takes a step only while env_steps + N * s < env_steps_allowed, s
    being its own steps since these weights reached it; otherwise it sends what it holds and
    waits for newer weights.
  - ``tensors``: array (at most 1024) of maps, each exactly ``{"name": str (1..256 chars, unique),
    "shape": array of at most 8 ints in [0, 2**31)}``. Tensor i's data is the next
    4 * product(shape) bytes after tensor i-1's: float32 little-endian, finite, C order. The
    data of all tensors must end exactly at the end of the payload.
  - ``checksum`` bin(8): XXH3-64 (seed 0) over, for each tensor in order: the name's length in
    UTF-8 bytes (uint32 LE), the name's UTF-8 bytes, ndim (uint32 LE), each dim (uint64 LE),
    then its data bytes; the 64-bit hash value is stored little-endian (Python's xxhash:
    ``struct.pack("<Q", xxh3_64(...).intdigest())``, which is NOT its big-endian ``digest()``).
    It catches corruption and truncation, not tampering: authenticity is the transport's job
    (TLS and access control, docs/deployment.md). Version 1 used BLAKE2b-128, version 2 CRC-32
    (and carried each tensor's data as a msgpack bin in its map); XXH3 checks 3.6 MB in 0.05 ms
    against CRC-32's 0.85 ms (docs/benchmarks.md).
  The learner's network (`common.network.QNetwork`, docs/design.md §2.1) has these 10 tensors,
  in this order: ``conv1.weight`` (32, 4, 8, 8), ``conv1.bias`` (32), ``conv2.weight``
  (64, 32, 4, 4), ``conv2.bias`` (64), ``conv3.weight`` (64, 64, 3, 3), ``conv3.bias`` (64),
  ``fc1.weight`` (512, 1600), ``fc1.bias`` (512), ``fc2.weight`` (13, 512), ``fc2.bias`` (13).
  With the flight state (the ``flight_state`` option), ``fc1.weight`` is (512, 1603): its last
  3 inputs are the flight state, each divided by 8, 40 and 8 m.
  Convolution weights are (out channels, in channels, kernel rows, kernel columns), whatever
  memory layout a process computes in; a fully connected weight is (out, in): y = W x + b. The
  1600 inputs of fc1 are the last pooled map (64 channels of 5x5) flattened channel by
  channel, each channel row by row. The network's input is the observation divided by 255.

``"checkpoint"`` (key ``ns/checkpoints``, <= 64 KiB): ``path`` str (1..4096 chars, where the
learner wrote it), ``flights`` int (training flights so far), ``env_steps`` int,
``weights_version`` int.

``"finished"`` (key ``ns/finished``, <= 64 KiB): the learner has trained all its flights and
wrote its last checkpoint: ``flights`` int, ``env_steps`` int, ``checkpoint`` str (1..4096
chars, the last checkpoint's path). Actors stop flying, send what they hold and exit; a
following evaluator evaluates the checkpoints it has, writes its report and exits. A learner
resumed on a finished run sends it again.

``"eval_report"`` (key ``ns/eval_reports``, <= 256 KiB): ``checkpoint`` str (1..4096 chars),
``flights_trained`` int, ``metrics`` map (at most 256) of str (1..128 chars) to float.

The policy service (`quadnav serve`) answers queries on ``ns/policy`` (the query's payload is a
request, the reply an answer) and ``ns/policy/info`` (no payload; the reply is an info):

``"policy_request"`` (<= 64 KiB): ``frames`` bin(k*F), k = 4 (a whole observation, oldest frame
first) or 1 (a stream's new frame); ``navigator_turn_deg`` float in [-180, 180] (the turn that
would face the goal now, left positive); ``flight_state`` bin(12) or nil (the flight state
now, as in ``transitions``; a policy trained with it needs it); ``stream`` str (1..128 chars)
or nil; ``reset`` bool.
With a stream, the service keeps that stream's stack: k = 1 pushes the frame (``reset``: the
stack becomes the frame 4 times, as at a flight's start; a stream it does not know must be
reset), k = 4 replaces the stack. Without a stream, k must be 4 and ``reset`` false. A client
names a stream per flight; the service forgets the least recently used beyond 1,024.

``"policy_reply"`` (<= 4 KiB): ``action`` int in [0, 13), ``q_values`` bin(52) (13 float32 LE),
``turn_deg`` float (navigator_turn_deg plus the action's turn), ``yaw_rate_deg_s`` float
(turn_deg over the 0.5 s decision period), ``climb_m_s`` float, ``forward_m_s`` float,
``policy_version`` int (the weights version of the checkpoint served).

``"policy_error"`` (<= 4 KiB), the answer to a request that cannot be answered: ``reason`` str
(one of the reasons below), ``detail`` str (1..1024 chars).

``"policy_info"`` (<= 64 KiB): ``card`` str, a JSON object: the input, output, camera, action
table, speeds, decision period and step limit the policy needs (the sidecar file of an exported
network, docs/policy.md), plus ``checkpoint``, ``flights_trained``, ``weights_version`` and
``networks`` (how many fly as one: 1, or an ensemble's K).

The weights queryable ``ns/weights/latest`` answers with the learner's newest weights message,
byte for byte. A learner publishes its first version before it declares the queryable, so it
always has one to give; a query that no learner hears gets no reply at all.

A decoder checks, in this order: size (before unpacking), msgpack well-formedness, top-level
map (for weights: the header), kind, version, field set, then each field; the first failure
raises `WireError` with one of these reasons, which receivers count (`REASONS`):
  - ``oversized``: more bytes than `MAX_BYTES` allows the kind, or a msgpack item over a limit;
  - ``garbage``: not msgpack, truncated, or non-zero weights padding;
  - ``kind``: ``"kind"`` is not the kind expected on the key;
  - ``version``: ``"v"`` is not the kind's version in `SCHEMA_VERSIONS`;
  - ``schema``: missing or extra fields, or a field of the wrong type;
  - ``shape``: bytes or dims that do not fit (frames, rewards, tensor data, the network);
  - ``value``: a value out of range, NaN or inf, or a message of one actor on another's key;
  - ``checksum``: the weights' data does not match their checksum.
Decoded arrays, `Weights.tensors` included, are read-only views over the payload's bytes:
nothing is copied until a receiver loads them.
"""
from __future__ import annotations

import io
import math
import struct
from typing import Any

import msgpack
import numpy as np
import xxhash

from common.protocol.messages import (
    MAX_BATCH,
    MAX_INT,
    MAX_METRICS,
    MAX_NAME,
    MAX_NDIM,
    MAX_PATH,
    MAX_TENSORS,
    REASONS,
    CheckpointAnnouncement,
    EpisodeSummary,
    EvalReport,
    Message,
    PolicyError,
    PolicyInfo,
    PolicyReply,
    PolicyRequest,
    RunFinished,
    TransitionBatch,
    Weights,
    WireError,
    check_int,
    check_str,
)
from common.spec import FLIGHT_STATE, FRAME_BYTES, FRAME_SHAPE, NUM_ACTIONS

__all__ = ["SCHEMA_VERSIONS", "MAX_BYTES", "MAX_BATCH", "MAX_INT", "REASONS", "WireError",
           "Message", "TransitionBatch", "EpisodeSummary", "Weights", "CheckpointAnnouncement",
           "RunFinished", "EvalReport", "PolicyRequest", "PolicyReply", "PolicyError",
           "PolicyInfo", "encode", "frame_weights", "decode_transitions", "decode_episode",
           "decode_weights", "decode_checkpoint", "decode_finished", "decode_eval_report",
           "decode_policy_request", "decode_policy_answer", "decode_policy_info"]

STATE_BYTES = 4 * len(FLIGHT_STATE)
"""One flight state: 3 float32."""
MAX_BYTES = {"transitions": 1 << 20, "episode": 64 << 10, "weights": 16 << 20,
             "checkpoint": 64 << 10, "finished": 64 << 10, "eval_report": 256 << 10,
             "policy_request": 64 << 10, "policy_reply": 4 << 10, "policy_error": 4 << 10,
             "policy_info": 64 << 10}
"""The largest message of each kind a receiver accepts, in bytes."""
_WEIGHTS_HEADER_MAX, _ALIGN = 2 << 20, 16
_FIELDS = {
    "transitions": ("actor", "weights_version", "seq", "episode", "first_frame", "frames",
                    "first_state", "states", "actions", "rewards", "terminated", "truncated",
                    "experts"),
    "episode": ("actor", "episode", "steps", "episode_return", "collided", "reached_goal",
                "truncated", "transitions_sent", "weights_version", "epsilon", "steps_per_s",
                "weights_rejected", "demonstration"),
    "weights": ("version", "env_steps", "epsilon", "env_steps_allowed", "actors", "tensors",
                "checksum"),
    "checkpoint": ("path", "flights", "env_steps", "weights_version"),
    "finished": ("flights", "env_steps", "checkpoint"),
    "eval_report": ("checkpoint", "flights_trained", "metrics"),
    "policy_request": ("frames", "navigator_turn_deg", "flight_state", "stream", "reset"),
    "policy_reply": ("action", "q_values", "turn_deg", "yaw_rate_deg_s", "climb_m_s",
                     "forward_m_s", "policy_version"),
    "policy_error": ("reason", "detail"),
    "policy_info": ("card",),
}
SCHEMA_VERSIONS = {"transitions": 7, "episode": 8, "weights": 7, "checkpoint": 7, "finished": 7,
                   "eval_report": 7, "policy_request": 7, "policy_reply": 7, "policy_error": 7,
                   "policy_info": 7}
"""Each kind's schema version, changed only with that kind's fields."""
_KINDS = {EpisodeSummary: "episode", CheckpointAnnouncement: "checkpoint", RunFinished: "finished",
          EvalReport: "eval_report", PolicyError: "policy_error", PolicyInfo: "policy_info"}
"""The kinds whose fields are plain msgpack values, as they are."""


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
    if isinstance(msg, TransitionBatch):
        first = None if msg.first_frame is None else msg.first_frame.tobytes()
        rewards = msg.rewards.astype("<f4", copy=False).tobytes()
        body = {"kind": "transitions", "actor": msg.actor,
                "weights_version": msg.weights_version, "seq": msg.seq,
                "episode": msg.episode, "first_frame": first, "frames": msg.frames.tobytes(),
                "first_state": None if msg.first_state is None else
                msg.first_state.astype("<f4", copy=False).tobytes(),
                "states": msg.states.astype("<f4", copy=False).tobytes(),
                "actions": msg.actions.tobytes(), "rewards": rewards,
                "terminated": msg.terminated.view(np.uint8).tobytes(),
                "truncated": msg.truncated.view(np.uint8).tobytes(),
                "experts": msg.experts.tobytes()}
    elif isinstance(msg, Weights):
        # Views, not copies: the one copy of each tensor's bytes is into the payload.
        raw = [(n, t.shape, memoryview(t.astype("<f4", copy=False).reshape(-1).view(np.uint8)))
               for n, t in msg.tensors.items()]
        return frame_weights({
            "v": SCHEMA_VERSIONS["weights"], "kind": "weights", "version": msg.version,
            "env_steps": msg.env_steps, "epsilon": msg.epsilon,
            "env_steps_allowed": msg.env_steps_allowed,
            "actors": list(msg.actors), "checksum": _checksum(raw),
            "tensors": [{"name": n, "shape": list(s)} for n, s, _ in raw]}, [d for *_, d in raw])
    elif isinstance(msg, PolicyRequest):
        body = {"kind": "policy_request", "frames": msg.frames.tobytes(),
                "navigator_turn_deg": msg.navigator_turn_deg, "stream": msg.stream,
                "reset": msg.reset, "flight_state": None if msg.flight_state is None else
                msg.flight_state.astype("<f4", copy=False).tobytes()}
    elif isinstance(msg, PolicyReply):
        body = {"kind": "policy_reply", **{f: getattr(msg, f) for f in _FIELDS["policy_reply"]},
                "q_values": msg.q_values.astype("<f4", copy=False).tobytes()}
    elif type(msg) in _KINDS:
        kind = _KINDS[type(msg)]
        body = {"kind": kind, **{f: getattr(msg, f) for f in _FIELDS[kind]}}
    else:
        raise TypeError(f"not a wire message: {type(msg).__name__}")
    return msgpack.packb({"v": SCHEMA_VERSIONS[body["kind"]], **body}, use_bin_type=True)


def _unpack(data: bytes, kind: str, *or_kinds: str) -> dict[str, Any]:
    """The checked top-level map of a `kind` message (or of one of `or_kinds`, as its "kind"
    says): size, msgpack, kind, version, fields."""
    _check_size(data, kind)
    try:
        m = msgpack.unpackb(data, **_unpack_limits(MAX_BYTES[kind]))
    except Exception as e:  # msgpack raises ValueError subclasses, TypeError, UnicodeError
        raise _not_msgpack(e) from None
    if or_kinds and isinstance(m, dict) and m.get("kind") in or_kinds:
        kind = m["kind"]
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
            "max_str_len": 4 * MAX_PATH, "max_ext_len": 0, "max_array_len": MAX_TENSORS,
            "max_map_len": MAX_METRICS}


def _not_msgpack(e: Exception) -> WireError:
    reason = "oversized" if "exceeds max" in str(e) else "garbage"
    return WireError(reason, f"not a msgpack message: {type(e).__name__}: {e}")


def _checked_map(m: Any, kind: str) -> dict[str, Any]:
    if not isinstance(m, dict):
        raise WireError("schema", f"top level is a {type(m).__name__}, not a map")
    if m.get("kind") != kind:
        raise WireError("kind", f"kind {m.get('kind')!r}, expected {kind!r}")
    if type(m.get("v")) is not int:
        raise WireError("schema", f"no int schema version 'v': {m.get('v')!r}")
    if m["v"] != SCHEMA_VERSIONS[kind]:
        raise WireError("version", f"{kind} schema version {m['v']}, this build reads "
                                   f"{SCHEMA_VERSIONS[kind]}")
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
    first = first_state = None
    if m["first_frame"] is not None:
        first = np.frombuffer(_bin(m, "first_frame", FRAME_BYTES), np.uint8).reshape(FRAME_SHAPE)
    if m["first_state"] is not None:
        first_state = np.frombuffer(_bin(m, "first_state", STATE_BYTES), "<f4")
    frames = np.frombuffer(_bin(m, "frames", n * FRAME_BYTES), np.uint8)
    return TransitionBatch(
        actor=m["actor"], weights_version=m["weights_version"], seq=m["seq"],
        episode=m["episode"], first_frame=first, first_state=first_state,
        states=np.frombuffer(_bin(m, "states", n * STATE_BYTES), "<f4").reshape(n, -1),
        frames=frames.reshape(n, *FRAME_SHAPE), actions=np.frombuffer(m["actions"], np.uint8),
        rewards=np.frombuffer(_bin(m, "rewards", 4 * n), "<f4"),
        terminated=np.frombuffer(_bin(m, "terminated", n), np.uint8),
        truncated=np.frombuffer(_bin(m, "truncated", n), np.uint8),
        experts=np.frombuffer(_bin(m, "experts", n), np.uint8))


def decode_episode(data: bytes) -> EpisodeSummary:
    """A checked `EpisodeSummary`, or `WireError`."""
    m = _unpack(data, "episode")
    return EpisodeSummary(**{f: m[f] for f in _FIELDS["episode"]})


def decode_weights(data: bytes) -> Weights:
    """Checked `Weights` (checksum verified), or `WireError`. A receiver that loads them into
    a network also calls `Weights.check_shapes`."""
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
        name = check_str(f"tensor {i} name", t["name"], MAX_NAME)
        shape = t["shape"]
        if not isinstance(shape, list) or len(shape) > MAX_NDIM:
            raise WireError("schema", f"tensor {name!r} shape must be an array of <= {MAX_NDIM}")
        shape = tuple(check_int(f"tensor {name!r} dim", d, hi=2**31 - 1) for d in shape)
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
    if not isinstance(m["actors"], list):
        raise WireError("schema", "actors must be an array")
    tensors = {n: np.frombuffer(d, "<f4").reshape(s) for n, s, d in raw}
    return Weights(version=m["version"], tensors=tensors, env_steps=m["env_steps"],
                   epsilon=m["epsilon"], env_steps_allowed=m["env_steps_allowed"],
                   actors=tuple(m["actors"]))


def decode_checkpoint(data: bytes) -> CheckpointAnnouncement:
    """A checked `CheckpointAnnouncement`, or `WireError`."""
    m = _unpack(data, "checkpoint")
    return CheckpointAnnouncement(**{f: m[f] for f in _FIELDS["checkpoint"]})


def decode_finished(data: bytes) -> RunFinished:
    """A checked `RunFinished`, or `WireError`."""
    m = _unpack(data, "finished")
    return RunFinished(**{f: m[f] for f in _FIELDS["finished"]})


def decode_eval_report(data: bytes) -> EvalReport:
    """A checked `EvalReport`, or `WireError`."""
    m = _unpack(data, "eval_report")
    return EvalReport(**{f: m[f] for f in _FIELDS["eval_report"]})


def decode_policy_request(data: bytes) -> PolicyRequest:
    """A checked `PolicyRequest`, or `WireError`; its frames are a read-only view."""
    m = _unpack(data, "policy_request")
    frames = _bin(m, "frames")
    if len(frames) % FRAME_BYTES:
        raise WireError("shape", f"frames of {len(frames)} bytes, not whole frames")
    state = m["flight_state"]
    return PolicyRequest(
        frames=np.frombuffer(frames, np.uint8).reshape(-1, *FRAME_SHAPE),
        navigator_turn_deg=m["navigator_turn_deg"], stream=m["stream"], reset=m["reset"],
        flight_state=None if state is None else np.frombuffer(
            _bin(m, "flight_state", STATE_BYTES), "<f4"))


def decode_policy_answer(data: bytes) -> PolicyReply | PolicyError:
    """The service's answer to a request: a checked reply or error, or `WireError`."""
    m = _unpack(data, "policy_reply", "policy_error")
    if m["kind"] == "policy_error":
        return PolicyError(reason=m["reason"], detail=m["detail"])
    q_values = np.frombuffer(_bin(m, "q_values", 4 * NUM_ACTIONS), "<f4")
    return PolicyReply(**{**{f: m[f] for f in _FIELDS["policy_reply"]}, "q_values": q_values})


def decode_policy_info(data: bytes) -> PolicyInfo:
    """A checked `PolicyInfo`, or `WireError`."""
    return PolicyInfo(card=_unpack(data, "policy_info")["card"])
