"""The rules learner and actors share (common/schedule.py): ε, the replay ratio, pacing."""

from __future__ import annotations

import dataclasses

import pytest

from common.config import load_config
from common.schedule import (
    NO_LIMIT,
    Pacer,
    ReplayRatio,
    actor_epsilon,
    cluster_epsilon,
    learning_rate,
    resets_due,
)
from learner.trainer import Trainer


def test_epsilon_decays_linearly_then_stays():
    cfg = dataclasses.replace(load_config("paper"), eps_start=0.1, eps_end=0.001,
                              eps_decay_steps=1000)
    assert cluster_epsilon(cfg, 0) == 0.1
    assert cluster_epsilon(cfg, 500) == pytest.approx(0.0505)
    assert cluster_epsilon(cfg, 1000) == cluster_epsilon(cfg, 10**6) == pytest.approx(0.001)


def test_random_warmup_explores_fully_until_learning_starts_then_follows_the_schedule():
    cfg = dataclasses.replace(load_config("improved"), eps_start=0.5, eps_end=0.01,
                              eps_decay_steps=8000, learning_starts=500)
    on = dataclasses.replace(cfg, random_warmup=True)
    assert cluster_epsilon(cfg, 0) == 0.5  # off: the schedule from the first step
    assert cluster_epsilon(on, 0) == cluster_epsilon(on, 499) == 1.0
    assert cluster_epsilon(on, 500) == cluster_epsilon(cfg, 500) < 0.5
    assert cluster_epsilon(on, 10**6) == pytest.approx(0.01)
    # every rank explores fully during the warm-up, Ape-X's ranks apart after it
    assert {actor_epsilon(cluster_epsilon(on, 0), r, 4, per_actor=True) for r in range(4)} == {1.0}
    assert actor_epsilon(cluster_epsilon(on, 500), 3, 4, per_actor=True) < 0.01


def test_resets_fall_at_each_multiple_of_reset_every_before_the_last_flight():
    cfg = dataclasses.replace(load_config("improved"), flights=300)
    assert [resets_due(cfg, f) for f in (0, 150, 299, 300)] == [0, 0, 0, 0]
    every_150 = dataclasses.replace(cfg, reset_every=150)
    assert [resets_due(every_150, f) for f in (0, 149, 150, 299, 300, 400)] == [0, 0, 1, 1, 1, 1]
    every_100 = dataclasses.replace(cfg, reset_every=100)
    assert [resets_due(every_100, f) for f in (99, 100, 199, 200, 300)] == [0, 1, 1, 2, 2]


def test_learning_rate_constant_or_linear_over_the_flights():
    cfg = dataclasses.replace(load_config("improved"), lr=5e-4, flights=300)
    assert learning_rate(cfg, 0) == learning_rate(cfg, 300) == 5e-4
    cfg = dataclasses.replace(cfg, lr_end=5e-5)
    assert learning_rate(cfg, 0) == 5e-4
    assert learning_rate(cfg, 150) == pytest.approx(2.75e-4)
    assert learning_rate(cfg, 300) == learning_rate(cfg, 900) == pytest.approx(5e-5)
    trainer = Trainer(cfg)
    trainer.set_lr(learning_rate(cfg, 150))
    assert [g["lr"] for g in trainer.optimizer.param_groups] == [pytest.approx(2.75e-4)]
    with pytest.raises(ValueError, match="lr_end"):
        dataclasses.replace(cfg, lr_end=-1.0)


def test_adams_epsilon_is_the_configs_and_kept_on_resume():
    cfg = dataclasses.replace(load_config("improved"), adam_eps=1.5e-4)
    trainer = Trainer(cfg)
    assert [g["eps"] for g in trainer.optimizer.param_groups] == [1.5e-4]
    resumed = Trainer(load_config("improved"))  # built with the default, then resumed
    assert [g["eps"] for g in resumed.optimizer.param_groups] == [1e-8]
    resumed.load_state_dict(trainer.state_dict())
    assert [g["eps"] for g in resumed.optimizer.param_groups] == [1.5e-4]
    for bad in (0.0, -1e-8):
        with pytest.raises(ValueError, match="adam_eps"):
            dataclasses.replace(cfg, adam_eps=bad)


