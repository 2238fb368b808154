"""The wire format (common/protocol/wire.py): round trips, and every malformed message
rejected with the reason receivers count (garbage, truncated, oversized, wrong version, NaN)."""

from __future__ import annotations

import dataclasses
import math
import struct

import msgpack
import numpy as np
import pytest
import xxhash
from hypothesis import given, settings
from hypothesis import strategies as st
from support.weights import join_weights, split_weights

from common.protocol import wire
from common.protocol.wire import WireError
from common.spec import FRAME_BYTES, NO_ACTION, NUM_ACTIONS

F = FRAME_BYTES
DELETE = object()


def make_batch(n: int = 4, *, first: bool = True, done: str | None = None, seed: int = 0,
               actor: int = 2, seq: int = 10) -> wire.TransitionBatch:
    rng = np.random.default_rng(seed)
    terminated = np.zeros(n, bool)
    truncated = np.zeros(n, bool)
    if done == "terminated":
        terminated[-1] = True
    elif done == "truncated":
        truncated[-1] = True
    return wire.TransitionBatch(
        actor=actor, seq=seq, episode=3, weights_version=5,
        first_frame=rng.integers(0, 256, (80, 80), dtype=np.uint8) if first else None,
        frames=rng.integers(0, 256, (n, 80, 80), dtype=np.uint8),
        actions=rng.integers(0, NUM_ACTIONS, n), rewards=rng.normal(size=n),
        terminated=terminated, truncated=truncated,
        first_state=rng.normal(size=3) if first else None, states=rng.normal(size=(n, 3)))


def make_weights(version: int = 7) -> wire.Weights:
    rng = np.random.default_rng(1)
    tensors = {"conv1.weight": rng.normal(size=(32, 4, 8, 8)).astype(np.float32),
               "conv1.bias": rng.normal(size=32).astype(np.float32),
               "scalar": np.float32(1.5)}
    return wire.Weights(version=version, env_steps=1234, epsilon=0.05, env_steps_allowed=1300,
                        tensors=tensors, actors=(0, 7, 12))


def assert_batches_equal(a: wire.TransitionBatch, b: wire.TransitionBatch) -> None:
    assert (a.actor, a.seq, a.episode, a.weights_version) == (
        b.actor, b.seq, b.episode, b.weights_version)
    assert (a.first_frame is None) == (b.first_frame is None)
    if a.first_frame is not None:
        np.testing.assert_array_equal(a.first_frame, b.first_frame)
    for name in ("frames", "actions", "rewards", "terminated", "truncated", "experts"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)


def repack(data: bytes, **changes: object) -> bytes:
    """`data` re-encoded with top-level fields changed (`DELETE` removes one)."""
    m = msgpack.unpackb(data, raw=False)
    for k, v in changes.items():
        if v is DELETE:
            del m[k]
        else:
            m[k] = v
    return msgpack.packb(m, use_bin_type=True)


def reason_of(decode, data: bytes, **kwargs: object) -> str:
    with pytest.raises(WireError) as info:
        decode(data, **kwargs)
    assert info.value.reason in wire.REASONS
    return info.value.reason


# --- round trips

@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, wire.MAX_BATCH), first=st.booleans(),
       done=st.sampled_from([None, "terminated", "truncated"]), seed=st.integers(0, 2**32 - 1),
       actor=st.integers(0, 2**31), seq=st.integers(0, wire.MAX_INT),
       rewards=st.lists(st.floats(-1e6, 1e6, width=32), min_size=64, max_size=64),
       experts=st.lists(st.sampled_from([*range(13), NO_ACTION]), min_size=64, max_size=64))
