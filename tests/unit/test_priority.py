"""Prioritized replay: the sum tree's draws, the importance weights, the buffer and the loss."""

from __future__ import annotations

import dataclasses
import io

import numpy as np
import pytest
import torch

from common.config import load_config
from common.network import QNetwork
from learner.losses import td_loss, train_step
from learner.priority import SumTree, importance_weights
from learner.replay import ReplayBuffer


def frame(uid: int) -> np.ndarray:
    return np.full((80, 80), uid % 251, np.uint8)


def filled(n: int, alpha: float = 1.0, capacity: int = 64, **kw) -> ReplayBuffer:
    """A prioritized buffer holding `n` one-step transitions; transition t has action t % 13
    and reward t."""
    buf = ReplayBuffer(capacity, priority_exponent=alpha, **kw)
    buf.start_episode(0, frame(0))
    for t in range(n):
        buf.add(0, t % 13, float(t), frame(t + 1), False, False)
    return buf


@pytest.mark.parametrize("capacity", [1, 5, 64, 1000])
def test_sum_tree_draws_in_proportion_and_never_a_zero(capacity: int) -> None:
    rng = np.random.default_rng(0)
    values = rng.random(capacity) * (rng.random(capacity) > 0.3)
    values[0] = 0.5  # at least one positive
    tree = SumTree(capacity)
    tree.set(np.arange(capacity), values)
    assert tree.total == pytest.approx(values.sum())
    drawn = tree.sample(200_000, rng)
    counts = np.bincount(drawn, minlength=capacity)
    assert counts[values == 0].sum() == 0
    expected = values / values.sum() * drawn.size
    big = expected > 1000
    assert np.allclose(counts[big], expected[big], rtol=0.1)


def test_sum_tree_updates_and_rejects_bad_input() -> None:
    tree = SumTree(10)
    tree.set([1, 1, 7], [5.0, 2.0, 3.0])  # a later duplicate wins
    assert tree.total == pytest.approx(5.0)
    assert list(tree.get([1, 7])) == [2.0, 3.0]
    tree.set(7, 0.0)
    assert set(tree.sample(100, np.random.default_rng(1))) == {1}
    with pytest.raises(IndexError):
        tree.set(10, 1.0)
    with pytest.raises(ValueError):
        tree.set(0, -1.0)
    with pytest.raises(ValueError, match="every priority is 0"):
        SumTree(3).sample(4, np.random.default_rng(0))


def test_importance_weights() -> None:
    w = importance_weights(np.array([0.1, 0.2, 0.4]), beta=0.5)
    assert w.dtype == np.float32
    assert w.max() == 1.0
    assert np.allclose(w, [1.0, 2 ** -0.5, 4 ** -0.5])
    assert np.all(importance_weights(np.array([0.1, 0.3]), beta=0.0) == 1.0)


def test_new_transitions_get_the_largest_priority_and_td_errors_set_the_rest() -> None:
    buf = filled(20)
    batch = buf.sample(256, beta=1.0)
    assert np.all(batch.weights == 1.0)  # all at the initial priority: uniform
    buf.update_priorities(np.arange(20), np.where(np.arange(20) == 3, 100.0, 1.0))
    batch = buf.sample(4000, beta=1.0)
    share = np.mean(batch.indices == 3)
    assert share == pytest.approx(100 / 119, abs=0.03)
    assert np.all(batch.rewards[batch.indices == 3] == 3.0)  # indices name the transitions
    # the frequent one has the small weight, the rare ones weight 1
    assert np.allclose(batch.weights[batch.indices == 3], 0.01, rtol=1e-3)
    assert np.all(batch.weights[batch.indices != 3] == 1.0)
    # a new transition comes in at the largest priority seen (100)
    buf.add(0, 0, 99.0, frame(99), False, False)
    assert np.mean(buf.sample(4000).indices == 20) == pytest.approx(100 / 219, abs=0.03)


def test_a_slot_reused_since_the_draw_keeps_its_new_transitions_priority() -> None:
    buf = filled(8, capacity=8)
    batch = buf.sample(8)
    for t in range(4):  # the ring turns: slots 0-3 now hold new transitions
        buf.add(0, 0, 50.0 + t, frame(50 + t), False, False)
    td = np.full(8, 9.0)
    buf.update_priorities(batch.indices, td, batch.stamps)
    reused = np.isin(batch.indices, [0, 1, 2, 3])
    assert reused.any() and not reused.all()
    priorities = buf._priorities.get(np.arange(8))
    assert np.all(priorities[[0, 1, 2, 3]] == 1.0)  # the new ones' (the largest so far, 1)
    kept = np.unique(batch.indices[~reused])
    assert np.allclose(priorities[kept], 9.0 + 1e-6, rtol=1e-5)


