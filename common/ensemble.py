"""Several Q-networks flying as one (`QEnsemble`: the mean of their Q-values), and the helpers
that build, split and load them.

A run with `networks` > 1 trains that many value networks (`learner.trainer.Trainer`) and
flies them as one; so does the evaluator's `--ensemble K` with a run's last K checkpoints. An
ensemble's state dict names each network's tensors `members.K.*` (`MEMBER_PREFIX`); the
weights message, checkpoints and policy files carry them so.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from common.network import QNetwork, load_named_arrays

if TYPE_CHECKING:
    from common.config import TrainConfig


class QEnsemble(nn.Module):
    """Several Q-networks acting as one: Q(s, .) is the mean of theirs (e.g. a run's last few
    checkpoints, so that the greedy action does not hang on where the last update left one
    network). They must all take the flight state, or none.

    With `pessimism` k it is the mean less k times their spread (the standard deviation over
    the networks, per action): with k > 0 the greedy action is one they agree is good, an
    uncertainty-averse choice; with k < 0, one that some of them value highly, an optimistic
    one. 0: the mean."""

    def __init__(self, members: list[QNetwork], pessimism: float = 0.0) -> None:
        super().__init__()
        if not members:
            raise ValueError("an ensemble needs at least one network")
        if len({m.flight_state for m in members}) > 1:
            raise ValueError("an ensemble's networks must all take the flight state, or none")
        if not np.isfinite(pessimism):
            raise ValueError(f"pessimism must be a finite number, got {pessimism}")
        self.members = nn.ModuleList(members)
        self.pessimism = float(pessimism)

    @property
    def flight_state(self) -> bool:
        return self.members[0].flight_state

    def forward(self, x: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        q = torch.stack([m(x, state) for m in self.members])
        if not self.pessimism:
            return q.mean(dim=0)
        return q.mean(dim=0) - self.pessimism * q.std(dim=0, correction=0)


def network_of(cfg: TrainConfig) -> QNetwork | QEnsemble:
    """The network a training configuration trains and flies: a `QNetwork`, or for
    `cfg.networks` > 1 a `QEnsemble` of that many (its tensors named `members.K.*`)."""
    return as_one([QNetwork.of(cfg) for _ in range(cfg.networks)])


def as_one(nets: list[QNetwork], pessimism: float = 0.0) -> QNetwork | QEnsemble:
    """These networks flying as one: the network itself if there is one, else their
    `QEnsemble` (with `pessimism`)."""
    return nets[0] if len(nets) == 1 else QEnsemble(nets, pessimism)


def members_of(net: QNetwork | QEnsemble) -> list[QNetwork]:
    """The networks `net` is made of, in order: itself for a `QNetwork`."""
    return list(net.members) if isinstance(net, QEnsemble) else [net]


MEMBER_PREFIX = "members."
"""How a `QEnsemble`'s state dict names its networks' tensors: members.K.conv1.weight, ..."""


def split_members(tensors: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Named tensors (a state dict or wire arrays) per network, in order: those of a
    `QEnsemble` split by their `members.K.` prefix; one network's as they are."""
    if not tensors or not all(name.startswith(MEMBER_PREFIX) for name in tensors):
        return [dict(tensors)]
    members: dict[int, dict[str, Any]] = {}
    for name, tensor in tensors.items():
        index, _, rest = name[len(MEMBER_PREFIX):].partition(".")
        if not index.isdigit() or not rest:
            return [dict(tensors)]  # not an ensemble's names: checked as one network's
        members.setdefault(int(index), {})[rest] = tensor
    if sorted(members) != list(range(len(members))):
        return [dict(tensors)]
    return [members[k] for k in range(len(members))]


def flying(*weights: Mapping[str, np.ndarray], pessimism: float = 0.0) -> QNetwork | QEnsemble:
    """A `QNetwork` in eval mode holding these named arrays; for several, a `QEnsemble` of
    them (in the order given), with `pessimism`."""
    nets = []
    for w in weights:
        net = QNetwork.like(w).eval()
        load_named_arrays(net, dict(w))
        nets.append(net)
    return as_one(nets, pessimism).eval()
