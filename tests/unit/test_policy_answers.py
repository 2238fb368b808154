"""The policy service's answers (deploy/policy_service.py), without a network: stacks and
streams, the commands it returns, and an error answer (never an exception) for any bad request."""

from __future__ import annotations

import json
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.protocol import wire
from common.protocol.checkpoint import PolicyCheckpoint
from common.spec import ACTIONS, DECISION_PERIOD, FORWARD, STACK, VERTICAL_SPEED, PolicyEnv
from common.transport.memory import InMemoryBus, InMemoryTransport
from deploy import policy_service
from deploy.policy_service import PolicyServer


class Recorder:
    """Q-values that make action `best` win, and a record of every stack asked about."""

    def __init__(self, best: int = 3) -> None:
        self.best, self.stacks, self.states = best, [], []

    def __call__(self, obs: np.ndarray, state: np.ndarray | None) -> np.ndarray:
        assert obs.shape == (1, STACK, 80, 80) and obs.dtype == np.uint8
        self.stacks.append(obs[0].copy())
        self.states.append(state)
        q = np.zeros((1, 13), np.float32)
        q[0, self.best] = 1.0
        return q


def server(q_values=None, weights=None, turn_deg: float = 15.0) -> PolicyServer:
    policy = PolicyCheckpoint(path=__import__("pathlib").Path("x.pt"), weights=weights or {},
                              env=PolicyEnv("fast", 40, turn_deg=turn_deg),
                              flights_trained=300, weights_version=7, env_steps=0)
    return PolicyServer(policy, q_values or Recorder(), InMemoryTransport(InMemoryBus()),
                        namespace="s")


def frames(*values: int) -> np.ndarray:
    return np.stack([np.full((80, 80), v, np.uint8) for v in values])


def ask(s: PolicyServer, **request) -> wire.PolicyReply | wire.PolicyError:
    return wire.decode_policy_answer(s.answer(wire.encode(wire.PolicyRequest(**request))))


def test_a_whole_stack_gets_the_best_action_and_its_commands():
    s = server(Recorder(best=2))  # up, right 5°
    reply = ask(s, frames=frames(1, 2, 3, 4), navigator_turn_deg=10.0)
    assert isinstance(reply, wire.PolicyReply)
    assert reply.action == 2 and reply.q_values[2] == 1.0 and reply.policy_version == 7
    assert reply.turn_deg == 10.0 + ACTIONS[2].turn_deg == 5.0
    assert reply.yaw_rate_deg_s == 5.0 / DECISION_PERIOD
    assert reply.climb_m_s == VERTICAL_SPEED and reply.forward_m_s == 2.0
    wide = ask(server(Recorder(best=2), turn_deg=30.0), frames=frames(1, 2, 3, 4),
               navigator_turn_deg=10.0)
    assert wide.turn_deg == 10.0 - 10.0  # right 10°: a third of the policy's 30°


def test_a_stream_keeps_its_stack_as_the_environment_does():
    rec = Recorder()
    s = server(rec)
    ask(s, frames=frames(5), stream="a", reset=True, navigator_turn_deg=0.0)
    ask(s, frames=frames(6), stream="a", navigator_turn_deg=0.0)
    ask(s, frames=frames(9), stream="b", reset=True, navigator_turn_deg=0.0)  # another flight
    ask(s, frames=frames(7), stream="a", navigator_turn_deg=0.0)
    ask(s, frames=frames(1, 2, 3, 4), stream="a", navigator_turn_deg=0.0)  # replaced
    ask(s, frames=frames(8), stream="a", navigator_turn_deg=0.0)
    firsts = [tuple(int(f[0, 0]) for f in stack) for stack in rec.stacks]
    assert firsts == [(5, 5, 5, 5), (5, 5, 5, 6), (9, 9, 9, 9), (5, 5, 6, 7), (1, 2, 3, 4),
                      (2, 3, 4, 8)]


def test_an_unknown_stream_must_start_with_a_reset():
    answer = ask(server(), frames=frames(1), stream="new", navigator_turn_deg=0.0)
    assert isinstance(answer, wire.PolicyError) and answer.reason == "value"
    assert "reset" in answer.detail


def test_the_least_recently_used_streams_are_forgotten(monkeypatch):
    monkeypatch.setattr(policy_service, "MAX_STREAMS", 2)
    s = server()
    for name in ("a", "b", "c"):
        ask(s, frames=frames(1), stream=name, reset=True, navigator_turn_deg=0.0)
    assert isinstance(ask(s, frames=frames(1), stream="c", navigator_turn_deg=0.0),
                      wire.PolicyReply)
    assert isinstance(ask(s, frames=frames(1), stream="a", navigator_turn_deg=0.0),
                      wire.PolicyError)


