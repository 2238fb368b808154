"""`quadnav up`: the whole cluster on one machine with one command (docs/design.md §6).

Starts the learner, N actors and a following evaluator as separate OS processes. They talk over
embedded Zenoh on loopback: the learner listens on a free 127.0.0.1 port, the others connect to
it (peer mode, no broker to install). With `router`, a Zenoh router (`quadnav router`) listens
there instead and every role is its client (deploy/zenoh/client.json5), the topology for many
actors. Shows progress (flights trained, env steps/s, the recent training flights' collision
rate and the latest checkpoint's test collision rate). When the preset's flights are done the
learner announces the end: the actors stop, the evaluator evaluates the final checkpoint and
stops (then the router), and `up` prints the evaluation table. Ctrl-C stops every process
cleanly (the learner writes its checkpoint) and prints what was evaluated so far.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from common.config import load_config
from common.devices import PRECISIONS
from common.protocol import checkpoint as ckpt
from common.runtime import free_port, python_module, stop_processes
from evaluator.metrics import Evaluation
from evaluator.report import REPORT_JSON, format_table, is_evaluated, load_evaluations
from learner.stats import STATS_FILE

CLIENT_CONFIG = Path(__file__).parent / "zenoh" / "client.json5"
"""The Zenoh config that makes a role a client of the router."""
STOP_TIMEOUT_S = 30.0
"""How long a process may take to stop after SIGTERM before it is killed."""
ACTOR_NICE = 5
"""The actors' CPU priority, lowered (`nice`): paced actors wait for the learner's updates
anyway, so on shared cores the updates go first (docs/design.md §2.3)."""
EVALUATOR_NICE = 10
"""The following evaluator's CPU priority, lowered further: training goes first on the
shared cores, and the evaluator flies in the time the paced actors leave idle, then catches
up with the checkpoints once training is done."""
FINAL_EVAL_TIMEOUT_S = 900.0
"""How long to wait for the evaluation of the final checkpoint once training is done."""


def add_precision_arg(parser: argparse.ArgumentParser) -> None:
    """The learner's `--precision`, for the commands that start one."""
    parser.add_argument("--precision", choices=PRECISIONS, default="auto",
                        help="the learner's (learner --precision; default auto: bfloat16 "
                             "where the CPU has it and it is faster)")


@dataclass
class Cluster:
    run_dir: Path
    preset: str
    actors: int
    eval_flights: int
    eval_workers: int
    namespace: str
    config: Path | None = None
    seed: int = 0
    router: bool = False
    precision: str = "auto"
    """The learner's `--precision`."""
    follow: bool = True
    """Run the following evaluator (off: every core trains; `quadnav sweep` tests later)."""
    port: int = 0
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)

    @property
    def eval_dir(self) -> Path:
        return self.run_dir / "eval"

    def start(self) -> None:
        self.port = free_port()
        endpoint = f"tcp/127.0.0.1:{self.port}"
        logs = self.run_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        if self.router:
            self._spawn("router", "deploy.cli", "router", "--listen", endpoint)
            learner_net = client = ["--zenoh-config", str(CLIENT_CONFIG), "--connect", endpoint]
        else:
            learner_net, client = ["--listen", endpoint], ["--connect", endpoint]
        common = ["--preset", self.preset, "--namespace", self.namespace,
                  *(["--config", str(self.config)] if self.config else [])]
        self._spawn("learner", "learner.main", "--run-dir", str(self.run_dir), *learner_net,
                    "--seed", str(self.seed), "--precision", self.precision, *common)
        for i in range(self.actors):
            self._spawn(f"actor-{i}", "actors.main", "--id", str(i), "--seed", str(self.seed),
                        "--nice", str(ACTOR_NICE), *client, *common)
        if not self.follow:
            return
        self._spawn("evaluator", "evaluator.main", "--follow", "--run-dir", str(self.run_dir),
                    "--flights", str(self.eval_flights), "--workers", str(self.eval_workers),
                    "--no-progress", "--nice", str(EVALUATOR_NICE), *client,
                    "--namespace", self.namespace)

    @property
    def roles(self) -> list[str]:
        """The processes that end by themselves with the run (all but the router)."""
        return [name for name in self.procs if name != "router"]

    def _spawn(self, name: str, module: str, *args: str) -> None:
        log = open(self.run_dir / "logs" / f"{name}.log", "w")
        self.procs[name] = subprocess.Popen(
            python_module(module, *args), stdout=log, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, start_new_session=True)  # Ctrl-C is ours to forward

    def failed(self) -> str | None:
        """The name of a process that died on its own with an error, if any."""
        for name, proc in self.procs.items():
            code = proc.poll()
            if code not in (None, 0):
                return name
        return None

    def stop(self) -> None:
        """SIGTERM, then wait; SIGKILL what does not stop in time. Never leaves a process.
        The router goes last, so that the roles' last messages still get through it."""
        stop_processes([self.procs[n] for n in self.roles], STOP_TIMEOUT_S)
        if "router" in self.procs:
            stop_processes([self.procs["router"]], STOP_TIMEOUT_S)

    def stats(self) -> dict | None:
        """The learner's `learner_stats.json`, or None while there is none."""
        try:
            return json.loads((self.run_dir / STATS_FILE).read_text())
        except (OSError, ValueError):
            return None

    def evaluations(self) -> list[Evaluation]:
        return load_evaluations(self.eval_dir)


