"""The replay buffer against a reference that simulates the env's frame queue (paper §III-B).

Every frame carries a unique id (its first 4 bytes, the rest a pattern derived from it), so a
sampled stack tells exactly which frames it holds: a stale or mixed-up frame cannot go unseen.
"""

from __future__ import annotations

import io
import tracemalloc
from collections import deque

import numpy as np
import pytest
import torch

from common.spec import NO_ACTION
from learner.replay import Batch, ReplayBuffer, StaleEpisodeError

SHAPE = (80, 80)


def make_frame(uid: int) -> np.ndarray:
    frame = np.full(SHAPE, (uid * 37) % 251, np.uint8)
    frame[0, :4] = np.frombuffer(np.uint32(uid).tobytes(), np.uint8)
    return frame


def frame_ids(stacks: np.ndarray) -> np.ndarray:
    """(B, 4, H, W) -> (B, 4) ids, checking each frame is exactly `make_frame(id)`."""
    ids = np.ascontiguousarray(stacks[:, :, 0, :4]).view("<u4")[..., 0].astype(np.int64)
    fill = ((ids * 37) % 251).astype(np.uint8)
    assert np.all(stacks[:, :, 1:, :] == fill[..., None, None])  # as `make_frame(id)`
    assert np.all(stacks[:, :, 0, 4:] == fill[..., None])
    return ids


class Reference:
    """What the replay must hold: transitions formed from each stream's own frame queue."""

    def __init__(self, n_step: int, gamma: float) -> None:
        self.n, self.gamma = n_step, gamma
        self.next_uid = 1
        self.seq_of: dict[int, int] = {}  # uid -> order written into the buffer
        self.open: dict[int, dict] = {}
        self.emitted: list[tuple[int, tuple]] = []  # (oldest frame seq, transition)

    def new_frame(self) -> tuple[int, np.ndarray]:
        uid = self.next_uid
        self.next_uid += 1
        self.seq_of[uid] = len(self.seq_of)
        return uid, make_frame(uid)

    def start(self, stream: int, uid: int) -> None:
        queue = deque([uid] * 4, maxlen=4)  # the env's queue: first frame repeated
        self.open[stream] = {"queue": queue, "stacks": [tuple(queue)], "acts": [], "rews": []}

    def step(self, stream: int, uid: int, action: int, reward: float, term: bool, trunc: bool):
        ep = self.open[stream]
        ep["queue"].append(uid)
        ep["stacks"].append(tuple(ep["queue"]))
        ep["acts"].append(action)
        ep["rews"].append(reward)
        t = len(ep["acts"]) - 1
        if term or trunc:
            starts = range(max(0, t - self.n + 1), t + 1)
            del self.open[stream]
        else:
            starts = [t - self.n + 1] if t - self.n + 1 >= 0 else []
        for s in starts:
            k = min(self.n, t + 1 - s)
            ret = sum(self.gamma**i * ep["rews"][s + i] for i in range(k))
            done = float(term and s + k == t + 1)
            row = (ep["stacks"][s], ep["acts"][s], ret, ep["stacks"][s + k], done, self.gamma**k)
            self.emitted.append((self.seq_of[ep["stacks"][s][0]], row))

    def present(self, buf: ReplayBuffer) -> dict[tuple, tuple]:
        """Among the last `capacity` formed, those whose frames are all still in the ring."""
        live_from = len(self.seq_of) - buf.frame_capacity
        kept = self.emitted[-buf.capacity :]
        return {row[0]: row for seq, row in kept if seq >= live_from}


def check_samples(buf: ReplayBuffer, ref: Reference, draws: int) -> None:
    expected = ref.present(buf)
    assert len(buf) == len(expected)
    batch = buf.sample(draws)
    assert batch.obs.dtype == np.uint8 and batch.obs.shape == (draws, 4, *SHAPE)
    obs_ids, next_ids = frame_ids(batch.obs), frame_ids(batch.next_obs)
    seen = set()
    for i in range(draws):
        key = tuple(int(u) for u in obs_ids[i])
        assert key in expected, f"sampled a transition that is not stored: {key}"
        _, action, ret, next_stack, done, discount = expected[key]
        assert tuple(int(u) for u in next_ids[i]) == next_stack
        assert batch.actions[i] == action
        assert batch.rewards[i] == pytest.approx(ret, rel=1e-5)
        assert batch.dones[i] == done
        assert batch.discounts[i] == pytest.approx(discount, rel=1e-6)
        seen.add(key)
    assert len(seen) > 0.9 * len(expected)  # uniform: nearly every stored one comes up


