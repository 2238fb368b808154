"""A training flight's summary, as an actor reports it to the learner."""

from __future__ import annotations

from common.protocol import wire


def an_episode(episode: int = 0, *, collided: bool = False, reached_goal: bool = False,
               episode_return: float = 0.0, actor: int = 0,
               demonstration: bool = False) -> wire.EpisodeSummary:
    """A 20-step flight with the given outcome (the other fields at plausible values)."""
    return wire.EpisodeSummary(actor=actor, episode=episode, steps=20,
                               episode_return=episode_return, collided=collided,
                               reached_goal=reached_goal, truncated=False, transitions_sent=20,
                               weights_version=1, epsilon=0.1, steps_per_s=50.0,
                               demonstration=demonstration)
