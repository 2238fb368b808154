"""The TD target and loss on hand-made batches whose answers are worked out in the comments."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from common.config import TrainConfig
from common.network import QNetwork
from learner.losses import (
    advantage_learning_targets,
    bootstrap_masks,
    margin_loss,
    masked_batch,
    td_loss,
    td_targets,
    train_step,
)
from learner.replay import Batch, TorchBatch

# Two samples, three actions.
Q = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
ACTIONS = torch.tensor([2, 0])  # Q(s, a) = [3, 4]
REWARDS = torch.tensor([1.0, -1.0])
DISCOUNTS = torch.tensor([0.9, 0.9])  # gamma = 0.9, k = 1
NOT_DONE = torch.tensor([0.0, 0.0])
NEXT_Q_TARGET = torch.tensor([[0.5, 2.0, 1.0], [3.0, 1.0, 0.0]])  # max = [2, 3]


def test_plain_dqn_target_and_loss() -> None:
    # y0 = 1 + 0.9 * 2 = 2.8, y1 = -1 + 0.9 * 3 = 1.7
    y = td_targets(REWARDS, DISCOUNTS, NOT_DONE, NEXT_Q_TARGET)
    torch.testing.assert_close(y, torch.tensor([2.8, 1.7]))
    # errors 2.8 - 3 = -0.2, 1.7 - 4 = -2.3; mean of squares (0.04 + 5.29) / 2 = 2.665
    assert td_loss(Q, ACTIONS, y).item() == pytest.approx(2.665)


def test_terminal_sample_does_not_bootstrap() -> None:
    # y0 = 1 (terminated), y1 = 1.7; errors -2, -2.3; (4 + 5.29) / 2 = 4.645
    y = td_targets(REWARDS, DISCOUNTS, torch.tensor([1.0, 0.0]), NEXT_Q_TARGET)
    torch.testing.assert_close(y, torch.tensor([1.0, 1.7]))
    assert td_loss(Q, ACTIONS, y).item() == pytest.approx(4.645)


def test_double_dqn_uses_online_argmax() -> None:
    next_q_online = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])  # argmax = [2, 1]
    # Q_target(s', [2, 1]) = [1.0, 1.0]: y0 = 1 + 0.9 = 1.9, y1 = -1 + 0.9 = -0.1
    y = td_targets(REWARDS, DISCOUNTS, NOT_DONE, NEXT_Q_TARGET, next_q_online)
    torch.testing.assert_close(y, torch.tensor([1.9, -0.1]))
    # errors 1.9 - 3 = -1.1, -0.1 - 4 = -4.1; (1.21 + 16.81) / 2 = 9.01
    assert td_loss(Q, ACTIONS, y).item() == pytest.approx(9.01)


def test_huber_loss() -> None:
    y = torch.tensor([2.8, 1.7])  # errors -0.2 and -2.3, as in the plain case
    # smooth L1 (beta 1): 0.5 * 0.2^2 = 0.02; 2.3 - 0.5 = 1.8; mean 0.91
    assert td_loss(Q, ACTIONS, y, huber=True).item() == pytest.approx(0.91)


def test_n_step_discount_is_per_sample() -> None:
    discounts = torch.tensor([0.9**3, 0.9**2])  # k = 3 and a flushed k = 2
    # y0 = 1 + 0.729 * 2 = 2.458, y1 = -1 + 0.81 * 3 = 1.43
    y = td_targets(REWARDS, discounts, NOT_DONE, NEXT_Q_TARGET)
    torch.testing.assert_close(y, torch.tensor([2.458, 1.43]))


def test_loss_gradient_flows_only_through_q() -> None:
    q = Q.clone().requires_grad_(True)
    y = torch.tensor([2.8, 1.7], requires_grad=True)
    td_loss(q, ACTIONS, y).backward()
    # d/dQ(s,a) of mean (y - Q)^2 = -(y - Q) = [0.2, 2.3] on the taken actions only
    torch.testing.assert_close(q.grad, torch.tensor([[0.0, 0.0, 0.2], [2.3, 0.0, 0.0]]))
    assert y.grad is None


def test_shape_mismatch_is_rejected() -> None:
    with pytest.raises(ValueError):
        td_targets(REWARDS, DISCOUNTS[:1], NOT_DONE, NEXT_Q_TARGET)
    with pytest.raises(ValueError):
        td_loss(Q, ACTIONS, torch.zeros(3))


def test_advantage_learning_lowers_the_targets_of_actions_below_the_best() -> None:
    y = td_targets(REWARDS, DISCOUNTS, NOT_DONE, NEXT_Q_TARGET)  # [2.8, 1.7]
    q_target_s = torch.tensor([[1.0, 2.0, 3.0], [4.0, 6.0, 5.0]])
    # sample 0 took action 2, the best: unchanged; sample 1 took action 0, 2 below the best
    # (6): its target falls by 0.9 * 2 = 1.8
    al = advantage_learning_targets(y, q_target_s, ACTIONS, alpha=0.9)
    torch.testing.assert_close(al, torch.tensor([2.8, 1.7 - 1.8]))
    torch.testing.assert_close(advantage_learning_targets(y, q_target_s, ACTIONS, 0.0), y)
    with pytest.raises(ValueError, match="advantage_learning"):
        TrainConfig(advantage_learning=1.0)


def test_advantage_learning_widens_the_action_gap_of_a_trained_network() -> None:
    """One state, two actions whose rewards differ by 0.1, ending the episode: the Bellman
    targets are the rewards, a gap of 0.1; with alpha = 0.5 the worse action's fixed point is
    its reward less half its gap to the best, a gap of 0.1 / (1 - 0.5) = 0.2."""
    torch.manual_seed(0)
    net = QNetwork(num_actions=2)
    cfg = TrainConfig(advantage_learning=0.5, lr=1e-3, target_every=1)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    obs = np.zeros((2, 4, 80, 80), np.uint8)
    batch = Batch(obs=obs, actions=np.array([0, 1]), rewards=np.array([1.0, 1.1], np.float32),
                  next_obs=obs, dones=np.ones(2, np.float32),
                  discounts=np.full(2, 0.99, np.float32))
    for _ in range(600):
        train_step(net, copy.deepcopy(net), optimizer, batch, cfg)
    with torch.no_grad():
        q = net(torch.from_numpy(obs[:1]), None)[0]
    assert float(q[1]) == pytest.approx(1.1, abs=0.01)
    assert float(q[1] - q[0]) == pytest.approx(0.2, abs=0.02)


def test_margin_loss_is_dqfds_on_the_expert_actions_alone() -> None:
    # Q = [[1, 2, 3], [4, 5, 6]], the expert's actions [2, 0]. Sample 0: its action leads by
    # 1 > 0.8, so max_a [Q + 0.8 (a != 2)] = max(1.8, 2.8, 3) = 3 - Q(s, 2) = 0. Sample 1:
    # max(4, 5.8, 6.8) - 4 = 2.8. -1: no expert action.
    both = margin_loss(Q, torch.tensor([2, 0]))
    assert both.item() == pytest.approx((0.0 + 2.8) / 2)
    assert margin_loss(Q, torch.tensor([2, -1])).item() == pytest.approx(0.0)
    assert margin_loss(Q, torch.tensor([-1, 0])).item() == pytest.approx(2.8)
    assert margin_loss(Q, torch.tensor([-1, -1])).item() == 0.0  # no expert action
    # any action, not only the one taken: max(1.8, 2, 3.8) - 2 and max(4.8, 5, 6.8) - 5
    assert margin_loss(Q, torch.tensor([1, 1])).item() == pytest.approx(1.8)
    q = Q.clone().requires_grad_()
    margin_loss(q, torch.tensor([-1, 0])).backward()
    # sample 1: d/dQ of Q(s, 2) + 0.8 - Q(s, 0): +1 on action 2, -1 on action 0
    assert q.grad.tolist() == [[0.0, 0.0, 0.0], [-1.0, 0.0, 1.0]]
    with pytest.raises(ValueError, match="experts"):
        margin_loss(Q, torch.zeros(3))


def test_bootstrap_masks_give_each_network_its_own_fixed_share() -> None:
    stamps = np.arange(0, 400_000, 4)  # first frames' sequence numbers, 100,000 transitions
    masks = bootstrap_masks(stamps, 3, 0.5, seed=7)
    assert masks.shape == (3, stamps.size) and masks.dtype == bool
    assert np.allclose(masks.mean(axis=1), 0.5, atol=0.01)
    # the networks' shares are drawn apart: two agree on about half the transitions
    assert abs((masks[0] == masks[1]).mean() - 0.5) < 0.01
    assert abs((masks[1] == masks[2]).mean() - 0.5) < 0.01
    # the same transition, drawn again (alone or among others), counts for the same networks
    assert np.array_equal(bootstrap_masks(stamps[5:9], 3, 0.5, seed=7), masks[:, 5:9])
    assert not np.array_equal(bootstrap_masks(stamps, 3, 0.5, seed=8), masks)
    assert np.allclose(bootstrap_masks(stamps, 2, 0.25, seed=7).mean(axis=1), 0.25, atol=0.01)
    assert bootstrap_masks(stamps, 2, 1.0, seed=7).all()


def test_a_masked_batch_weighs_its_share_up_and_drops_the_rest() -> None:
    batch = TorchBatch(obs=torch.zeros(4, 1), actions=torch.tensor([0, 1, 2, 0]),
                       rewards=torch.zeros(4), next_obs=torch.zeros(4, 1),
                       dones=torch.zeros(4), discounts=torch.full((4,), 0.9),
                       experts=torch.tensor([1, 2, -1, 0]))
    mask = torch.tensor([True, False, True, False])
    seen = masked_batch(batch, mask, 0.5)
    assert seen.weights.tolist() == [2.0, 0.0, 2.0, 0.0]
    assert seen.experts.tolist() == [1, -1, -1, -1]
    prioritized = masked_batch(batch._replace(weights=torch.tensor([0.5, 1.0, 0.25, 1.0])),
                               mask, 0.5)
    assert prioritized.weights.tolist() == [1.0, 0.0, 0.5, 0.0]
    # the TD loss over the batch is its share's mean, in expectation the whole batch's
    q, targets = torch.tensor([[1.0, 0, 0], [0, 5.0, 0], [0, 0, 3.0], [2.0, 0, 0]]), torch.zeros(4)
    loss = td_loss(q, batch.actions, targets, weights=seen.weights)
    assert loss.item() == pytest.approx((2 * 1.0 + 2 * 9.0) / 4)


class _Linear(torch.nn.Module):
    """A network small enough to fit a batch in a few steps: Q = W frames + b."""

    def __init__(self) -> None:
        super().__init__()
        self.fc = torch.nn.Linear(4 * 80 * 80, 13)

    def forward(self, obs: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        return self.fc(obs.float().flatten(1) / 255.0)


def test_the_demo_loss_makes_the_experts_actions_the_greedy_ones() -> None:
    """Also where the expert would have done otherwise than the action taken (a labelled step
    of the network's flight)."""
    fixed = _fixed_batch()
    experts = (fixed.actions + 1) % 13
    batch = fixed._replace(experts=experts)
    greedy = {}
    for weight in (0.0, 1.0):
        torch.manual_seed(0)
        online = _Linear()
        target = copy.deepcopy(online)
        optimizer = torch.optim.Adam(online.parameters(), lr=1e-3)
        cfg = TrainConfig(double_dqn=True, huber=True, demo_loss=weight)
        for _ in range(100):
            train_step(online, target, optimizer, batch, cfg)
        with torch.no_grad():
            greedy[weight] = online(torch.from_numpy(batch.obs)).argmax(1).numpy()
    assert (greedy[1.0] == experts).all()
    assert (greedy[0.0] != experts).any()  # the TD loss alone does not imitate


def _fixed_batch(size: int = 8) -> Batch:
    rng = np.random.default_rng(0)
    return Batch(
        obs=rng.integers(0, 256, (size, 4, 80, 80), dtype=np.uint8),
        actions=rng.integers(0, 13, size).astype(np.int64),
        rewards=rng.normal(size=size).astype(np.float32),
        next_obs=rng.integers(0, 256, (size, 4, 80, 80), dtype=np.uint8),
        dones=np.array([1, 0] * (size // 2), np.float32),
        discounts=np.full(size, 0.99, np.float32),
    )


@pytest.mark.parametrize(
    "cfg",
    [TrainConfig(), TrainConfig(double_dqn=True, huber=True, grad_clip=10.0)],
    ids=["paper", "improved"],
)
def test_train_step_reduces_loss_and_leaves_target_alone(cfg: TrainConfig) -> None:
    torch.manual_seed(0)
    online = QNetwork()
    target = copy.deepcopy(online)
    target_before = {k: v.clone() for k, v in target.state_dict().items()}
    optimizer = torch.optim.Adam(online.parameters(), lr=1e-3)
    batch = _fixed_batch()
    first = train_step(online, target, optimizer, batch, cfg)
    assert set(first) >= {"loss", "q_mean", "grad_norm"}
    for _ in range(30):
        last = train_step(online, target, optimizer, batch.to_torch(), cfg)
    assert last["loss"] < 0.5 * first["loss"]
    for name, tensor in target.state_dict().items():
        assert torch.equal(tensor, target_before[name]), name
    assert all(p.grad is None for p in target.parameters())