def up(run_dir: Path, preset: str, actors: int, eval_flights: int, eval_workers: int,
       namespace: str, config: Path | None = None, seed: int = 0,
       router: bool = False, follow: bool = True, precision: str = "auto") -> int:
    try:
        cfg = load_config(preset, config)
    except ValueError as e:
        print(f"quadnav: error: {e}", file=sys.stderr)
        return 2
    run_dir.mkdir(parents=True, exist_ok=True)
    cluster = Cluster(run_dir, preset, actors, eval_flights, eval_workers, namespace,
                      config=config, seed=seed, router=router, follow=follow,
                      precision=precision)
    extra = f" + {config}" if config else ""
    print(f"quadnav up: {'router + ' if router else ''}learner + {actors} actors"
          f"{' + evaluator' if follow else ''}, "
          f"preset {preset!r}{extra} "
          f"({cfg.flights} training flights, seed {seed}), run directory {run_dir}")
    interrupted = False
    # SIGINT and SIGTERM stop the cluster cleanly, even where SIGINT came ignored (a command
    # started in the background, as the roles' own handlers do: `cli.stop_on_signals`)
    previous = {sig: signal.signal(sig, signal.default_int_handler)
                for sig in (signal.SIGINT, signal.SIGTERM)}
    began = time.monotonic()
    try:
        cluster.start()
        where = "the router" if router else "the learner"
        print(f"  Zenoh: {where} on tcp/127.0.0.1:{cluster.port}; logs in {run_dir / 'logs'}")
        code = _watch_training(cluster, cfg.flights)
        if code == 0:
            minutes, seconds = divmod(round(time.monotonic() - began), 60)
            print(f"trained {cfg.flights} flights in {minutes} min {seconds:02d} s")
            code = _wait_final_evaluation(cluster)
    except KeyboardInterrupt:
        interrupted, code = True, 130
        print("\ninterrupted: stopping the cluster (the learner keeps its checkpoint)")
    finally:
        cluster.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if follow:
        _print_table(cluster, interrupted)
    return code


def _watch_training(cluster: Cluster, flights: int) -> int:
    learner = cluster.procs["learner"]
    with tqdm(total=flights, desc="training flights", unit="flight") as bar:
        while learner.poll() is None:
            if (name := cluster.failed()) is not None:
                tqdm.write(f"{name} failed; see {cluster.run_dir / 'logs' / name}.log")
                return 1
            stats = cluster.stats()
            if stats:
                bar.n = min(stats["flights"], flights)
                bar.set_postfix_str(_progress(stats, cluster))
                bar.refresh()
            time.sleep(1.0)
        bar.n = min((cluster.stats() or {}).get("flights", bar.n), flights)
        bar.refresh()
    if learner.returncode != 0:
        print(f"learner exited with {learner.returncode}; see {cluster.run_dir}/logs")
        return 1
    return 0


def _progress(stats: dict[str, Any], cluster: Cluster) -> str:
    """The bar's figures: rates, updates, the network's recent training collisions (ε
    included), the planner's on its demonstrations if it flies any and, when an evaluator
    follows, the latest checkpoint's test collisions; while the pre-training's updates are made
    (`demo_updates`), that the actors wait for them."""
    text = f"{stats['env_steps_per_s']:.0f} env steps/s, {stats['updates']} updates"
    if left := stats.get("pretraining_left"):
        text += f" (pre-training: {left} more while the actors wait)"
    if (recent := stats.get("recent_collision_rate")) is not None:
        text += f", training collisions {recent:.0%}"
    if (planner := stats.get("recent_planner_collision_rate")) is not None:
        text += f" (planner {planner:.0%})"
    if cluster.follow:
        evaluations = cluster.evaluations()
        text += ", test collisions " + (f"{evaluations[-1].collision_rate:.0%}"
                                        if evaluations else "-")
    return text


def _wait_final_evaluation(cluster: Cluster) -> int:
    """The learner announced the end: the actors stop by themselves, the evaluator once it
    has evaluated the final checkpoint. Each must end with exit code 0."""
    final = ckpt.list_checkpoints(cluster.run_dir)[-1]
    if cluster.follow:
        print(f"training done; evaluating the final checkpoint {final.name} ...")
    deadline = time.monotonic() + FINAL_EVAL_TIMEOUT_S
    while any(cluster.procs[n].poll() is None for n in cluster.roles):
        if time.monotonic() > deadline:
            running = [n for n in cluster.roles if cluster.procs[n].poll() is None]
            print(f"{', '.join(running)} still running {FINAL_EVAL_TIMEOUT_S:.0f} s after the "
                  "end of training; stopping")
            return 1
        time.sleep(0.5)
    if (name := cluster.failed()) is not None:
        print(f"{name} exited with {cluster.procs[name].returncode}; see "
              f"{cluster.run_dir / 'logs' / name}.log")
        return 1
    if not cluster.follow:
        return 0
    # the final save may rewrite a milestone's file: check *its* weights version
    version = ckpt.load_checkpoint(final)["weights_version"]
    if not is_evaluated(cluster.eval_dir, final, weights_version=version):
        print(f"the evaluator ended without evaluating {final.name}; see "
              f"{cluster.run_dir / 'logs'}/evaluator.log")
        return 1
    return 0


def _print_table(cluster: Cluster, interrupted: bool) -> None:
    evaluations = cluster.evaluations()
    if not evaluations:
        print("no evaluation finished" + (" before the interruption" if interrupted else ""))
        return
    print()
    print(format_table(evaluations))
    print(f"\nreport: {cluster.eval_dir / 'report.md'} (and {REPORT_JSON}, "
          f"fig3_collision.png, fig4_reward_per_step.png)")
