"""The learner's experience replay (paper §III-F): bounded, preallocated, frames stored once.

Actors send each new 80x80 frame once (`common.protocol.wire`); this buffer keeps every frame
once in a ring and each transition keeps the ring slots of its obs and next_obs stacks, so a
stack is rebuilt by indexing instead of being stored twice per transition (8x less memory
than (obs, next_obs)).
Transitions of several actors ("streams") arrive interleaved; each stream has its own open
episode, whose frame queue starts as the first frame repeated `stack` times (paper §III-B).

Sampling is uniform, or prioritized (`priority_exponent` > 0: proportional, with importance
weights; `learner.priority`): `update_priorities` then takes each sampled transition's TD error.

n-step returns are formed per stream at insertion; at episode end the remaining partial ones
are flushed with k < n. Termination stores done = 1; truncation stores done = 0 with the final
observation as next_obs, so the learner bootstraps through the step limit (docs/design.md §1.6).

Each frame is stored with the flight state that goes with it (`common.spec.FLIGHT_STATE`,
3 float32), so a transition's obs and next_obs states are those of their newest frames.

Memory, all allocated in `__init__` and never grown: a ring of `capacity + capacity // 4 +
frame_slack` frames of 80 * 80 + 12 = 6412 bytes, plus 54 bytes of metadata per transition (2 x
stack int32 slots, int64 sequence, int32 action, float32 reward, float32 discount, uint8 done,
uint8 expert action) - about 8069 bytes per transition (for stack 4, 80x80), plus
frame_slack * 6412 bytes. The transition ring evicts the oldest transition; when the frame ring
overwrites a frame (short episodes use more than 1.25 frames per transition), every transition
that used it stops being sampleable: validity is "oldest frame still in the ring". """

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch

from common.spec import FLIGHT_STATE, FRAME_SHAPE, NO_ACTION, STACK
from learner.priority import EPSILON, SumTree, importance_weights

#: The preallocated arrays (attributes `_NAME`), as saved by `ReplayBuffer.state_dict`.
_ARRAYS = tuple("frames states obs_slots next_slots first_seq actions rewards discounts dones "
                "experts".split())
#: Arrays a snapshot from before them lacks, and what they are filled with there (no flight
#: state, no expert actions).
_LATER = {"states": 0, "experts": NO_ACTION}
#: What a snapshot must match to be loaded.
_LAYOUT = ("capacity", "frame_capacity", "n_step", "gamma", "stack")


class Batch(NamedTuple):
    """A mini-batch, numpy (the replay's output)."""

    obs: np.ndarray  #: uint8 (B, stack, H, W)
    actions: np.ndarray  #: int64 (B,)
    rewards: np.ndarray  #: float32 (B,), sum_{i<k} gamma^i r_{t+i}
    next_obs: np.ndarray  #: uint8 (B, stack, H, W), the observation k steps later
    dones: np.ndarray  #: float32 (B,), 1 = terminated within the k steps (not truncation)
    discounts: np.ndarray  #: float32 (B,), gamma^k, k = steps actually summed
    weights: np.ndarray | None = None
    """float32 (B,) importance weights of a prioritized draw (None: uniform, all 1)."""
    indices: np.ndarray | None = None
    """int64 (B,) the transitions' slots, for `ReplayBuffer.update_priorities`."""
    stamps: np.ndarray | None = None
    """int64 (B,) what each slot held when drawn (the transition's first frame's sequence
    number), so `update_priorities` can tell a slot the ring has reused since."""
    obs_state: np.ndarray | None = None
    """float32 (B, 3) the flight state of `obs` (None: zeros, for a network without it)."""
    next_state: np.ndarray | None = None
    """float32 (B, 3) the flight state of `next_obs`."""
    experts: np.ndarray | None = None
    """int64 (B,) the planner's action at `obs` (a demonstration flight's, or a labelled
    step's), -1 where there is none."""

    def to_torch(self, device: torch.device | str = "cpu") -> TorchBatch:
        """The same fields as tensors on `device`; obs stay uint8 (the network scales them).
        To CUDA they go through pinned memory, without blocking the caller."""
        device = torch.device(device)
        if device.type != "cuda":
            return TorchBatch(*(None if a is None else torch.from_numpy(a) for a in self))
        return TorchBatch(*(None if a is None else
                            torch.from_numpy(a).pin_memory().to(device, non_blocking=True)
                            for a in self))


class TorchBatch(NamedTuple):
    """`Batch` as torch tensors (same fields, same dtypes)."""

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    dones: torch.Tensor
    discounts: torch.Tensor
    weights: torch.Tensor | None = None
    indices: torch.Tensor | None = None
    stamps: torch.Tensor | None = None
    obs_state: torch.Tensor | None = None
    next_state: torch.Tensor | None = None
    experts: torch.Tensor | None = None


