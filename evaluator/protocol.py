"""The paper's test-flight protocol (paper §IV-A, docs/design.md §4), spread over worker processes.

A test phase flies `flights` flights (1000 in the paper) on places never used in training
(`split="test"`) with ε = 0: the network's greedy action at every step (our choice; a small ε
such as the paper's final 0.001 can be asked for). A flight ends at the goal, at a collision or
at the step limit.

**Reproducible whatever the parallelism.** Flight `i` draws everything from
`SeedSequence([seed, i])` alone: one child seeds `env.reset` (the layout and the start), the
other the ε draws. The environment carries nothing from one flight to the next that changes
its physics (checked: flights flown in another order give identical trajectories, fixed scene
included), so `--workers 2` gives exactly the numbers of `--workers 1`. Workers also run
PyTorch on one thread (`torch.set_num_threads(1)`), the single-threaded kernels being the same
everywhere.

**Workers** are `spawn`ed processes (never `fork`: the parent may hold a Zenoh session),
each with its own PyBullet env and network, fed chunks of flight indices. One worker flies
in-process (no start-up cost). Batched inference over several envs per worker was measured
and does not pay here: on this 2-core machine one forward pass costs 1.46 ms for one stack and
1.16 ms per stack for two (1.3 ms for 4 or 8), against ~11 ms of rendering and physics per
env step with the default camera, i.e. at most ~3 %.
"""

from __future__ import annotations

import math
import multiprocessing
import pickle
import signal
import tempfile
import threading
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from tqdm import tqdm

from common.sim.navigator import navigator_turn_deg
from common.spec import NUM_ACTIONS, PolicyEnv
from evaluator.metrics import PROTOCOL_KEYS, FlightResult
from evaluator.policy import Pilot, Policy
from evaluator.trace import FlightTrace

if TYPE_CHECKING:  # pybullet prints a banner on stderr when imported: only workers import it,
    from common.sim.env import QuadNavEnv  # so a bad checkpoint's error stays one line

MAX_CHUNK = 10
"""Flights per worker task at most: small enough for a smooth progress bar and a quick stop."""


class EvaluationInterrupted(Exception):
    """The stop event was set: the evaluation was abandoned half-way (SIGINT/SIGTERM)."""


@dataclass(frozen=True)
class FlightSettings:
    """Everything that fixes a flight besides the policy and its index."""

    split: str = "test"
    """Places to fly: "test" never appear in training (paper §IV-A)."""
    scene: str | None = None
    """A scene file to fly instead of procedural places."""
    env: PolicyEnv = PolicyEnv()
    """Camera, step limit, navigator and turns: the evaluator takes the policy's training
    ones (its camera and step limit may be told others)."""
    epsilon: float = 0.0
    """Chance of a uniformly random action per step (our choice: 0, greedy)."""
    seed: int = 0
    """Flight i is seeded from (seed, i) only."""
    device: str = "cpu"
    """Where the network computes its actions (`common.devices.resolve_device`'s result)."""
    depth_noise: float = 0.0
    """Depth noise of the camera, relative (`QuadNavEnv`'s `depth_noise`); 0: clean frames."""
    dropout: float = 0.0
    """Chance a pixel has no return (`QuadNavEnv`'s `dropout`); 0: none."""
    trace: bool = False
    """Record every step of every flight (`evaluator.trace`); changes nothing that is flown."""

    def protocol(self, flights: int) -> dict[str, object]:
        """What `Evaluation.protocol` of `flights` flown so will say."""
        flat = {**asdict(self), **asdict(self.env), "flights": flights}
        return {k: flat[k] for k in PROTOCOL_KEYS}


def flight_seeds(seed: int, index: int) -> tuple[int, np.random.Generator]:
    """(env reset seed, ε generator) of flight `index`: from (seed, index) alone."""
    env_seq, eps_seq = np.random.SeedSequence([seed, index]).spawn(2)
    return int(env_seq.generate_state(1)[0]), np.random.default_rng(eps_seq)


def fly(env: QuadNavEnv, pilot: Pilot, settings: FlightSettings, index: int) -> FlightResult:
    """Flight `index`: the pilot's actions (ε-greedy if asked; the pilot sees every step all
    the same), until goal, collision or step limit."""
    env_seed, rng = flight_seeds(settings.seed, index)
    obs, info = env.reset(seed=env_seed)
    trace = FlightTrace(env.scene, info, env.turn_deg) if settings.trace else None
    total, steps = 0.0, 0
    while True:
        turn = navigator_turn_deg(info["position"], math.radians(info["yaw_deg"]), env.scene.goal)
        action = pilot.act(obs, turn, info["flight_state"], new_flight=steps == 0)
        if settings.epsilon > 0 and rng.random() < settings.epsilon:
            action = int(rng.integers(NUM_ACTIONS))
        if trace is not None:
            trace.decided(info, turn, action, getattr(pilot, "last_q_values", None))
        obs, reward, terminated, truncated, info = env.step(action)
        if trace is not None:
            trace.stepped(info, reward, env.clearance())
        total, steps = total + reward, steps + 1
        if terminated or truncated:
            break
    outcome = "collision" if info["collided"] else "goal" if info["reached_goal"] else "timeout"
    return FlightResult(index=index, outcome=outcome, steps=steps, total_reward=total,
                        hit=info["hit"],
                        height_above_goal_m=float(info["position"][2] - env.scene.goal[2]),
                        trace=None if trace is None else trace.record())