def run_streams(buf: ReplayBuffer, ref: Reference, steps: int, rng, streams: int = 2) -> None:
    """Interleave `streams` episodes; each stream waits at most 5 turns (no stalled actor)."""
    waited = [0] * streams
    for _ in range(steps):
        late = [s for s in range(streams) if waited[s] >= 5]
        stream = late[0] if late else int(rng.integers(streams))
        waited = [w + 1 for w in waited]
        waited[stream] = 0
        uid, frame = ref.new_frame()
        if stream not in ref.open:
            ref.start(stream, uid)
            buf.start_episode(stream, frame)
            continue
        action, reward = int(rng.integers(13)), float(rng.normal())
        end = rng.random()
        term, trunc = bool(end < 0.08), bool(0.08 <= end < 0.12)
        ref.step(stream, uid, action, reward, term, trunc)
        buf.add(stream, action, reward, frame, term, trunc)


@pytest.mark.parametrize("n_step", [1, 3])
def test_interleaved_streams_before_wraparound(n_step: int) -> None:
    buf = ReplayBuffer(1000, n_step=n_step, gamma=0.9, frame_slack=16)
    ref = Reference(n_step, 0.9)
    run_streams(buf, ref, 400, np.random.default_rng(n_step))
    check_samples(buf, ref, 2000)


@pytest.mark.parametrize("n_step", [1, 3])
def test_ring_wrapped_many_times_never_yields_stale_frames(n_step: int) -> None:
    buf = ReplayBuffer(60, n_step=n_step, gamma=0.9, frame_slack=8)
    ref = Reference(n_step, 0.9)
    rng = np.random.default_rng(10 + n_step)
    for _ in range(30):  # 30 * 200 frames through an 83-frame ring
        run_streams(buf, ref, 200, rng, streams=3)
        check_samples(buf, ref, 400)
    assert buf.frames_stored == buf.frame_capacity == 60 + 15 + 8


def test_short_episodes_evict_by_frames() -> None:
    # One-step episodes use 2 frames per transition: the frame ring, not the transition ring,
    # bounds what can be sampled.
    buf = ReplayBuffer(40, frame_slack=0)  # 50 frames
    ref = Reference(1, 0.99)
    for _ in range(100):
        uid, frame = ref.new_frame()
        ref.start(0, uid)
        buf.start_episode(0, frame)
        uid, frame = ref.new_frame()
        ref.step(0, uid, 1, 1.0, True, False)
        buf.add(0, 1, 1.0, frame, True, False)
    assert len(buf) == 25
    check_samples(buf, ref, 500)


def hand_episode(terminated: bool) -> ReplayBuffer:
    """One 4-step episode, frame ids 1..5 (obs_0 .. obs_4), rewards 1, 2, 4, 8; action = t."""
    buf = ReplayBuffer(10, n_step=3, gamma=0.5)
    buf.start_episode(0, make_frame(1))
    for t, reward in enumerate([1.0, 2.0, 4.0, 8.0]):
        last = t == 3
        buf.add(0, t, reward, make_frame(t + 2), terminated and last, not terminated and last)
    return buf


