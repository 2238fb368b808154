"""`quadnav sweep`: one configuration trained from several seeds, with figures over the seeds.

    quadnav sweep --preset improved --seeds 5 --out runs/sweep-improved
    quadnav sweep --preset improved --config docs/ablations/NAME.toml --seeds 3 --out ...

Seed N trains with `quadnav up` in OUT/seed-N, without the following evaluator (both cores
train), and takes its own time. Then `evaluator --ckpt` tests its final checkpoint on
--flights flights of each --split (OUT/seed-N/eval-SPLIT): the same flights for every seed.
A seed already trained, or already tested, is not run again, so an interrupted sweep goes
on where it stopped (with the same preset, configuration, precision and actors, or it stops
with an error: the seeds of one sweep train alike). Its records name each checkpoint within
its seed's directory, so a sweep's directory can be moved, and extended from anywhere.

With `--select N`, each seed's checkpoint is chosen before any test flight: every checkpoint
of the run flies N validation flights on each --select-split, a training split (default
`train`; OUT/seed-N/eval-validation, or eval-validation-SPLIT for another; flights seeded
apart from the tests'), and the one with the most successes over those splits is tested (ties:
fewer collisions, then the later one). Without it, the final checkpoint is tested.

A seed's replay buffer (about 390 MB for `improved`) is deleted once its training is
recorded: the sweep never trains a finished seed again. `--keep-replay` keeps it, to train
that run further with `quadnav up --resume`.

With `--ensemble K`, each seed's final checkpoint is tested together with the K-1 before it,
as one network (`evaluator --ensemble`: the argmax of the mean of their Q-values); a
configuration with `policy_every` makes them the run's last few flights' policy snapshots.
Its summary is OUT/sweep-ensembleK.json and .md, beside the final checkpoints' (a sweep of
the same OUT without it), and `evaluator.compare --tested --run LABEL=OUT/sweep-ensembleK.json`
takes it.

With `--curves`, every checkpoint written each `checkpoint_every` flights is tested too, on
the first split (the paper's protocol: Fig. 3 and Fig. 4 over training), and the sweep draws
them with their mean and 95 % bootstrap band over the seeds (`evaluator.compare`):
OUT/compare_collision.png and OUT/compare_reward_per_step.png, and each seed's final
checkpoint as a dot (OUT/compare_runs.png).

With `--trace`, each seed's test flights are recorded step by step (`evaluator --trace`,
OUT/seed-N/eval-SPLIT/traces/), for `python -m evaluator.trace`; a test already flown is not
flown again to trace it.

`kill -USR1 PID` (the sweep's own process) asks it to stop after the seed it is on: that seed
is trained and tested, no other starts, and the summary covers the seeds done; the same
command goes on with the next. Ctrl-C stops at once (the seed under way is taken up again).

Writes OUT/sweep.json and OUT/sweep.md (`deploy.sweep_summary`): each seed's training time
and rates, and over the seeds each rate's mean with its 95 % bootstrap interval and its
interquartile mean (`evaluator.intervals`). The median seed, by collision rate on the first
split, is named: the rule, fixed before the runs, for the run a document shows or ships.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

from common.cli import positive_int
from common.config import TrainConfig, load_config, preset_names
from common.protocol import checkpoint as ckpt
from common.runtime import python_module
from common.sim.scene import SPLITS
from deploy import cluster
from deploy.sweep_summary import RATES, markdown, summarise, summary_name
from evaluator import compare
from evaluator.metrics import Evaluation
from evaluator.policy import ensemble_name
from evaluator.report import load_evaluations

TRAINED = "trained.json"
"""A seed's record that its training finished: seed, seconds, flights."""


@dataclass
class SweepSpec:
    preset: str
    seeds: list[int]
    out: Path
    config: Path | None = None
    flights: int = 1000
    splits: tuple[str, ...] = ("test", "test-hard")
    workers: int = 2
    actors: int = 2
    precision: str = "auto"
    select: int = 0
    """Validation flights per checkpoint to choose each seed's by; 0: test the final one."""
    select_splits: tuple[str, ...] = ("train",)
    """The training splits those validation flights fly on, `select` flights each."""
    curves: bool = False
    """Test every periodic checkpoint on the first split too, and draw the curves."""
    keep_replay: bool = False
    """Keep each seed's replay buffer after its training (by default it is deleted)."""
    ensemble: int = 1
    """Test each seed's final checkpoint with the `ensemble` - 1 before it as one network."""
    trace: bool = False
    """Record every step of the test flights (`evaluator --trace`)."""

    @cached_property
    def cfg(self) -> TrainConfig:
        """The training configuration (`ValueError` when the preset or config is bad)."""
        return load_config(self.preset, self.config)