class _Worker:
    """One env and one network, flying chunks of flights."""

    def __init__(self, settings: FlightSettings, policy: Policy) -> None:
        from common.sim.env import QuadNavEnv

        self.settings = settings
        self.env = QuadNavEnv(split=settings.split, scene=settings.scene, **asdict(settings.env),
                              depth_noise=settings.depth_noise, dropout=settings.dropout)
        self.pilot = policy.pilot(settings.device)

    def run(self, indices: range) -> list[FlightResult]:
        return [fly(self.env, self.pilot, self.settings, i) for i in indices]

    def close(self) -> None:
        self.pilot.close()
        self.env.close()


_worker: _Worker | None = None


def _init_worker(settings: FlightSettings, policy_file: str) -> None:
    global _worker
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    torch.set_num_threads(1)
    _worker = _Worker(settings, pickle.loads(Path(policy_file).read_bytes()))


def _run_chunk(indices: range) -> list[FlightResult]:
    assert _worker is not None, "worker not initialised"
    return _worker.run(indices)


def chunks(flights: int, workers: int) -> list[range]:
    """Flight indices cut into tasks, ~4 per worker for load balance, at most `MAX_CHUNK`."""
    size = max(1, min(MAX_CHUNK, math.ceil(flights / (4 * workers))))
    return [range(i, min(i + size, flights)) for i in range(0, flights, size)]


def run_flights(policy: Policy, settings: FlightSettings, flights: int, workers: int = 1, *,
                stop: threading.Event | None = None, progress: bool = True,
                desc: str = "test flights") -> list[FlightResult]:
    """Fly flights 0..flights-1 with `workers` processes; results in index order.

    Raises `EvaluationInterrupted` as soon as `stop` is set (workers are terminated).
    """
    if flights < 1 or workers < 1:
        raise ValueError("need flights >= 1 and workers >= 1")
    stop = stop or threading.Event()
    bar = tqdm(total=flights, desc=desc, unit="flight", disable=not progress, leave=False)
    results: list[FlightResult] = []
    try:
        for part in _results(policy, settings, flights, workers, stop):
            results += part
            bar.update(len(part))
    finally:
        bar.close()
    return sorted(results, key=lambda r: r.index)


def _results(policy: Policy, settings: FlightSettings, flights: int, workers: int,
             stop: threading.Event) -> Iterator[list[FlightResult]]:
    tasks = chunks(flights, workers)
    if workers == 1:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # the same kernels as in a worker process
        worker = _Worker(settings, policy)
        try:
            for task in tasks:
                part = []
                for i in task:  # check between flights: stop within one flight's time
                    if stop.is_set():
                        raise EvaluationInterrupted()
                    part.append(fly(worker.env, worker.pilot, settings, i))
                yield part
        finally:
            worker.close()
            torch.set_num_threads(threads)
        return
    context = multiprocessing.get_context("spawn")  # never fork after zenoh.open
    with tempfile.TemporaryDirectory(prefix="quadnav-eval-") as folder:
        # The policy reaches the workers through a file, not as the pool's initargs: spawn
        # writes a child's start-up data into a pipe whose reading end the parent holds until
        # the write ends, so a child dying before it reads megabytes of weights (Ctrl-C
        # reaching the process group as the pool starts) would block this process for ever.
        # A file's name fits in the pipe at once.
        policy_file = Path(folder) / "policy.pickle"
        policy_file.write_bytes(pickle.dumps(policy))
        pool = context.Pool(min(workers, len(tasks)), _init_worker, (settings, str(policy_file)))
        try:
            pending = pool.imap_unordered(_run_chunk, tasks)
            for _ in tasks:
                while True:
                    if stop.is_set():
                        raise EvaluationInterrupted()
                    try:
                        part = pending.next(timeout=0.2)
                        break
                    except multiprocessing.TimeoutError:
                        continue
                yield part
        except BaseException:
            pool.terminate()  # abandon the rest (stop, Ctrl-C, a worker's error)
            raise
        else:
            pool.close()
        finally:
            pool.join()