@pytest.mark.parametrize("terminated", [True, False], ids=["terminated", "truncated"])
def test_n_step_returns_and_episode_end(terminated: bool) -> None:
    buf = hand_episode(terminated)
    assert len(buf) == 4
    batch = buf.sample(200)
    got = {}
    for o, n, a, r, d, g in zip(
        frame_ids(batch.obs),
        frame_ids(batch.next_obs),
        batch.actions,
        batch.rewards,
        batch.dones,
        batch.discounts,
        strict=True,
    ):
        got[int(a)] = (tuple(o), tuple(n), float(r), float(d), float(g))
    end = 1.0 if terminated else 0.0  # truncation bootstraps: done stays 0
    # gamma 0.5, rewards 1, 2, 4, 8, n = 3; obs_t is the env's queue after t steps.
    assert got == {
        0: ((1, 1, 1, 1), (1, 2, 3, 4), 1 + 0.5 * 2 + 0.25 * 4, 0.0, 0.125),  # 3.0, k=3
        1: ((1, 1, 1, 2), (2, 3, 4, 5), 2 + 0.5 * 4 + 0.25 * 8, end, 0.125),  # 6.0, k=3
        2: ((1, 1, 2, 3), (2, 3, 4, 5), 4 + 0.5 * 8, end, 0.25),  # flushed, k=2
        3: ((1, 2, 3, 4), (2, 3, 4, 5), 8.0, end, 0.5),  # flushed, k=1
    }


def test_add_needs_an_open_episode() -> None:
    buf = ReplayBuffer(10)
    with pytest.raises(ValueError, match="no open episode"):
        buf.add(0, 0, 0.0, make_frame(1), False, False)
    buf.start_episode(0, make_frame(1))
    buf.add(0, 0, 0.0, make_frame(2), False, False)
    buf.add(0, 0, 0.0, make_frame(3), True, False)  # the episode ends here
    with pytest.raises(ValueError, match="no open episode"):
        buf.add(0, 0, 0.0, make_frame(4), False, False)
    with pytest.raises(ValueError):
        buf.start_episode(1, np.zeros((84, 84), np.uint8))
    buf.start_episode(1, make_frame(5))
    with pytest.raises(ValueError, match="frame must be"):  # a bad frame changes nothing
        buf.add(1, 0, 0.0, make_frame(6).astype(np.float32), False, True)
    buf.add(1, 3, 0.0, make_frame(6), False, True)
    assert frame_ids(buf.sample(20).obs).min() >= 1 and len(buf) == 3


def test_discard_episode_keeps_formed_transitions() -> None:
    buf = ReplayBuffer(10, n_step=2)
    buf.start_episode(7, make_frame(1))
    for uid in (2, 3, 4):
        buf.add(7, 0, 1.0, make_frame(uid), False, False)
    assert len(buf) == 2  # the third waits for its second step
    buf.discard_episode(7)
    assert len(buf) == 2
    with pytest.raises(ValueError):
        buf.add(7, 0, 1.0, make_frame(5), False, False)
    buf.start_episode(7, make_frame(6))  # restarting also drops an open episode's pending
    buf.add(7, 0, 1.0, make_frame(7), False, False)
    buf.start_episode(7, make_frame(8))
    assert len(buf) == 2


def test_stalled_stream_is_dropped_not_corrupted() -> None:
    buf = ReplayBuffer(8, frame_slack=0)  # 10 frames
    buf.start_episode(1, make_frame(1))
    buf.start_episode(0, make_frame(2))
    for uid in range(3, 13):  # stream 0 alone overwrites stream 1's first frame
        buf.add(0, 0, 0.0, make_frame(uid), False, False)
    with pytest.raises(StaleEpisodeError):
        buf.add(1, 0, 0.0, make_frame(99), False, False)
    with pytest.raises(ValueError, match="no open episode"):
        buf.add(1, 0, 0.0, make_frame(99), False, False)
    assert all(99 not in frame_ids(buf.sample(50).obs).ravel() for _ in range(3))


def test_memory_is_preallocated_and_bounded() -> None:
    buf = ReplayBuffer(200, n_step=3, frame_slack=16)
    # each frame with its flight state (3 float32), 54 metadata bytes per transition (the
    # expert's action one of them)
    fixed = buf.frame_capacity * (80 * 80 + 12) + 200 * 54
    assert buf.frame_capacity == 200 + 50 + 16 and buf.nbytes == fixed
    frames = [make_frame(uid) for uid in range(1, 9)]

    def fly(steps: int) -> None:
        for i in range(steps):
            stream = i % 4
            if i % 40 < 4:
                buf.start_episode(stream, frames[i % 8])
            else:
                buf.add(stream, 1, 0.5, frames[i % 8], i % 40 == 39 - stream, False)

    fly(800)  # past the ring's size once
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    fly(4000)  # 4000 frames = 26 MB if they were kept
    grown = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    assert grown < 100_000
    assert buf.nbytes == fixed and buf.frames_stored == buf.frame_capacity
    assert 0 < len(buf) <= 200


