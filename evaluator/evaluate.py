"""One evaluation, end to end: fly a policy's test flights, add them to a report.

Shared by `evaluator --ckpt`/`--baseline` (`evaluator.main`) and `evaluator --follow`
(`evaluator.follow`), so both write exactly the same report format.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

from evaluator import report, trace
from evaluator.metrics import Evaluation, short_name
from evaluator.policy import Policy
from evaluator.protocol import FlightSettings, run_flights

log = logging.getLogger("quadnav.evaluator")


@dataclass(frozen=True)
class EvalOptions:
    """What the user chose; camera and step limit default to the policy's training ones."""

    flights: int = 1000
    """Test flights per checkpoint (paper §IV-A: 1000)."""
    workers: int = 1
    """Worker processes (one per core uses the machine)."""
    split: str = "test"
    """Places to fly (paper §IV-A: where the quadcopter has not flown before)."""
    scene: str | None = None
    """A scene file to fly instead of the split's procedural places."""
    seed: int = 0
    """Flight i is seeded from (seed, i)."""
    epsilon: float = 0.0
    """ε of the test flights (our choice: 0, greedy; 0.001 = the paper's final ε)."""
    camera: str | None = None
    """Camera override; None: the checkpoint's training camera."""
    max_steps: int | None = None
    """Step-limit override; None: the checkpoint's training limit."""
    depth_noise: float = 0.0
    """Depth noise of the test flights' camera (relative); 0: clean, whatever the training."""
    dropout: float = 0.0
    """Chance a pixel of the test flights' camera has no return; 0: none."""
    progress: bool = True
    """Show a tqdm progress bar over flights."""
    device: str = "cpu"
    """Where the network computes its actions ("cpu", "cuda")."""
    trace: bool = False
    """Also write every step of every flight to OUT/traces/<checkpoint>.jsonl
    (`evaluator.trace`)."""

    def settings_for(self, policy: Policy) -> FlightSettings:
        # The navigator baseline has no network to be ε-greedy with: it always goes forward.
        epsilon = 0.0 if policy.weights is None else self.epsilon
        env = replace(policy.env, camera=self.camera or policy.env.camera,
                      max_steps=self.max_steps or policy.env.max_steps)
        return FlightSettings(split=self.split, scene=self.scene, env=env, epsilon=epsilon,
                              seed=self.seed, device=self.device,
                              depth_noise=self.depth_noise, dropout=self.dropout,
                              trace=self.trace)


def evaluate(policy: Policy, options: EvalOptions, out_dir: str | Path,
             stop: threading.Event | None = None) -> tuple[Evaluation, list[Evaluation]]:
    """Fly `policy`'s test flights, merge the result into `out_dir`'s report and rewrite it.

    Returns the new evaluation and all of the report's (flights-trained order). Raises
    `protocol.EvaluationInterrupted` (nothing written) when `stop` is set meanwhile.
    """
    settings = options.settings_for(policy)
    label = short_name(policy.name)
    log.info("%s: %d test flights on the %s, %d worker(s), camera %s, step limit %d, ε %g",
             label, options.flights, f"scene {settings.scene}" if settings.scene
             else f"{settings.split} split", options.workers, settings.env.camera,
             settings.env.max_steps, settings.epsilon)
    start = time.monotonic()
    results = run_flights(policy, settings, options.flights, options.workers, stop=stop,
                          progress=options.progress, desc=label)
    evaluation = report.make_evaluation(policy, settings, results, workers=options.workers,
                                        elapsed_s=time.monotonic() - start)
    evaluations = report.merge(report.load_evaluations(out_dir), evaluation)
    report.write_report(out_dir, evaluations)
    if options.trace:
        written = trace.write(Path(out_dir) / "traces" / trace.file_name(label), results)
        log.info("%s: every step of the flights in %s (python -m evaluator.trace %s)", label,
                 written, written)
    e = evaluation
    log.info("%s: %d flights, collision %.1f %%, success %.1f %%, reward/step %+.3f ± %.3f "
             "(%.2f flights/s)", label, e.flights, 100 * e.collision_rate,
             100 * e.success_rate, e.reward_per_step_mean, e.reward_per_step_stderr,
             e.flights_per_s)
    return evaluation, evaluations