def test_transitions_round_trip(n, first, done, seed, actor, seq, rewards, experts):
    batch = make_batch(n, first=first, done=done, seed=seed, actor=actor, seq=seq)
    batch = wire.TransitionBatch(**{**batch.__dict__, "rewards": np.array(rewards[:n]),
                                    "experts": np.array(experts[:n], np.uint8)})
    data = wire.encode(batch)
    assert len(data) <= wire.MAX_BYTES["transitions"]
    back = wire.decode_transitions(data)
    assert_batches_equal(batch, back)
    assert len(back) == n and back.done == (done is not None)
    assert back.experts.tolist() == experts[:n]
    assert not back.frames.flags.writeable  # a view over the payload, not a copy


def test_each_frame_travels_once():
    """16 transitions cost 16 frames (and their flight states) plus a small header, not
    (obs, next_obs) stacks."""
    size = len(wire.encode(make_batch(16, first=False)))
    assert 16 * F < size < 16 * (F + 12) + 16 * 8 + 200


def test_episode_round_trip():
    ep = wire.EpisodeSummary(actor=1, episode=9, steps=150, episode_return=-12.5, collided=False,
                             reached_goal=False, truncated=True, transitions_sent=4000,
                             weights_version=-1, epsilon=0.1, steps_per_s=35.2)
    assert wire.decode_episode(wire.encode(ep)) == ep
    demo = dataclasses.replace(ep, demonstration=True)
    assert wire.decode_episode(wire.encode(demo)).demonstration


def test_weights_round_trip():
    w = make_weights()
    back = wire.decode_weights(wire.encode(w))
    back.check_shapes(w.shapes())
    assert (back.version, back.env_steps, back.epsilon, back.env_steps_allowed,
            back.actors) == (7, 1234, 0.05, 1300, (0, 7, 12))
    assert list(back.tensors) == list(w.tensors)  # order kept: it is the checksum's order
    for name, t in w.tensors.items():
        assert back.tensors[name].dtype == np.float32
        np.testing.assert_array_equal(back.tensors[name], t)
        assert not back.tensors[name].flags.writeable  # a view: the receiver's load copies


def test_checkpoint_and_eval_report_round_trip():
    ck = wire.CheckpointAnnouncement(path="runs/a/ckpt-000100.pt", flights=100,
                                     env_steps=9000, weights_version=180)
    assert wire.decode_checkpoint(wire.encode(ck)) == ck
    rep = wire.EvalReport(checkpoint="runs/a/ckpt-000100.pt", flights_trained=100,
                          metrics={"eval/success_rate": 0.4, "eval/flights": 50})
    back = wire.decode_eval_report(wire.encode(rep))
    assert back == rep and isinstance(back.metrics["eval/flights"], float)


def test_the_docstring_lists_the_networks_tensors_and_every_rejection_reason():
    """A peer loads weights by the names, shapes and order the docstring gives, and counts
    rejections by the reasons it lists: both must be exactly the code's."""
    import re

    from common.network import QNetwork

    doc = " ".join(wire.__doc__.split())
    listed = re.findall(r"``([a-z0-9]+\.(?:weight|bias))`` \(([0-9, ]+)\)", doc)
    want = [(n, tuple(t.shape)) for n, t in QNetwork().state_dict().items()]
    assert [(n, tuple(int(d) for d in dims.split(","))) for n, dims in listed] == want
    assert set(re.findall(r"- ``([a-z]+)``:", wire.__doc__)) >= wire.REASONS
    assert all(f"``{r}``" in doc for r in wire.REASONS)
    stated = re.search(r"`SCHEMA_VERSIONS`: (.*?), (\d+) for every other kind now", doc)
    assert stated, "the docstring states each kind's version"
    named = {kind: int(v) for v, kind in re.findall(r'(\d+) for ``"(\w+)"``', stated[1])}
    assert wire.SCHEMA_VERSIONS == {kind: named.get(kind, int(stated[2]))
                                    for kind in wire.SCHEMA_VERSIONS}
    assert set(wire.SCHEMA_VERSIONS) == set(wire.MAX_BYTES)


