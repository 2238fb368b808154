"""The two rules the learner and the actors share: how much to train and how much to explore.

Each rule has a learner half and an actor half. Both halves live here, so they cannot drift
apart. `docs/design.md` §2.3 and §2.4 give the reasons.

**Replay ratio and pacing.** The learner makes one update per `update_every` env steps,
counted over all actors (paper §III-F: 50). The clock (`trainable_steps`) counts the env steps
received while the replay held at least `learning_starts` transitions. The learner never trains
ahead of this clock. With `pace_actors` (a rate limiter like Reverb's SampleToInsertRatio) the
actors do not run ahead of it either:

- *learner half* (`ReplayRatio.env_steps_allowed`): every weights message carries the
  cluster's env-step count beyond which training would be more than `2 * publish_every`
  updates behind the clock;
- *pre-training* (`demo_updates`): once the cluster has counted `demo_steps` env steps (the
  planner's flights, DQfD's pre-training phase), the clock allows `demo_updates` updates more,
  so the paced actors wait while the learner makes them on the demonstrations alone, and the
  network's first own flights start from weights trained that much longer;
- *actor half* (`Pacer`): an actor estimates the cluster's count as the learner's count at
  the weights it runs plus `cluster_size` times its own steps since then. Before a step that
  would reach the limit, it flushes its batch and waits for newer weights.

**Exploration** (paper §III-C). ε decays linearly from `eps_start` to `eps_end` over
`eps_decay_steps` env steps of the whole cluster. The learner computes it (`cluster_epsilon`)
and sends it with the weights. An actor flies with it, or, with `per_actor_eps`, with the
Ape-X ε_i = ε^(1 + 7 i / (N - 1)) of its rank i among N actors (`actor_epsilon`). With
`random_warmup`, ε is 1 for every actor until the cluster's first `learning_starts` env steps
are taken (1^k = 1, so the ranks agree), and the schedule's from then on: the replay starts
with uniformly random flights, not with what one untrained network happens to prefer.

**Learning rate.** Constant (`lr`), or, with `lr_end` > 0, linear from `lr` at the first
flight to `lr_end` at the last (`learning_rate`): smaller steps as the run ends, so the
final checkpoint is not caught mid-swing.

**Resets.** With `reset_every`, the learner resets its networks (`resets_due`) at every
`reset_every` training flights before the last, as BBF does every so many updates: what it
learnt from its first flights stops steering what it learns from the rest, while the replay
keeps all of them.
"""

from __future__ import annotations

from dataclasses import dataclass

from common.config import TrainConfig
from common.protocol import wire

NO_LIMIT = wire.MAX_INT
"""`env_steps_allowed` when the learner does not ask for pacing (the wire's largest int)."""


# --- exploration

def cluster_epsilon(cfg: TrainConfig, env_steps: int) -> float:
    """ε after `env_steps` env steps of all actors: linear decay (paper §III-C), after
    `learning_starts` steps at 1 with `random_warmup`."""
    if cfg.random_warmup and env_steps < cfg.learning_starts:
        return 1.0
    frac = min(1.0, env_steps / cfg.eps_decay_steps)
    return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)


def actor_epsilon(epsilon: float, rank: int, cluster_size: int, per_actor: bool) -> float:
    """The ε an actor flies with: the learner's `epsilon`, or Ape-X's ε_i for `rank` of
    `cluster_size` when `per_actor` (rank 0 explores most, rank N-1 least: ε^8)."""
    if not per_actor or cluster_size <= 1:
        return epsilon
    return epsilon ** (1 + 7 * rank / (cluster_size - 1))


def resets_due(cfg: TrainConfig, flights: int) -> int:
    """The resets a run has made by `flights` training flights: one at each multiple of
    `reset_every` before its last flight (none for 0)."""
    if cfg.reset_every <= 0:
        return 0
    return min(flights, cfg.flights - 1) // cfg.reset_every


def learning_rate(cfg: TrainConfig, flights: int) -> float:
    """The learning rate after `flights` training flights."""
    if cfg.lr_end <= 0:
        return cfg.lr
    frac = min(1.0, flights / cfg.flights)
    return cfg.lr + frac * (cfg.lr_end - cfg.lr)


# --- replay ratio and pacing

@dataclass(frozen=True)
class ReplayRatio:
    """The learner's half of the replay-ratio rule."""

    update_every: int
    learning_starts: int
    lag: int
    """Updates training may be behind the clock before paced actors wait."""
    pace: bool
    demo_steps: int = 0
    demo_updates: int = 0
    """Updates the clock allows on top once the cluster has counted `demo_steps` env steps."""

    @classmethod
    def of(cls, cfg: TrainConfig) -> ReplayRatio:
        return cls(cfg.update_every, cfg.learning_starts, 2 * cfg.publish_every,
                   cfg.pace_actors, cfg.demo_steps, cfg.demo_updates)

    def pretraining(self, env_steps: int) -> int:
        """The pre-training updates the clock allows after `env_steps` of the cluster's."""
        return self.demo_updates if env_steps >= self.demo_steps else 0

    def is_trainable(self, replay_size: int) -> bool:
        """Whether env steps received now count on the clock."""
        return replay_size >= self.learning_starts

    def updates_due(self, trainable_steps: int, updates: int, env_steps: int) -> int:
        """Updates the clock allows now, less those made (negative: ahead, never happens)."""
        return trainable_steps // self.update_every + self.pretraining(env_steps) - updates

    def usual_lag(self, actors: int, transition_batch: int) -> int:
        """Updates training is behind the clock in a healthy run: `lag` when paced, plus
        those of one transition batch from every actor arriving at once."""
        in_flight = -(-actors * transition_batch // self.update_every)
        return (self.lag if self.pace else 0) + in_flight

    def env_steps_allowed(self, env_steps: int, trainable_steps: int, updates: int,
                          replay_size: int) -> int:
        """The cluster's env-step count beyond which training would be more than `lag`
        updates behind (`NO_LIMIT` without pacing; 0 at least). Before learning starts, the
        steps the replay still lacks are allowed on top."""
        if not self.pace:
            return NO_LIMIT
        missing = max(0, self.learning_starts - replay_size)
        owed = updates + self.lag - self.pretraining(env_steps)
        return max(0, env_steps + missing + owed * self.update_every - trainable_steps)


class Pacer:
    """The actor's half: may this actor take one more step under the running weights?"""

    def __init__(self) -> None:
        self.allowed = NO_LIMIT
        self._learner_steps = 0  # the learner's env steps when the running weights were made
        self._own_steps = 0  # this actor's env steps when they were swapped in

    def on_weights(self, learner_steps: int, allowed: int, own_steps: int) -> None:
        """New weights run from now: the learner had `learner_steps`, allows `allowed`."""
        self._learner_steps, self.allowed, self._own_steps = learner_steps, allowed, own_steps

    def cluster_estimate(self, own_steps: int, cluster_size: int) -> int:
        """The learner's count at the running weights + `cluster_size` x our steps since."""
        return self._learner_steps + cluster_size * (own_steps - self._own_steps)

    def may_step(self, own_steps: int, cluster_size: int) -> bool:
        return self.cluster_estimate(own_steps, cluster_size) < self.allowed

    def release(self) -> None:
        """Fly on unpaced until the next weights (the learner has gone silent)."""
        self.allowed = NO_LIMIT
