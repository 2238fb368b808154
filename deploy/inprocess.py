"""The whole DQN loop in one process: a learner and N actors over the in-memory transport.

    from common.config import load_config
    from deploy.inprocess import run_in_process

    run = run_in_process(load_config("smoke"), "runs/local", actors=2)
    print(run.learner.stats()["updates"], [a.stats.env_steps for a in run.actors])

The same `Learner` and `Actor` as the distributed service, with an `InMemoryBus` in place of
Zenoh: each role has its own transport, the actors fly in threads, the learner trains in the
caller's thread until its preset's flights are done. This is the place to read the loop
(docs/design.md, "Read this first"), and what the in-process tests run.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from actors.actor import Actor
from common.config import TrainConfig
from common.contracts import run_role
from common.transport.memory import InMemoryBus, InMemoryTransport
from learner.service import Learner


@dataclass
class InProcessRun:
    """What ran (all closed): the learner, the actors, and whether the flights were done."""

    learner: Learner
    actors: list[Actor]
    finished: bool


def run_in_process(cfg: TrainConfig, run_dir: str | Path, *, actors: int = 2,
                   namespace: str = "local", seed: int = 0, timeout: float = 600.0,
                   before_stop: Callable[[Learner, list[Actor]], object] | None = None,
                   ) -> InProcessRun:
    """Train `cfg` with `actors` actors until its flights are done (or `timeout` s).

    `before_stop(learner, actors)` runs once training has ended, while the actors still fly
    (a test waits there for them to take the newest weights). A learner that trained its
    flights announces the end and the actors stop by themselves, as in the service."""
    bus = InMemoryBus()
    learner = Learner(cfg, InMemoryTransport(bus), run_dir, namespace=namespace, seed=seed)
    team = [Actor(cfg, InMemoryTransport(bus), i, namespace=namespace, seed=seed)
            for i in range(actors)]
    stop, learner_stop = threading.Event(), threading.Event()

    threads = [threading.Thread(target=run_role, args=(a, stop), name=f"actor-{a.id}",
                                daemon=True) for a in team]
    timer = threading.Timer(timeout, learner_stop.set)  # a bound, not a schedule
    learner.start()
    for thread in threads:
        thread.start()
    timer.start()
    try:
        learner.run(learner_stop)
        if before_stop is not None:
            before_stop(learner, team)
    finally:
        timer.cancel()
        if learner.finished:  # it announces the end: the actors stop by themselves
            learner.close()
        stop.set()  # otherwise (timeout, error) they are stopped
        for thread in threads:
            thread.join(timeout=30)  # each actor closes itself
        if not learner.finished:
            learner.close()
    return InProcessRun(learner, team, learner.finished)