TRAINING_SPLITS = tuple(s for s in SPLITS if s.startswith("train"))
VALIDATION_SEED = 1
"""The validation flights' seed: flight i is seeded from (1, i), the tests' from (0, i)."""


def add_sweep_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="improved", choices=preset_names(),
                        help="training preset (default improved)")
    parser.add_argument("--config", type=Path, default=None, metavar="FILE",
                        help="TOML file overriding fields of the preset")
    parser.add_argument("--seeds", type=_seeds, default=list(range(5)), metavar="N|A-B|A,B,..",
                        help="how many seeds (0..N-1), a range or a list (default 5: 0-4)")
    parser.add_argument("--out", type=Path, required=True, help="the sweep's directory")
    parser.add_argument("--flights", type=positive_int, default=1000,
                        help="test flights per split for each final checkpoint (default 1000)")
    parser.add_argument("--split", action="append", choices=SPLITS, dest="splits",
                        help="test split (repeatable; default test and test-hard); the "
                             "median seed is chosen on the first")
    parser.add_argument("--workers", type=positive_int, default=2,
                        help="evaluator worker processes (default 2)")
    parser.add_argument("--actors", type=positive_int, default=2, help="actors per run (default 2)")
    cluster.add_precision_arg(parser)
    parser.add_argument("--select", type=positive_int, default=None, metavar="N",
                        help="choose each seed's checkpoint by N validation flights of each "
                             "on each --select-split (the most successes) instead of "
                             "testing the final one")
    parser.add_argument("--select-split", action="append", choices=TRAINING_SPLITS,
                        dest="select_splits",
                        help="a training split the --select flights fly on (repeatable; "
                             "default train)")
    parser.add_argument("--ensemble", type=positive_int, default=1, metavar="K",
                        help="test each seed's final checkpoint with the K-1 before it as one "
                             "network, the mean of their Q-values (default 1: alone)")
    parser.add_argument("--curves", action="store_true",
                        help="also test every checkpoint written each checkpoint_every "
                             "flights on the first split, and draw the curves over training "
                             "with a band over the seeds")
    parser.add_argument("--trace", action="store_true",
                        help="record every step of each seed's test flights (evaluator "
                             "--trace: OUT/seed-N/eval-SPLIT/traces/), for python -m "
                             "evaluator.trace")
    parser.add_argument("--keep-replay", action="store_true",
                        help="keep each seed's replay buffer once trained (about 390 MB a "
                             "seed with improved), to train it further with quadnav up "
                             "--resume; by default it is deleted")


def _seeds(text: str) -> list[int]:
    try:
        if "," in text:
            seeds = [int(s) for s in text.split(",")]
        elif "-" in text:
            first, last = (int(s) for s in text.split("-", 1))
            seeds = list(range(first, last + 1))
        else:
            seeds = list(range(positive_int(text)))
    except ValueError:
        raise argparse.ArgumentTypeError(f"want N, A-B or A,B,...; got {text!r}") from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"need distinct seeds >= 0, got {text!r}")
    return seeds


def seed_dir(spec: SweepSpec, seed: int) -> Path:
    return compare.seed_dir(spec.out, seed)


def eval_dir(spec: SweepSpec, seed: int, split: str) -> Path:
    return compare.eval_dir(spec.out, seed, split)


def validation_dir(spec: SweepSpec, seed: int, split: str) -> Path:
    return seed_dir(spec, seed) / ("eval-validation" if split == "train"
                                   else f"eval-validation-{split}")


def train(spec: SweepSpec, seed: int) -> dict[str, Any]:
    """Train seed `seed` (unless done before); its record from `TRAINED`."""
    run = seed_dir(spec, seed)
    record_file = run / TRAINED
    inputs = trained_with(spec)
    if record_file.is_file():
        record = json.loads(record_file.read_text())
        if _as_now(record.get("trained_with", inputs)) != inputs:
            raise RuntimeError(f"seed {seed} in {spec.out} was trained with other inputs "
                               f"({_differences(_as_now(record['trained_with']), inputs)}); "
                               "give a new --out, or the first run's options")
        return record
    began = time.monotonic()
    namespace = f"sweep-{time.strftime('%H%M%S')}-s{seed}"
    code = cluster.up(run, spec.preset, spec.actors, 100, 1, namespace, config=spec.config,
                      seed=seed, follow=False, precision=spec.precision)
    if code != 0:
        raise RuntimeError(f"seed {seed}: training failed (exit {code}); see {run / 'logs'}")
    final = ckpt.list_checkpoints(run)[-1]
    saved = ckpt.load_checkpoint(final)
    counters = saved["counters"]
    record = {"seed": seed, "train_s": round(time.monotonic() - began, 1),
              "checkpoint": str(final.relative_to(run)), "flights": int(saved["flights"]),
              "env_steps": int(counters["env_steps"]), "updates": int(counters["updates"]),
              "trained_with": inputs}
    record_file.write_text(json.dumps(record, indent=1) + "\n")
    if not spec.keep_replay:
        shutil.rmtree(ckpt.replay_dir(run), ignore_errors=True)
    return record