def test_a_prioritized_draw_never_yields_a_transition_whose_frames_are_gone() -> None:
    buf = ReplayBuffer(40, frame_slack=0, priority_exponent=0.6)  # a ring of 50 frames
    for t in range(100):  # one-step episodes: 2 frames per transition
        buf.start_episode(0, frame(2 * t))
        buf.add(0, 1, float(t), frame(2 * t + 1), True, False)
    batch = buf.sample(2000)
    assert len(buf) == 25
    assert batch.rewards.min() >= 75.0  # only the last 25 episodes' transitions
    assert np.all(batch.obs[:, 0, 0, 0] == (2 * batch.rewards.astype(int)) % 251)


def test_uniform_buffer_has_no_weights_and_no_priorities() -> None:
    buf = ReplayBuffer(16)
    buf.start_episode(0, frame(0))
    buf.add(0, 1, 1.0, frame(1), False, False)
    assert buf.sample(3).weights is None
    with pytest.raises(ValueError, match="prioritized"):
        buf.update_priorities(np.array([0]), np.array([1.0]))
    with pytest.raises(ValueError):
        ReplayBuffer(16, priority_exponent=-1.0)


def test_priorities_survive_a_snapshot() -> None:
    buf = filled(10)
    buf.update_priorities(np.arange(10), np.arange(10) + 1.0)
    f = io.BytesIO()
    torch.save(buf.state_dict(), f)
    f.seek(0)
    again = ReplayBuffer(64, priority_exponent=1.0)
    again.load_state_dict(torch.load(f, weights_only=True))
    a, b = buf.sample(500), again.sample(500)
    assert np.array_equal(a.indices, b.indices) and np.array_equal(a.weights, b.weights)
    # a uniform buffer's snapshot loads into a prioritized one at equal priorities
    plain = ReplayBuffer(64)
    plain.start_episode(0, frame(0))
    for t in range(10):
        plain.add(0, 1, float(t), frame(t + 1), False, False)
    again.load_state_dict(plain.state_dict())
    counts = np.bincount(again.sample(5000).indices, minlength=64)
    assert counts[10:].sum() == 0 and counts[:10].min() > 350


@pytest.mark.parametrize("huber", [False, True])
def test_weighted_loss(huber: bool) -> None:
    q = torch.tensor([[1.0, 2.0], [0.0, 5.0], [3.0, 3.0]], requires_grad=True)
    actions, targets = torch.tensor([0, 1, 1]), torch.tensor([2.0, 0.0, 3.5])
    plain = td_loss(q, actions, targets, huber=huber)
    ones = td_loss(q, actions, targets, huber=huber, weights=torch.ones(3))
    assert torch.allclose(plain, ones)
    td_loss(q, actions, targets, huber=huber, weights=torch.tensor([1.0, 0.0, 0.5])).backward()
    assert q.grad[1].abs().sum() == 0  # a zero weight takes the sample out of the gradient
    assert q.grad[0, 0] != 0 and q.grad[2, 1] != 0
    with pytest.raises(ValueError, match="weights"):
        td_loss(q, actions, targets, weights=torch.ones(2))


def test_train_step_returns_the_td_errors_of_a_prioritized_batch() -> None:
    cfg = dataclasses.replace(load_config("improved"), per_alpha=0.6)
    torch.manual_seed(0)
    online, target = QNetwork(), QNetwork()
    opt = torch.optim.Adam(online.parameters(), lr=1e-4)
    buf = filled(40, alpha=0.6, n_step=1)
    batch = buf.sample(8, beta=0.4)
    with torch.no_grad():
        q = online(torch.from_numpy(batch.obs)).gather(
            1, torch.from_numpy(batch.actions)[:, None]).squeeze(1)
        next_q = target(torch.from_numpy(batch.next_obs))
        next_a = online(torch.from_numpy(batch.next_obs)).argmax(1, keepdim=True)
        y = torch.from_numpy(batch.rewards) + torch.from_numpy(batch.discounts) * \
            next_q.gather(1, next_a).squeeze(1)
    out = train_step(online, target, opt, batch, cfg)
    assert np.allclose(out["td_errors"], (y - q).numpy(), atol=1e-5)
    uniform = dataclasses.replace(cfg, per_alpha=0.0)  # weights alone (a bootstrap mask's)
    assert "td_errors" not in train_step(online, target, opt, batch, uniform)