class StaleEpisodeError(ValueError):
    """A stream's open episode needs frames the ring already overwrote (a stalled actor)."""


@dataclass
class _Pending:
    """A transition waiting for its n steps: its obs stack and action."""

    obs_slots: tuple[int, ...]
    first_seq: int  # global write number of the oldest frame of obs
    action: int
    expert: int  # the planner's action at obs, NO_ACTION for none


@dataclass
class _Episode:
    """One stream's open episode: its frame queue (slot, seq) and pending transitions."""

    window: deque[tuple[int, int]]
    pending: deque[_Pending] = field(default_factory=deque)
    rewards: deque[float] = field(default_factory=deque)  # rewards[i] belongs to pending[i]


class ReplayBuffer:
    """Replay over transitions from several interleaved streams (see module doc).

    Thread-safe: every public method holds one lock, so an ingest thread may `add` while a
    training thread samples.
    """

    def __init__(
        self,
        capacity: int,
        *,
        n_step: int = 1,
        gamma: float = 0.99,
        stack: int = STACK,
        frame_shape: tuple[int, int] = FRAME_SHAPE,
        seed: int = 0,
        frame_slack: int = 256,
        priority_exponent: float = 0.0,
    ) -> None:
        if capacity < 1 or n_step < 1 or stack < 1 or frame_slack < 0:
            raise ValueError("need capacity, n_step, stack >= 1 and frame_slack >= 0")
        if priority_exponent < 0:
            raise ValueError(f"priority_exponent must be >= 0, got {priority_exponent}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        self.capacity, self.n_step, self.gamma, self.stack = capacity, n_step, gamma, stack
        self.frame_shape = tuple(frame_shape)
        # Slack covers the frames of open episodes not yet referenced by a stored transition.
        self.frame_capacity = capacity + capacity // 4 + frame_slack
        self._frames = np.zeros((self.frame_capacity, *self.frame_shape), np.uint8)
        self._states = np.zeros((self.frame_capacity, len(FLIGHT_STATE)), np.float32)
        self._obs_slots = np.zeros((capacity, stack), np.int32)
        self._next_slots = np.zeros((capacity, stack), np.int32)
        self._first_seq = np.full(capacity, -1, np.int64)  # -1: empty slot, never valid
        self._actions = np.zeros(capacity, np.int32)
        self._rewards = np.zeros(capacity, np.float32)
        self._discounts = np.zeros(capacity, np.float32)
        self._dones = np.zeros(capacity, np.uint8)
        self._experts = np.full(capacity, NO_ACTION, np.uint8)
        self._frames_written = 0  # global sequence number of the next frame
        self._next_index = 0  # transition ring write position
        self._size = 0  # transition slots filled (valid or not)
        self._episodes: dict[int, _Episode] = {}
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self.priority_exponent = float(priority_exponent)
        self._priorities = SumTree(capacity) if priority_exponent > 0 else None
        self._max_priority = 1.0  # the largest |delta| + EPSILON seen, a new transition's

    # --- ingest

    def start_episode(self, stream: int, first_frame: np.ndarray,
                      first_state: np.ndarray | None = None) -> None:
        """Open `stream`'s episode; an episode still open on it is discarded first.
        `first_state`: the flight state at the reset (None: zeros)."""
        self._check_frame(first_frame)
        with self._lock:
            self._episodes.pop(stream, None)
            slot, seq = self._write_frame(first_frame, first_state)
            self._episodes[stream] = _Episode(window=deque([(slot, seq)] * self.stack))

    def add(
        self,
        stream: int,
        action: int,
        reward: float,
        next_frame: np.ndarray,
        terminated: bool,
        truncated: bool,
        next_state: np.ndarray | None = None,
        expert: int = NO_ACTION,
    ) -> None:
        """One env step of `stream`: the observation after it is the stream's last frames,
        its flight state `next_state` (None: zeros); `expert`, the planner's action at the
        observation before it (`Batch.experts`; NO_ACTION: none).""

        Raises `ValueError` when the stream has no open episode (never started, discarded,
        or ended), and `StaleEpisodeError` (a `ValueError`; the episode is then discarded)
        when the stream stalled so long that the ring overwrote frames its episode needs.
        """
        self._check_frame(next_frame)  # before any state changes: a bad frame changes nothing
        with self._lock:
            ep = self._episodes.get(stream)
            if ep is None:
                raise ValueError(f"stream {stream} has no open episode")
            oldest = ep.pending[0].first_seq if ep.pending else ep.window[0][1]
            if oldest <= self._frames_written - self.frame_capacity:
                del self._episodes[stream]
                raise StaleEpisodeError(f"stream {stream}: episode older than the frame ring")
            obs_slots = tuple(slot for slot, _ in ep.window)
            ep.pending.append(_Pending(obs_slots, ep.window[0][1], int(action), int(expert)))
            ep.rewards.append(float(reward))
            ep.window.append(self._write_frame(next_frame, next_state))
            ep.window.popleft()
            if terminated or truncated:
                while ep.pending:
                    self._emit(ep, done=bool(terminated))
                del self._episodes[stream]
            elif len(ep.pending) == self.n_step:
                self._emit(ep, done=False)

    def discard_episode(self, stream: int) -> None:
        """Forget `stream`'s open episode (its transitions were lost); stored ones stay."""
        with self._lock:
            self._episodes.pop(stream, None)

    def _check_frame(self, frame: np.ndarray) -> None:
        if frame.shape != self.frame_shape or frame.dtype != np.uint8:
            raise ValueError(
                f"frame must be uint8 {self.frame_shape}, got {frame.dtype} {frame.shape}"
            )

    def _write_frame(self, frame: np.ndarray, state: np.ndarray | None) -> tuple[int, int]:
        seq = self._frames_written
        slot = seq % self.frame_capacity
        self._frames[slot] = frame
        self._states[slot] = 0.0 if state is None else state
        self._frames_written += 1
        return slot, seq

    def _emit(self, ep: _Episode, done: bool) -> None:
        """Store the oldest pending transition with k = len(pending) steps summed."""
        k = len(ep.pending)
        pending = ep.pending.popleft()
        ret = sum(self.gamma**i * r for i, r in enumerate(ep.rewards))
        ep.rewards.popleft()
        i = self._next_index
        self._obs_slots[i] = pending.obs_slots
        self._next_slots[i] = [slot for slot, _ in ep.window]
        self._first_seq[i] = pending.first_seq
        self._actions[i] = pending.action
        self._rewards[i] = ret
        self._discounts[i] = self.gamma**k
        self._dones[i] = done
        self._experts[i] = pending.expert
        if self._priorities is not None:
            self._priorities.set(i, self._max_priority ** self.priority_exponent)
        self._next_index = (i + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    # --- sampling

    def _live_from(self) -> int:
        """Sequence number of the oldest frame still in the ring."""
        return max(0, self._frames_written - self.frame_capacity)

    def __len__(self) -> int:
        """Sampleable transitions: stored, and all their frames still in the ring."""
        with self._lock:
            return int(np.count_nonzero(self._first_seq >= self._live_from()))

    @property
    def frames_stored(self) -> int:
        """Frames held in the ring (at most `frame_capacity`)."""
        with self._lock:
            return min(self._frames_written, self.frame_capacity)

    @property
    def nbytes(self) -> int:
        """Bytes of the preallocated arrays (constant for the buffer's life)."""
        return sum(getattr(self, f"_{name}").nbytes for name in _ARRAYS)

    def sample(self, batch_size: int, beta: float = 0.0) -> Batch:
        """`batch_size` transitions drawn with replacement from the valid ones: uniformly, or
        in proportion to their priorities, with importance weights (exponent `beta`)."""
        with self._lock:
            live_from = self._live_from()
            if self._size == 0 or not np.any(self._first_seq >= live_from):
                raise ValueError("cannot sample from an empty replay buffer")
            if self._priorities is None:
                idx, weights = self._draw_uniform(batch_size, live_from), None
            else:
                idx = self._draw_prioritized(batch_size, live_from)
                weights = importance_weights(self._priorities.get(idx), beta)
            return Batch(
                obs=self._frames[self._obs_slots[idx]],
                actions=self._actions[idx].astype(np.int64),
                rewards=self._rewards[idx],
                next_obs=self._frames[self._next_slots[idx]],
                dones=self._dones[idx].astype(np.float32),
                discounts=self._discounts[idx],
                weights=weights,
                indices=idx.astype(np.int64),
                stamps=self._first_seq[idx].astype(np.int64),
                obs_state=self._states[self._obs_slots[idx, -1]],
                next_state=self._states[self._next_slots[idx, -1]],
                experts=np.where(self._experts[idx] == NO_ACTION, -1,
                                 self._experts[idx].astype(np.int64)),
            )

    def _draw_uniform(self, batch_size: int, live_from: int) -> np.ndarray:
        idx = self._rng.integers(0, self._size, batch_size)
        # Rejection keeps the draw uniform over valid transitions; they are nearly all.
        for _ in range(16):
            bad = self._first_seq[idx] < live_from
            if not bad.any():
                return idx
            idx[bad] = self._rng.integers(0, self._size, int(bad.sum()))
        bad = self._first_seq[idx] < live_from
        valid = np.flatnonzero(self._first_seq >= live_from)
        idx[bad] = self._rng.choice(valid, int(bad.sum()))
        return idx

    def _draw_prioritized(self, batch_size: int, live_from: int) -> np.ndarray:
        """A proportional draw; a transition whose frames left the ring gets priority 0 when
        drawn, and the draw is repeated without it."""
        tree = self._priorities
        assert tree is not None
        for _ in range(16):
            if tree.total <= 0.0:
                break
            idx = tree.sample(batch_size, self._rng)
            bad = self._first_seq[idx] < live_from
            if not bad.any():
                return idx
            tree.set(idx[bad], 0.0)
        # only stale transitions still had priority: the valid ones start over at the max
        valid = np.flatnonzero(self._first_seq >= live_from)
        tree.set(valid, self._max_priority ** self.priority_exponent)
        return tree.sample(batch_size, self._rng)

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray,
                          stamps: np.ndarray | None = None) -> None:
        """Set the priorities of sampled transitions from their new TD errors (prioritized
        replay only). With the batch's `stamps`, a slot the ring has reused since the draw
        (the learner draws a batch one update ahead) keeps its new transition's priority
        instead of taking the old one's error."""
        if self._priorities is None:
            raise ValueError("update_priorities needs a prioritized buffer (priority_exponent > 0)")
        indices = np.asarray(indices, np.int64)
        priority = np.abs(np.asarray(td_errors, np.float64)) + EPSILON
        with self._lock:
            if stamps is not None:
                same = self._first_seq[indices] == np.asarray(stamps, np.int64)
                indices, priority = indices[same], priority[same]
            if indices.size == 0:
                return
            self._max_priority = max(self._max_priority, float(priority.max()))
            self._priorities.set(indices, priority ** self.priority_exponent)

    # --- snapshot (a checkpoint's replay, for a --resume that loses nothing)

    def state_dict(self, *, copy: bool = True) -> dict[str, Any]:
        """A snapshot of tensors, ints, floats, lists and dicts: `torch.load(weights_only=True)`
        can read it. Copies the arrays (consistent while ingest goes on); `copy=False` shares
        them instead, for the one thread that writes the buffer (the learner's ingest thread,
        which saves checkpoints: nothing changes them while it writes the file, and sampling
        only reads). Open episodes are not saved: after a restart the actors' episodes are
        unknown, so every stream starts over.
        """
        with self._lock:
            state: dict[str, Any] = {
                name: torch.from_numpy(getattr(self, f"_{name}").copy() if copy
                                       else getattr(self, f"_{name}")) for name in _ARRAYS
            }
            state.update({name: getattr(self, name) for name in _LAYOUT})
            state["frame_shape"] = list(self.frame_shape)
            state["frames_written"] = self._frames_written
            state["next_index"] = self._next_index
            state["size"] = self._size
            state["rng"] = self._rng.bit_generator.state
            if self._priorities is not None:
                state["priorities"] = torch.from_numpy(self._priorities.values())
                state["max_priority"] = self._max_priority
            return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a `state_dict()`; `ValueError` if it was made with another layout."""
        with self._lock:
            for name in _LAYOUT:
                if state.get(name) != getattr(self, name):
                    raise ValueError(
                        f"replay snapshot has {name}={state.get(name)!r}, "
                        f"this buffer {getattr(self, name)!r}"
                    )
            if tuple(state.get("frame_shape", ())) != self.frame_shape:
                raise ValueError(f"replay snapshot frame_shape {state.get('frame_shape')!r}")
            for name in _ARRAYS:
                mine = getattr(self, f"_{name}")
                if name in _LATER and name not in state:  # saved before they were kept
                    mine[...] = _LATER[name]
                    continue
                theirs = state[name].numpy() if torch.is_tensor(state[name]) else state[name]
                if theirs.shape != mine.shape or theirs.dtype != mine.dtype:
                    raise ValueError(f"replay snapshot array {name}: {theirs.dtype} {theirs.shape}")
                mine[...] = theirs
            self._frames_written = int(state["frames_written"])
            self._next_index = int(state["next_index"])
            self._size = int(state["size"])
            self._rng.bit_generator.state = state["rng"]
            self._episodes.clear()
            if self._priorities is not None:
                self._load_priorities(state)

    def _load_priorities(self, state: dict[str, Any]) -> None:
        """The snapshot's priorities, or (a snapshot of a uniform buffer) the largest for
        every stored transition."""
        saved = state.get("priorities")
        tree = self._priorities
        assert tree is not None
        if saved is not None and tuple(saved.shape) == (self.capacity,):
            tree.set(np.arange(self.capacity), saved.numpy())
            self._max_priority = float(state.get("max_priority", 1.0))
            return
        self._max_priority = 1.0
        tree.set(np.arange(self.capacity), np.where(self._first_seq >= 0, 1.0, 0.0))