def _request_map(**changes) -> bytes:
    m = {"v": wire.SCHEMA_VERSIONS["policy_request"], "kind": "policy_request",
         "frames": bytes(6400), "navigator_turn_deg": 0.0, "stream": "a", "reset": True,
         "flight_state": None,
         **changes}
    return msgpack.packb({k: v for k, v in m.items() if v is not ...}, use_bin_type=True)


@pytest.mark.parametrize("payload, reason", [
    (None, "garbage"), (b"", "garbage"), (b"\x93garbage", "garbage"),
    (_request_map(v=2), "version"), (_request_map(kind="weights"), "kind"),
    (_request_map(frames=bytes(6400 * 2)), "shape"), (_request_map(frames=bytes(100)), "shape"),
    (_request_map(navigator_turn_deg=270.0), "value"),
    (_request_map(navigator_turn_deg=float("nan")), "value"),
    (_request_map(stream=None), "value"),  # one frame needs a stream
    (_request_map(stream=""), "value"), (_request_map(reset=...), "schema"),
    (_request_map(extra=1), "schema"), (bytes(70_000), "oversized"),
    (_request_map(flight_state=bytes(8)), "shape"),
    (_request_map(flight_state=struct.pack("<3f", 1, float("inf"), 2)), "value"),
])
def test_a_bad_request_gets_an_error_answer_with_its_reason(payload, reason):
    s = server()
    answer = wire.decode_policy_answer(s.answer(payload))
    assert isinstance(answer, wire.PolicyError) and answer.reason == reason
    assert s.refused[reason] == 1
    assert isinstance(ask(s, frames=frames(1, 2, 3, 4), navigator_turn_deg=0.0),
                      wire.PolicyReply)  # and it serves on


@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.one_of(st.binary(max_size=2000),
                 st.builds(lambda n, cut, flip: _fuzzed(n, cut, flip),
                           st.sampled_from([1, STACK]), st.integers(0, 30_000),
                           st.integers(0, 1 << 16))))
def test_fuzzed_requests_always_get_an_answer(payload):
    answer = wire.decode_policy_answer(server().answer(payload))
    assert isinstance(answer, (wire.PolicyReply, wire.PolicyError))


def _fuzzed(n: int, cut: int, flip: int) -> bytes:
    """A valid request of `n` frames, cut at `cut` bytes, one byte flipped at `flip`."""
    good = wire.encode(wire.PolicyRequest(frames=frames(*range(n)), stream="f", reset=True,
                                          navigator_turn_deg=12.5))
    data = bytearray(good[:cut] if cut < len(good) else good)
    if data:
        data[flip % len(data)] ^= 0xA5
    return bytes(data)


def test_the_info_is_the_policy_card():
    s = server()
    card = json.loads(wire.decode_policy_info(s.info).card)
    assert card["camera"]["mode"] == "fast" and card["max_steps"] == 40
    assert card["navigator_climb_m_s"] == 0.0  # the altitude is the action's alone
    assert card["flights_trained"] == 300 and card["weights_version"] == 7
    assert len(card["actions"]) == 13 and card["actions"][FORWARD]["name"] == "forward"
    assert card["backend"] == "torch"


def test_the_service_answers_over_a_transport():
    bus = InMemoryBus()
    s = server()
    s.transport = InMemoryTransport(bus)
    s.start()
    with InMemoryTransport(bus) as client:
        from common.protocol import routes

        payload = client.query(routes.POLICY.key("s"), 1.0, wire.encode(wire.PolicyRequest(
            frames=frames(1, 2, 3, 4), navigator_turn_deg=0.0)))
        assert wire.decode_policy_answer(payload).action == 3
        assert client.query(routes.POLICY_INFO.key("s"), 1.0) == s.info
    s.close()


def test_a_flight_state_policy_needs_the_flight_state_and_gets_it():
    """A network with the flight state (fc1 takes 1603 inputs) answers only requests that
    carry it, and computes on it; its card says what it is."""
    recorder = Recorder()
    srv = server(recorder, weights={"fc1.weight": np.zeros((512, 1603), np.float32)})
    assert json.loads(wire.decode_policy_info(srv.info).card)["flight_state"]["values"] == [
        "goal_height_m", "goal_distance_m", "ground_range_m"]
    refused = ask(srv, frames=frames(1, 2, 3, 4), navigator_turn_deg=0.0)
    assert isinstance(refused, wire.PolicyError) and "flight_state" in refused.detail
    state = np.array([-1.5, 12.0, 2.0], np.float32)
    reply = ask(srv, frames=frames(1, 2, 3, 4), navigator_turn_deg=0.0, flight_state=state)
    assert reply.action == 3 and np.array_equal(recorder.states[-1], state[None])
    # a policy without it ignores what a client sends
    plain = Recorder()
    ask(server(plain), frames=frames(1, 2, 3, 4), navigator_turn_deg=0.0, flight_state=state)
    assert plain.states == [None]
    assert json.loads(wire.decode_policy_info(server().info).card)["flight_state"] is None