def final_checkpoint(spec: SweepSpec, seed: int, record: dict[str, Any]) -> Path:
    """The final checkpoint a `TRAINED` record names, in the seed's directory as it is now:
    a sweep's directory can be moved, or extended from another working directory. (Records
    before 2026-12-18 hold the path as given at the time; its file name is what counts.)"""
    return ckpt.checkpoint_dir(seed_dir(spec, seed)) / Path(record["checkpoint"]).name


def trained_with(spec: SweepSpec) -> dict[str, Any]:
    """What a seed's training depends on; a resumed sweep must give the same."""
    return {"preset": spec.preset, "config_fields": spec.cfg.to_dict(),
            "precision": spec.precision, "actors": spec.actors}


def _as_now(was: dict[str, Any]) -> dict[str, Any]:
    """A record's training inputs with the fields `TrainConfig` has gained since at their
    defaults: every new option defaults to what training did before it existed."""
    defaults = TrainConfig().to_dict()
    fields = was.get("config_fields", {})
    return {**was, "config_fields": {**{k: v for k, v in defaults.items() if k not in fields},
                                     **fields}}


def _differences(was: dict[str, Any], now: dict[str, Any]) -> str:
    changed = [f"{key} {was.get(key)!r}, now {now[key]!r}" for key in now
               if key != "config_fields" and was.get(key) != now[key]]
    fields_was, fields_now = was.get("config_fields", {}), now["config_fields"]
    changed += [f"{key} = {fields_was.get(key)!r}, now {fields_now[key]!r}"
                for key in fields_now if fields_was.get(key) != fields_now[key]]
    return "; ".join(changed)


def test(spec: SweepSpec, seed: int, checkpoint: Path, split: str) -> Evaluation:
    """The checkpoint's evaluation on `split`, with the ones before it for an ensemble
    (flown unless it is there already)."""
    return _evaluation(spec, seed, checkpoint, eval_dir(spec, seed, split), split,
                       spec.flights, 0, spec.ensemble, spec.trace)


def tested_as(checkpoint: Path, ensemble: int) -> Path:
    """How the evaluator names `checkpoint` flown with the `ensemble` - 1 before it
    (`evaluator.policy.from_checkpoint` of several): itself, or ``NAME#ensemble-K``."""
    return checkpoint.with_name(ensemble_name(checkpoint.name, ensemble))


def select(spec: SweepSpec, seed: int, record: dict[str, Any]) -> tuple[Path, list[Evaluation]]:
    """The checkpoint of seed `seed` to test, and the validation evaluations it was chosen by
    (none without `spec.select`: the final checkpoint)."""
    if not spec.select:
        return final_checkpoint(spec, seed, record), []
    paths = ckpt.list_checkpoints(seed_dir(spec, seed))
    validated = [[_evaluation(spec, seed, path, validation_dir(spec, seed, split), split,
                              spec.select, VALIDATION_SEED) for split in spec.select_splits]
                 for path in paths]

    def score(i: int) -> tuple[float, float, int]:
        flown = validated[i]
        return (sum(e.success_rate for e in flown), -sum(e.collision_rate for e in flown),
                flown[0].flights_trained)

    return paths[max(range(len(paths)), key=score)], [e for row in validated for e in row]


def curve(spec: SweepSpec, seed: int) -> list[Evaluation]:
    """Seed `seed`'s checkpoints of every `checkpoint_every` flights, tested on the first
    split (in its report, so a tested checkpoint among them is flown once)."""
    cfg, run, split = spec.cfg, seed_dir(spec, seed), spec.splits[0]
    paths = [ckpt.checkpoint_path(run, flights)
             for flights in range(cfg.checkpoint_every, cfg.flights + 1, cfg.checkpoint_every)]
    return [_evaluation(spec, seed, path, eval_dir(spec, seed, split), split, spec.flights, 0)
            for path in paths if path.is_file()]


