"""The learner's ledger (learner/ledger.py): every transition received or lost, dropped when its
episode cannot be rebuilt, milestones, restarts, rejections; and its checkpoint state."""

from __future__ import annotations

import numpy as np

from common.protocol import wire
from learner.ledger import Ledger


def batch(seq: int, n: int = 3, *, actor: int = 1, episode: int = 0, first: bool = False,
          done: bool = False) -> wire.TransitionBatch:
    terminated = np.zeros(n, bool)
    terminated[-1] = done
    return wire.TransitionBatch(
        actor=actor, seq=seq, episode=episode,
        first_frame=np.zeros((80, 80), np.uint8) if first else None,
        frames=np.ones((n, 80, 80), np.uint8), actions=np.zeros(n, np.uint8),
        rewards=np.zeros(n, np.float32), terminated=terminated, truncated=np.zeros(n, bool))


def test_a_whole_episode_is_usable_and_a_gap_breaks_it_until_the_next_start():
    ledger = Ledger(checkpoint_every=100)
    verdicts = [ledger.accept(b) for b in (
        batch(0, first=True), batch(3), batch(8), batch(11, done=True),  # 6, 7 lost
        batch(14, episode=1, first=True), batch(17, episode=1, done=True))]
    assert [v.usable for v in verdicts] == [True, True, False, False, True, True]
    assert [v.lost for v in verdicts] == [0, 0, 2, 0, 0, 0]
    c = ledger.counters
    assert (c.transitions_received, c.transitions_lost, c.env_steps, c.flights) == (18, 2, 18, 2)
    ledger.drop(1, 6)  # what the learner does with the two unusable batches
    assert ledger.counters.transitions_dropped == 6
    track = ledger.actors[1]
    assert (track.received, track.lost, track.gaps, track.dropped) == (18, 2, 1, 6)


def test_a_restarted_actor_starts_a_new_sequence():
    ledger = Ledger(checkpoint_every=100)
    ledger.accept(batch(0, first=True))
    ledger.accept(batch(3))
    again = ledger.accept(batch(0, first=True, episode=0))
    assert again.restarted and again.usable and again.lost == 0
    assert ledger.actors[1].next_seq == 3


def test_milestones_fall_exactly_every_checkpoint_every_flights():
    ledger = Ledger(checkpoint_every=2)
    milestones = [ledger.accept(batch(3 * i, first=True, episode=i, done=True)).milestone
                  for i in range(5)]
    assert milestones == [None, 2, None, 4, None]


def test_a_verdict_names_the_flight_its_batch_ended():
    ledger = Ledger(checkpoint_every=100)
    flights = [ledger.accept(batch(3 * i, first=i % 2 == 0, episode=i // 2,
                                   done=i % 2 == 1)).flight for i in range(4)]
    assert flights == [None, 1, None, 2]


def test_actors_are_tracked_apart():
    ledger = Ledger(checkpoint_every=100)
    ledger.accept(batch(0, actor=1, first=True))
    ledger.accept(batch(0, actor=2, first=True))
    assert ledger.accept(batch(3, actor=2)).usable
    assert ledger.accept(batch(9, actor=1)).lost == 6
    assert ledger.actors[2].lost == 0


def test_episode_reports_rejections_and_membership_show_in_the_snapshot():
    ledger = Ledger(checkpoint_every=100)
    ledger.report(wire.EpisodeSummary(actor=4, episode=0, steps=10, episode_return=2.5,
                                      collided=False, reached_goal=True, truncated=False,
                                      transitions_sent=10, weights_version=3, epsilon=0.1,
                                      steps_per_s=50.0, weights_rejected=1))
    assert [ledger.reject(r) for r in ("garbage", "garbage", "value")] == [1, 2, 1]
    assert (ledger.join(4), ledger.join(2), ledger.leave(4)) == (1, 2, 1)
    snap = ledger.snapshot()
    assert snap["messages_rejected"] == 3
    assert snap["rejected_by_reason"] == {"garbage": 2, "value": 1}
    assert (snap["actors_alive"], snap["actors_alive_ids"]) == (1, [2])
    assert snap["actors"]["4"]["weights_version"] == 3
    assert snap["actors"]["4"]["weights_rejected"] == 1


def test_state_round_trips_counters_and_each_actors_sequence():
    ledger = Ledger(checkpoint_every=100)
    ledger.accept(batch(0, first=True))
    ledger.accept(batch(5))
    ledger.count_trainable(4)
    resumed = Ledger(checkpoint_every=100)
    resumed.load_state_dict(ledger.state_dict())
    assert resumed.counters == ledger.counters
    assert resumed.actors[1].next_seq == 8
    assert resumed.accept(batch(8)).lost == 0  # the sequence continues where it was