def test_ape_x_epsilon_per_rank():
    eps = 0.4
    assert actor_epsilon(eps, 0, 8, per_actor=True) == eps
    assert actor_epsilon(eps, 7, 8, per_actor=True) == pytest.approx(eps ** 8)
    assert actor_epsilon(eps, 1, 3, per_actor=True) == pytest.approx(eps ** 4.5)
    assert actor_epsilon(eps, 5, 8, per_actor=False) == eps
    assert actor_epsilon(eps, 0, 1, per_actor=True) == eps  # one actor: the schedule's


def test_updates_due_follow_the_clock():
    ratio = ReplayRatio(update_every=50, learning_starts=500, lag=20, pace=False)
    assert ratio.updates_due(trainable_steps=0, updates=0, env_steps=0) == 0
    assert ratio.updates_due(trainable_steps=149, updates=0, env_steps=649) == 2
    assert ratio.updates_due(trainable_steps=149, updates=2, env_steps=649) == 0
    assert not ratio.is_trainable(499) and ratio.is_trainable(500)
    assert ratio.env_steps_allowed(1000, 900, 10, 5000) == NO_LIMIT  # no pacing asked


def test_pacing_allows_the_lag_and_the_warm_up():
    ratio = ReplayRatio(update_every=2, learning_starts=100, lag=20, pace=True)
    # learning started, training caught up: the lag's worth of env steps more
    assert ratio.env_steps_allowed(env_steps=1000, trainable_steps=900, updates=450,
                                   replay_size=5000) == 1040
    # 10 updates behind: only 10 updates' worth of steps left
    assert ratio.env_steps_allowed(1000, 900, 440, 5000) == 1020
    # the replay still lacks 30 transitions before learning starts: those on top
    assert ratio.env_steps_allowed(70, 0, 0, 70) == 70 + 30 + 40


def test_pretraining_owes_updates_and_holds_the_actors_until_made():
    ratio = ReplayRatio(update_every=2, learning_starts=100, lag=20, pace=True,
                        demo_steps=1000, demo_updates=300)
    # before the planner's phase ends: the ratio alone
    assert ratio.updates_due(trainable_steps=898, updates=449, env_steps=998) == 0
    assert ratio.env_steps_allowed(998, 898, 449, 998) == 998 + 40
    # the cluster reaches demo_steps: 300 updates more are due, and no step is allowed
    # until all but the lag's worth of them are made
    assert ratio.updates_due(900, 450, env_steps=1000) == 300
    assert ratio.env_steps_allowed(1000, 900, 450, 1000) == 1000 - 280 * 2
    assert ratio.env_steps_allowed(1000, 900, 450 + 280, 1000) == 1000
    # made: the ratio again, the 300 counted on top for the rest of the run
    assert ratio.updates_due(900, 750, env_steps=1000) == 0
    assert ratio.env_steps_allowed(1000, 900, 750, 1000) == 1040
    assert ratio.updates_due(1900, 1250, env_steps=2000) == 0
    assert ratio.env_steps_allowed(1000, 900, 0, 1000) == 0  # more owed than flown: none
    assert ReplayRatio.of(load_config("improved")).pretraining(10**6) == 0  # off by default
    assert ReplayRatio.of(load_config("taught")).pretraining(2999) == 0
    assert ReplayRatio.of(load_config("taught")).pretraining(3000) == 3000


def test_the_usual_lag_is_pacings_plus_one_batch_from_every_actor():
    paced = ReplayRatio(update_every=2, learning_starts=100, lag=20, pace=True)
    assert paced.usual_lag(actors=2, transition_batch=16) == 20 + 16
    unpaced = ReplayRatio(update_every=50, learning_starts=100, lag=20, pace=False)
    assert unpaced.usual_lag(actors=3, transition_batch=16) == 1  # 48 steps: a part-update
    assert unpaced.usual_lag(actors=0, transition_batch=16) == 0


def test_a_pacer_estimates_the_cluster_and_waits_at_the_limit():
    pacer = Pacer()
    assert pacer.may_step(own_steps=10**9, cluster_size=8)  # no weights yet: no limit
    pacer.on_weights(learner_steps=100, allowed=110, own_steps=20)
    assert pacer.cluster_estimate(own_steps=22, cluster_size=2) == 104
    steps = 20
    while pacer.may_step(steps, cluster_size=2):
        steps += 1
    assert steps == 25  # 5 own steps x 2 actors = the 10 allowed
    pacer.release()
    assert pacer.may_step(steps, cluster_size=2)