def _evaluation(spec: SweepSpec, seed: int, checkpoint: Path, out: Path, split: str,
                flights: int, flight_seed: int, ensemble: int = 1,
                trace: bool = False) -> Evaluation:
    # `out` holds the evaluations of this seed's checkpoints only, so the file name names one
    # (the path they were flown from may be another, if the sweep has moved since)
    name = tested_as(checkpoint, ensemble).name

    def flown() -> list[Evaluation]:
        return [e for e in load_evaluations(out) if Path(e.checkpoint).name == name]

    found = flown()
    if not found:
        subprocess.run(python_module("evaluator.main", "--ckpt", str(checkpoint),
                                     "--ensemble", str(ensemble), "--flights", str(flights),
                                     "--workers", str(spec.workers), "--split", split,
                                     "--seed", str(flight_seed), "--out", str(out),
                                     *(["--trace"] if trace else [])),
                       check=True)
        found = flown()
    if not found or (found[0].flights, found[0].seed) != (flights, flight_seed):
        raise RuntimeError(f"seed {seed}: no {flights}-flight evaluation in {out}")
    return found[0]


def run_sweep(spec: SweepSpec, stop_after_seed: threading.Event | None = None) -> dict[str, Any]:
    """Train and test every seed (what is not done yet), then write the summary. Once
    `stop_after_seed` is set, no further seed starts: the summary covers the seeds done."""
    spec.out.mkdir(parents=True, exist_ok=True)
    records, evaluations = [], {split: [] for split in spec.splits}
    curves: list[list[Evaluation]] = []
    for n, seed in enumerate(spec.seeds, 1):
        if stop_after_seed is not None and stop_after_seed.is_set() and records:
            print(f"sweep: stopped as asked after {len(records)} of {len(spec.seeds)} seeds; "
                  f"the same command goes on with seed {seed}", flush=True)
            break
        print(f"sweep: seed {seed} ({n}/{len(spec.seeds)})", flush=True)
        record = train(spec, seed)
        chosen, validated = select(spec, seed, record)
        if spec.ensemble > 1:
            record = {**record, "tested": str(tested_as(chosen, spec.ensemble).relative_to(
                seed_dir(spec, seed)))}
        if validated:
            record = {**record, "tested": str(chosen.relative_to(seed_dir(spec, seed))),
                      "validation": [
                {"checkpoint": e.checkpoint, "split": e.split,
                 "flights_trained": e.flights_trained,
                 **{k: getattr(e, k) for k in RATES}} for e in validated]}
        records.append(record)
        if spec.curves:
            curves.append(curve(spec, seed))
        for split in spec.splits:
            evaluations[split].append(test(spec, seed, chosen, split))
    summary = summarise(spec, records, evaluations, curves)
    (spec.out / f"{summary_name(spec)}.json").write_text(json.dumps(summary, indent=1) + "\n")
    (spec.out / f"{summary_name(spec)}.md").write_text(markdown(summary))
    if curves:
        label = spec.preset + (f" + {spec.config.stem}" if spec.config else "")
        series = {label: curves}
        compare.plot(series, {}, compare.check_protocol(series), spec.out)
    return summary


def main(args: argparse.Namespace) -> int:
    if args.select_splits and not args.select:
        print("quadnav sweep: error: --select-split needs --select N", file=sys.stderr)
        return 2
    if args.select and args.ensemble > 1:
        print("quadnav sweep: error: --ensemble tests the final checkpoints; it does not go "
              "with --select", file=sys.stderr)
        return 2
    spec = SweepSpec(args.preset, args.seeds, args.out, args.config, args.flights,
                     tuple(args.splits or ("test", "test-hard")), args.workers, args.actors,
                     args.precision, args.select or 0,
                     tuple(args.select_splits or ("train",)), args.curves, args.keep_replay,
                     args.ensemble, args.trace)
    try:
        spec.cfg  # noqa: B018  (loads and checks it, once)
    except ValueError as e:
        print(f"quadnav sweep: error: {e}", file=sys.stderr)
        return 2
    stop_after_seed = threading.Event()

    def finish_this_seed(signum: int, frame: object) -> None:
        stop_after_seed.set()
        print("\nsweep: SIGUSR1: no further seed will start once this one is trained and "
              "tested", flush=True)

    signal.signal(signal.SIGUSR1, finish_this_seed)
    try:
        summary = run_sweep(spec, stop_after_seed)
    except (RuntimeError, subprocess.CalledProcessError) as e:
        print(f"quadnav sweep: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\nquadnav sweep: interrupted; run the same command again to go on")
        return 130
    print(markdown(summary))
    print(f"wrote {spec.out / summary_name(spec)}.json and .md")
    return 0