def test_state_dict_round_trip_through_torch_save() -> None:
    buf = ReplayBuffer(50, n_step=2, gamma=0.9, frame_slack=4, seed=3)
    run_streams(buf, Reference(2, 0.9), 300, np.random.default_rng(0))
    raw = io.BytesIO()
    torch.save(buf.state_dict(), raw)
    raw.seek(0)
    state = torch.load(raw, weights_only=True)
    restored = ReplayBuffer(50, n_step=2, gamma=0.9, frame_slack=4, seed=123)
    restored.load_state_dict(state)
    assert len(restored) == len(buf) and restored.frames_stored == buf.frames_stored
    a, b = buf.sample(64), restored.sample(64)  # same rng state: the same draw
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="no open episode"):  # episodes start over
        restored.add(0, 0, 0.0, make_frame(1), False, False)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(60, n_step=2, gamma=0.9, frame_slack=4).load_state_dict(state)


def test_each_stack_has_the_flight_state_of_its_newest_frame() -> None:
    buf = ReplayBuffer(20, n_step=1, frame_slack=4)
    state = [np.array([k, 10.0 * k, 2.0], np.float32) for k in range(4)]
    buf.start_episode(0, make_frame(1), state[0])
    for k in (1, 2, 3):
        buf.add(0, 1, 0.5, make_frame(k + 1), k == 3, False, state[k])
    batch = buf.sample(64)
    newest = batch.obs[:, -1, 0, 0]  # make_frame(uid) fills the frame with uid
    for first, obs_state, next_state in zip(newest, batch.obs_state, batch.next_state,
                                            strict=True):
        np.testing.assert_array_equal(obs_state, state[first - 1])
        np.testing.assert_array_equal(next_state, state[first])
    # a snapshot from before flight states loads, with zeros for them
    old = {k: v for k, v in buf.state_dict().items() if k != "states"}
    restored = ReplayBuffer(20, n_step=1, frame_slack=4)
    restored.load_state_dict(old)
    assert len(restored) == 3 and not restored.sample(8).obs_state.any()


def test_each_transition_keeps_the_expert_action_of_its_first_observation() -> None:
    buf = ReplayBuffer(40, n_step=3, frame_slack=4)
    uid = 1
    for stream in (0, 1):  # interleaved: one labelled, one not
        buf.start_episode(stream, make_frame(uid))
        uid += 1
    for k in range(4):  # stream 0: action k, the expert's 9 - k; stream 1: action 4 + k, none
        for stream in (0, 1):
            expert = 9 - k if stream == 0 else NO_ACTION
            buf.add(stream, 4 * stream + k, 1.0, make_frame(uid), k == 3, False, expert=expert)
            uid += 1
    batch = buf.sample(64)
    np.testing.assert_array_equal(batch.experts,
                                  np.where(batch.actions < 4, 9 - batch.actions, -1))
    assert 0 < (batch.experts >= 0).mean() < 1
    # a snapshot from before expert actions loads, with none
    old = {k: v for k, v in buf.state_dict().items() if k != "experts"}
    restored = ReplayBuffer(40, n_step=3, frame_slack=4)
    restored.load_state_dict(old)
    assert len(restored) == 8 and (restored.sample(16).experts == -1).all()


def test_batch_to_torch() -> None:
    buf = hand_episode(True)
    batch = buf.sample(8)
    assert isinstance(batch, Batch)
    assert batch.actions.dtype == np.int64
    assert batch.rewards.dtype == batch.dones.dtype == batch.discounts.dtype == np.float32
    tb = batch.to_torch()
    assert tb.obs.dtype == torch.uint8 and tb.obs.shape == (8, 4, 80, 80)
    assert tb.actions.dtype == torch.int64 and tb.rewards.dtype == torch.float32
    assert tb._fields == Batch._fields