def test_a_new_version_of_one_kind_leaves_the_other_kinds_readable(monkeypatch):
    """A drone's policy client keeps working through a change to the training messages."""
    request = wire.PolicyRequest(frames=np.zeros((4, 80, 80), np.uint8), navigator_turn_deg=5.0)
    old_request, old_batch = wire.encode(request), wire.encode(make_batch())
    newer = wire.SCHEMA_VERSIONS["transitions"] + 1
    monkeypatch.setitem(wire.SCHEMA_VERSIONS, "transitions", newer)
    assert wire.decode_policy_request(old_request).navigator_turn_deg == 5.0
    assert reason_of(wire.decode_transitions, old_batch) == "version"
    assert msgpack.unpackb(wire.encode(make_batch()))["v"] == newer


def test_a_stranger_can_decode_from_the_docstring():
    """A message built by hand from the module docstring alone decodes (the format is the doc)."""
    frames = bytes(range(256)) * 50  # two frames of 6400 bytes
    raw = {"v": 7, "kind": "transitions", "actor": 4, "weights_version": 9, "seq": 0,
           "episode": 0,
           "first_frame": b"\x07" * F, "frames": frames, "actions": bytes([12, 0]),
           "first_state": struct.pack("<3f", 0.0, 30.0, 2.0),
           "states": struct.pack("<6f", 0.5, 29.0, 1.5, 1.0, 28.0, 1.0),
           "rewards": struct.pack("<2f", 0.5, -50.0), "terminated": b"\x00\x01",
           "truncated": b"\x00\x00", "experts": bytes([3, 255])}
    b = wire.decode_transitions(msgpack.packb(raw, use_bin_type=True))
    assert b.actions.tolist() == [12, 0] and b.rewards.tolist() == [0.5, -50.0]
    assert b.first_state.tolist() == [0.0, 30.0, 2.0] and b.states[1].tolist() == [1, 28, 1]
    assert b.terminated.tolist() == [False, True] and b.frames[1, 0, 0] == frames[F]
    assert b.weights_version == 9 and b.experts.tolist() == [3, NO_ACTION]
    # Weights, as documented: a msgpack header, zero bytes to a multiple of 16, the data; the
    # checksum XXH3-64 over per tensor u32 name length, name, u32 ndim, u64 dims, data.
    data = struct.pack("<6f", *range(6))
    digest = xxhash.xxh3_64_intdigest(struct.pack("<I", 1) + b"w" + struct.pack("<IQQ", 2, 2, 3)
                                      + data)
    head = msgpack.packb({"v": 7, "kind": "weights", "version": 0, "env_steps": 0,
                          "epsilon": 1, "env_steps_allowed": 5, "actors": [3, 8],
                          "tensors": [{"name": "w", "shape": [2, 3]}],
                          "checksum": struct.pack("<Q", digest)}, use_bin_type=True)
    w = wire.decode_weights(head + bytes(-len(head) % 16) + data)
    assert w.tensors["w"].tolist() == [[0, 1, 2], [3, 4, 5]] and w.env_steps_allowed == 5
    assert w.actors == (3, 8)
    done = msgpack.packb({"v": 7, "kind": "finished", "flights": 200, "env_steps": 9000,
                          "checkpoint": "runs/a/checkpoints/flights-000200.pt"})
    assert wire.decode_finished(done) == wire.RunFinished(200, 9000,
                                                          "runs/a/checkpoints/flights-000200.pt")


# --- rejections

GOOD = wire.encode(make_batch(4, done="truncated"))
GOOD_EP = wire.encode(wire.EpisodeSummary(1, 1, 1, 0.0, False, False, False, 1, 0, 0.1, 1.0))


@pytest.mark.parametrize("data, reason", [
    (b"", "garbage"),
    (b"\xc1\x00\x01", "garbage"),  # 0xc1 is never valid msgpack
    (GOOD[: len(GOOD) // 2], "garbage"),  # truncated
    (GOOD + b"\x00", "garbage"),  # trailing bytes
    (msgpack.packb({1: 2}), "garbage"),  # non-string map keys
    (msgpack.packb([1, 2, 3]), "schema"),  # top level not a map
    (msgpack.packb("transitions"), "schema"),
    (b"\x00" * (wire.MAX_BYTES["transitions"] + 1), "oversized"),  # checked before unpacking
    (repack(GOOD, v=1), "version"),  # the previous schema
    (repack(GOOD, v=wire.SCHEMA_VERSIONS["transitions"] - 1), "version"),
    (repack(GOOD, v=0), "version"),
    (repack(GOOD, v=DELETE), "schema"),
    (repack(GOOD, v="2"), "schema"),
    (repack(GOOD, v=True), "schema"),
    (repack(GOOD, kind="weights"), "kind"),
    (repack(GOOD, kind=DELETE), "kind"),
    (GOOD_EP, "kind"),
    (repack(GOOD, rewards=DELETE), "schema"),  # missing field
    (repack(GOOD, extra=1), "schema"),  # unknown field
    (repack(GOOD, actor="2"), "schema"),
    (repack(GOOD, actor=True), "schema"),
    (repack(GOOD, actor=-1), "value"),
    (repack(GOOD, seq=2**64 - 1), "value"),
    (repack(GOOD, seq=1.0), "schema"),
    (repack(GOOD, weights_version=-2), "value"),
    (repack(GOOD, weights_version=DELETE), "schema"),
    (repack(GOOD, experts=DELETE), "schema"),  # a schema-6 batch
    (repack(GOOD, experts=DELETE, demo=True), "schema"),
    (repack(GOOD, experts=True), "schema"),
    (repack(GOOD, experts=bytes(3)), "shape"),
    (repack(GOOD, experts=bytes([0, 1, 13, 255])), "value"),
    (repack(GOOD, frames="pixels"), "schema"),
    (repack(GOOD, frames=[0] * 4), "schema"),
    (repack(GOOD, frames=b"\x00" * (4 * F - 1)), "shape"),
    (repack(GOOD, frames=b"\x00" * (5 * F)), "shape"),
    (repack(GOOD, first_frame=b"\x00" * (F + 1)), "shape"),
    (repack(GOOD, first_frame=0), "schema"),
    (repack(GOOD, rewards=b"\x00" * 12), "shape"),
    (repack(GOOD, terminated=b"\x00" * 5), "shape"),
    (repack(GOOD, actions=b"\x00\x01\x02\x0d"), "value"),  # 13 is out of range
    (repack(GOOD, actions=b"\x00\x01\x02\xff"), "value"),
    (repack(GOOD, rewards=struct.pack("<4f", 0, 0, 0, math.nan)), "value"),
    (repack(GOOD, rewards=struct.pack("<4f", 0, math.inf, 0, 0)), "value"),
    (repack(GOOD, rewards=struct.pack("<4f", 0, 0, -math.inf, 0)), "value"),
    (repack(GOOD, terminated=b"\x00\x00\x00\x02"), "value"),
    (repack(GOOD, terminated=b"\x00\x01\x00\x00"), "value"),  # done before the last step
    (repack(GOOD, truncated=b"\x01\x00\x00\x01"), "value"),
    (repack(GOOD, frames=b"", actions=b"", rewards=b"", terminated=b"", truncated=b""), "shape"),
    (repack(GOOD, frames=b"\x00" * 65 * F, actions=b"\x00" * 65, rewards=b"\x00" * 260,
            terminated=b"\x00" * 65, truncated=b"\x00" * 65), "shape"),
])
def test_bad_transitions_rejected(data, reason):
    assert reason_of(wire.decode_transitions, data) == reason


GOOD_W = wire.encode(make_weights())
W_HEAD, W_DATA = split_weights(GOOD_W)


def weights_with(*, tensor0: dict | None = None, data: list[bytes] | None = None,
                 fix_checksum: bool = False, **fields: object) -> bytes:
    """GOOD_W with header fields changed (`DELETE` removes one), tensor 0's map updated, or
    the tensors' data replaced; the checksum recomputed only when asked."""
    head = {**W_HEAD, "tensors": [dict(t) for t in W_HEAD["tensors"]]}
    for k, v in fields.items():
        if v is DELETE:
            del head[k]
        else:
            head[k] = v
    if tensor0 is not None:
        head["tensors"][0].update(tensor0)
    return join_weights(head, W_DATA if data is None else data, fix_checksum=fix_checksum)


def _bad_first_tensor(value: bytes) -> list[bytes]:
    return [value * (len(W_DATA[0]) // len(value)), *W_DATA[1:]]


def _flip_byte(i: int) -> list[bytes]:
    data = bytearray(W_DATA[i])
    data[0] ^= 0x01
    return [*W_DATA[:i], bytes(data), *W_DATA[i + 1:]]


@pytest.mark.parametrize("data, expected, reason", [
    (GOOD_W[:-3], None, "shape"),  # the data cut short
    (GOOD_W + b"\0" * 4, None, "shape"),  # data beyond the tensors
    (GOOD_W[:10], None, "garbage"),  # the header cut short
    (b"\x00" * (wire.MAX_BYTES["weights"] + 1), None, "oversized"),
    (weights_with(tensors=[{"name": "x" * 16000, "shape": [0]}] * 200), None, "oversized"),
    (weights_with(v=wire.SCHEMA_VERSIONS["weights"] + 1), None, "version"),
    (GOOD, None, "kind"),
    (weights_with(checksum=b"\x00" * 8), None, "checksum"),
    (weights_with(checksum=b"\x00" * 4), None, "shape"),
    (weights_with(data=_flip_byte(1)), None, "checksum"),
    (weights_with(tensor0={"name": "conv1.bias"}), None, "schema"),  # duplicate name
    (weights_with(tensor0={"shape": [32, 4, 8, 7]}), None, "shape"),  # data length
    (weights_with(tensor0={"shape": "32"}), None, "schema"),
    (weights_with(tensor0={"extra": 0}), None, "schema"),
    (weights_with(tensor0={"data": b""}), None, "schema"),  # schema 2's layout
    (weights_with(tensors={"a": 1}), None, "schema"),
    (weights_with(data=_bad_first_tensor(struct.pack("<f", math.nan)), fix_checksum=True), None,
     "value"),
    (weights_with(data=_bad_first_tensor(struct.pack("<f", math.inf)), fix_checksum=True), None,
     "value"),
    (weights_with(data=_bad_first_tensor(struct.pack("<2f", math.inf, -math.inf)),
                  fix_checksum=True), None, "value"),
    (weights_with(env_steps_allowed=-1), None, "value"),
    (weights_with(env_steps_allowed=DELETE), None, "schema"),
    (weights_with(actors=DELETE), None, "schema"),
    (weights_with(actors=5), None, "schema"),
    (weights_with(actors=[4, 4]), None, "value"),  # ranks need distinct, ordered ids
    (weights_with(actors=[9, 2]), None, "value"),
    (weights_with(actors=[-1]), None, "value"),
    (weights_with(epsilon=1.5), None, "value"),
    (weights_with(version=-1), None, "value"),
    (GOOD_W, {"conv1.weight": (32, 4, 8, 8), "conv1.bias": (31,), "scalar": ()}, "shape"),
    (GOOD_W, {"conv1.weight": (32, 4, 8, 8), "conv1.bias": (32,)}, "shape"),  # extra tensor
    (GOOD_W, {"conv1.weight": (32, 4, 8, 8), "conv1.bias": (32,), "scalar": (),
              "fc.weight": (3,)}, "shape"),  # missing tensor
])
def test_bad_weights_rejected(data, expected, reason):
    def decode(payload: bytes) -> wire.Weights:
        weights = wire.decode_weights(payload)
        if expected is not None:
            weights.check_shapes(expected)  # as a receiver with a network does
        return weights

    assert reason_of(decode, data) == reason


def test_weights_padding_must_be_zero_bytes():
    for version in (1, 200, 60_000, 2**20, 2**40):  # 1 to 9 bytes: some needs padding
        data = weights_with(version=version)
        head_len = len(msgpack.packb({**W_HEAD, "version": version}, use_bin_type=True))
        if head_len % 16:
            break
    assert wire.decode_weights(data).version == version
    assert reason_of(wire.decode_weights, data[:head_len] + b"\x01" + data[head_len + 1:]) == \
        "garbage"


def test_weights_data_is_aligned_and_not_copied():
    w = wire.decode_weights(GOOD_W)
    for t in w.tensors.values():
        assert t.flags.aligned and not t.flags.writeable
        assert t.base is not None  # a view over the payload
    assert len(msgpack.packb(W_HEAD, use_bin_type=True)) <= len(GOOD_W) - sum(map(len, W_DATA))


GOOD_CK = wire.encode(wire.CheckpointAnnouncement("ck.pt", 1, 2, 3))
GOOD_EV = wire.encode(wire.EvalReport("ck.pt", 100, {"eval/success": 0.5}))


@pytest.mark.parametrize("decode, data, reason", [
    (wire.decode_episode, repack(GOOD_EP, weights_version=-2), "value"),
    (wire.decode_episode, repack(GOOD_EP, collided=1), "schema"),
    (wire.decode_episode, repack(GOOD_EP, epsilon=math.nan), "value"),
    (wire.decode_episode, repack(GOOD_EP, episode_return=math.inf), "value"),
    (wire.decode_episode, repack(GOOD_EP, steps_per_s=-1.0), "value"),
    (wire.decode_episode, repack(GOOD_EP, steps=DELETE), "schema"),
    (wire.decode_episode, b"\x00" * (64 << 10 | 1), "oversized"),
    (wire.decode_checkpoint, repack(GOOD_CK, path=""), "value"),
    (wire.decode_checkpoint, repack(GOOD_CK, path=b"ck.pt"), "schema"),
    (wire.decode_checkpoint, repack(GOOD_CK, flights=-5), "value"),
    (wire.decode_checkpoint, GOOD_EV, "kind"),
    (wire.decode_eval_report, repack(GOOD_EV, metrics={"x": math.inf}), "value"),
    (wire.decode_eval_report, repack(GOOD_EV, metrics={"x": "high"}), "schema"),
    (wire.decode_eval_report, repack(GOOD_EV, metrics={b"x": 1.0}), "schema"),
    (wire.decode_eval_report, repack(GOOD_EV, metrics=[1.0]), "schema"),
])
def test_bad_small_messages_rejected(decode, data, reason):
    assert reason_of(decode, data) == reason


def test_senders_bugs_are_caught_at_construction():
    with pytest.raises(WireError, match="uint8"):
        make_batch(2).__class__(**{**make_batch(2).__dict__, "frames": np.zeros((2, 80, 80))})
    with pytest.raises(WireError, match="shape"):
        wire.TransitionBatch(0, 0, 0, None, np.zeros((2, 80, 81), np.uint8), [0, 0], [0, 0],
                             [False, False], [False, False])
    with pytest.raises(WireError, match="non-finite"):
        wire.TransitionBatch(0, 0, 0, None, np.zeros((1, 80, 80), np.uint8), [0], [1e39],
                             [False], [False])  # finite in float64, inf in float32
    with pytest.raises(WireError, match="NaN"):
        wire.Weights(0, {"w": np.array([np.nan])}, 0, 0.1)
    with pytest.raises(TypeError):
        wire.encode({"v": 3})


def test_wire_error_is_a_value_error_with_reason():
    err = WireError("shape", "frames too short")
    assert isinstance(err, ValueError) and str(err) == "shape: frames too short"


# --- the policy service's kinds

def test_policy_messages_round_trip():
    frame = np.arange(6400, dtype=np.uint32).astype(np.uint8).reshape(1, 80, 80)
    req = wire.decode_policy_request(wire.encode(wire.PolicyRequest(
        frames=frame, navigator_turn_deg=-33.5, stream="flight-1", reset=True)))
    assert (req.stream, req.reset, req.navigator_turn_deg) == ("flight-1", True, -33.5)
    np.testing.assert_array_equal(req.frames, frame)
    q = np.linspace(-1, 1, 13, dtype=np.float32)
    reply = wire.decode_policy_answer(wire.encode(wire.PolicyReply(
        action=4, q_values=q, turn_deg=-18.5, yaw_rate_deg_s=-37.0, climb_m_s=0.0,
        forward_m_s=2.0, policy_version=9)))
    assert isinstance(reply, wire.PolicyReply) and reply.action == 4
    np.testing.assert_array_equal(reply.q_values, q)
    error = wire.decode_policy_answer(wire.encode(wire.PolicyError("shape", "bad frames")))
    assert error == wire.PolicyError("shape", "bad frames")
    assert wire.decode_policy_info(wire.encode(wire.PolicyInfo('{"x": 1}'))).card == '{"x": 1}'


def test_bad_policy_messages_are_refused():
    with pytest.raises(WireError, match="stream"):  # one frame without a stream
        wire.PolicyRequest(frames=np.zeros((1, 80, 80), np.uint8), navigator_turn_deg=0.0)
    with pytest.raises(WireError):
        wire.PolicyReply(action=13, q_values=np.zeros(13, np.float32), turn_deg=0,
                         yaw_rate_deg_s=0, climb_m_s=0, forward_m_s=2, policy_version=0)
    with pytest.raises(WireError):
        wire.PolicyError("mood", "a reason receivers do not count")
    reply = wire.encode(wire.PolicyReply(
        action=1, q_values=np.zeros(13, np.float32), turn_deg=0, yaw_rate_deg_s=0,
        climb_m_s=0, forward_m_s=2, policy_version=0))
    assert reason_of(wire.decode_policy_answer, repack(reply, q_values=bytes(51))) == "shape"
    assert reason_of(wire.decode_policy_answer, repack(reply, kind="policy_info")) == "kind"


def test_flight_states_travel_with_their_frames_and_are_checked():
    batch = make_batch(3)
    back = wire.decode_transitions(wire.encode(batch))
    assert back.states.dtype == np.float32 and back.states.shape == (3, 3)
    assert np.array_equal(back.states, batch.states)
    assert np.array_equal(back.first_state, batch.first_state)
    # a peer without flight states sends zeros; a state without its frame, or a non-finite
    # one, is refused
    plain = wire.TransitionBatch(0, 0, 0, np.zeros((80, 80), np.uint8),
                                 np.zeros((1, 80, 80), np.uint8), [0], [0.0], [0], [0])
    assert not plain.states.any() and not plain.first_state.any()
    with pytest.raises(wire.WireError, match="first_state without first_frame"):
        wire.TransitionBatch(0, 0, 0, None, np.zeros((1, 80, 80), np.uint8), [0], [0.0], [0],
                             [0], first_state=np.zeros(3))
    for bad, reason in (([[1.0, float("nan"), 2.0]], "value"), ([[1.0, 2.0]], "shape")):
        with pytest.raises(wire.WireError) as e:
            wire.TransitionBatch(0, 0, 0, None, np.zeros((1, 80, 80), np.uint8), [0], [0.0],
                                 [0], [0], states=bad)
        assert e.value.reason == reason
    with pytest.raises(wire.WireError) as e:
        wire.decode_transitions(repack(wire.encode(batch), states=bytes(12 * 2)))
    assert e.value.reason == "shape"
