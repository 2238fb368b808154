"""`evaluator`: the paper's test-flight protocol on checkpoints or baselines (docs/design.md §4).

    evaluator --ckpt RUN_DIR/checkpoints/flights-000100.pt   # one checkpoint
    evaluator --ckpt RUN_DIR                                 # all of RUN_DIR's checkpoints
    evaluator --ckpt RUN_DIR/checkpoints/flights-000300.pt --ensemble 4  # it and the 3 before
    evaluator --baseline navigator                           # or: untrained
    evaluator --follow --run-dir RUN_DIR --connect tcp/LEARNER:7447
    evaluator --policy-service tcp/127.0.0.1:7447            # actions from quadnav serve

Each checkpoint flies --flights test flights (paper §IV-A: 1000) on places never used in
training, greedy (ε = 0), with the camera, step limit and navigator climb it was trained with.
With --ensemble K, each checkpoint flies together with the K-1 networks saved before it in its
run (checkpoints, and the policy snapshots of `policy_every`), as one network: the argmax of
the mean of their Q-values; --pessimism K flies several networks (an ensemble, or a run's
`networks`) by the mean less K standard deviations of their Q-values instead, so that each
action is one they agree on (K < 0: one that some of them value highly). Writes report.json
(with why flights failed: what collisions hit, where timeouts ended), report.md,
fig3_collision.png and fig4_reward_per_step.png to --out (default RUN_DIR/eval, RUN_DIR/eval-
ensembleK for an ensemble, RUN_DIR/eval-pessimismK with --pessimism; ./eval for a checkpoint
outside a run directory; ./eval/baseline-NAME for a baseline; ./eval/policy-service for a
service) and prints a table. A missing, corrupt or mismatched checkpoint exits 2 with one line.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
import threading
from pathlib import Path

from common import cli
from common.contracts import run_role
from common.devices import DEVICES, resolve_device
from common.protocol.checkpoint import (
    CheckpointError,
    checkpoint_dir,
    ensemble_members,
    list_checkpoints,
    list_networks,
    load_policy,
    run_dir_of,
)
from common.sim.scene import SPLITS, load_scene
from common.spec import CAMERA_MODES, MAX_STEPS, check_sensor
from evaluator import report
from evaluator.evaluate import EvalOptions, evaluate
from evaluator.metrics import Evaluation
from evaluator.policy import BASELINES, Policy, baseline, from_policy, from_service
from evaluator.protocol import EvaluationInterrupted

log = logging.getLogger("quadnav.evaluator")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = cli.Parser(prog="evaluator", description=__doc__)
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--ckpt", type=Path, metavar="PATH",
                      help="a checkpoint file, or a run directory (all its checkpoints)")
    what.add_argument("--baseline", choices=BASELINES,
                      help="evaluate a baseline: the navigator alone, or an untrained network")
    what.add_argument("--follow", action="store_true",
                      help="evaluate each checkpoint of --run-dir as the learner writes it")
    what.add_argument("--policy-service", metavar="ENDPOINT",
                      help="fly with every action from the policy service (quadnav serve) at "
                           "this Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--run-dir", type=Path, metavar="DIR", help="the run to --follow")
    parser.add_argument("--ensemble", type=cli.positive_int, default=1, metavar="K",
                        help="with --ckpt: fly each checkpoint with the K-1 networks saved "
                             "before it in its run (checkpoints and policy snapshots) as one "
                             "network, the mean of their Q-values (a run "
                             "directory: each checkpoint that has K-1 before it; default 1: "
                             "each alone)")
    parser.add_argument("--pessimism", type=cli.nonzero_float, default=0.0, metavar="K",
                        help="fly several networks by the mean of their Q-values less K "
                             "standard deviations of them; K < 0 adds them (default 0: the "
                             "mean)")
    parser.add_argument("--flights", type=cli.positive_int, default=1000,
                        help="test flights per checkpoint (default 1000, paper §IV-A)")
    parser.add_argument("--workers", type=cli.positive_int, default=len(os.sched_getaffinity(0)),
                        help="worker processes (default: one per CPU core)")
    parser.add_argument("--split", choices=SPLITS, default="test",
                        help="places to fly (default test: never flown in training)")
    parser.add_argument("--scene", metavar="FILE", help="fly this scene file instead")
    parser.add_argument("--device", choices=DEVICES, default="cpu",
                        help="where the network computes its actions (default cpu: one "
                             "observation at a time, the simulator is the cost; auto: CUDA "
                             "when present)")
    parser.add_argument("--seed", type=cli.non_negative_int, default=0,
                        help="flight i is seeded from (seed, i) (default 0)")
    parser.add_argument("--epsilon", type=cli.probability, default=0.0,
                        help="ε of the test flights (default 0: greedy; e.g. 0.001)")
    parser.add_argument("--camera", choices=CAMERA_MODES,
                        help="camera mode (default: the checkpoint's training camera)")
    parser.add_argument("--max-steps", type=cli.positive_int,
                        help="step limit (default: the checkpoint's training limit, else "
                             f"{MAX_STEPS})")
    parser.add_argument("--depth-noise", type=float, default=0.0, metavar="SIGMA",
                        help="Gaussian depth noise, standard deviation as a fraction of the "
                             "depth (default 0: clean frames, whatever the training used)")
    parser.add_argument("--dropout", type=float, default=0.0, metavar="P",
                        help="chance a pixel has no return and reads far (default 0)")
    parser.add_argument("--out", type=Path, metavar="DIR", help="where the report goes")
    parser.add_argument("--trace", action="store_true",
                        help="also record every step of every flight (position, heading, "
                             "action, Q-values, clearance) in OUT/traces/CHECKPOINT.jsonl; "
                             "python -m evaluator.trace FILE summarises the collisions")
    parser.add_argument("--poll-interval", type=float, default=5.0, metavar="S",
                        help="--follow: list the run directory every S seconds (default 5)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--nice", type=cli.nice_increment, default=0, metavar="N",
                        help="lower the CPU priority of this process and its workers by N "
                             "(0-19), so that training on the same cores goes first; "
                             "quadnav up uses 10 (default 0)")
    cli.add_common_args(parser)  # --preset/--config are accepted for uniformity, unused
    args = parser.parse_args(argv)
    if args.follow and args.run_dir is None:
        parser.error("--follow needs --run-dir DIR")
    if args.run_dir is not None and not args.follow:
        parser.error("--run-dir goes with --follow (to evaluate a run once: --ckpt DIR)")
    if args.ensemble > 1 and args.ckpt is None:
        parser.error("--ensemble goes with --ckpt")
    if args.pessimism and args.ckpt is None:
        parser.error("--pessimism goes with --ckpt")
    if args.poll_interval <= 0:
        parser.error("--poll-interval must be > 0")
    try:
        check_sensor(args.depth_noise, args.dropout)
    except ValueError as e:
        parser.error(str(e).replace("depth_noise", "--depth-noise").replace("dropout",
                                                                             "--dropout"))
    return args


def default_out(args: argparse.Namespace) -> Path:
    """RUN_DIR/eval for a run's checkpoints, ./eval otherwise, ./eval/baseline-NAME for a
    baseline; another split, ε, sensor noise or scene gets its own folder (a report holds one
    protocol)."""
    suffix = "".join([f"-{args.split}" if args.split != "test" else "",
                      f"-eps{args.epsilon:g}" if args.epsilon > 0 else "",
                      f"-noise{args.depth_noise:g}" if args.depth_noise > 0 else "",
                      f"-dropout{args.dropout:g}" if args.dropout > 0 else "",
                      f"-{Path(args.scene).stem}" if args.scene else "",
                      f"-ensemble{args.ensemble}" if args.ensemble > 1 else "",
                      f"-pessimism{args.pessimism:g}" if args.pessimism else ""])
    if args.baseline:
        return Path("eval") / f"baseline-{args.baseline}{suffix}"
    if args.policy_service:
        return Path("eval") / f"policy-service{suffix}"
    run_dir = args.run_dir if args.follow else _run_dir_of(args.ckpt)
    return (run_dir / f"eval{suffix}") if run_dir else Path(f"eval{suffix}")


def _run_dir_of(path: Path) -> Path | None:
    if path.is_dir():
        return path.parent if path.name in ("checkpoints", "policies") else path
    return run_dir_of(path)


def checkpoint_files(path: Path) -> list[Path]:
    """The checkpoint file `path`, or a run directory's checkpoints in training order."""
    if not path.is_dir():
        return [path]  # a missing file is reported by load_checkpoint, naming it
    found = list_checkpoints(_run_dir_of(path))
    if not found:
        raise cli.UserError(f"no checkpoints in {path} (looked for "
                            f"{checkpoint_dir(_run_dir_of(path))}/flights-*.pt)")
    return found


def ensemble_files(path: Path, k: int) -> list[list[Path]]:
    """The networks each policy of `--ckpt path --ensemble k` is made of: the checkpoint (or
    policy snapshot) `path` and the k-1 saved before it in its run, checkpoints and policy
    snapshots alike (`ensemble_members`); or, for a run directory, every checkpoint that has
    k-1 before it, each with them (k = 1: each checkpoint alone)."""
    if k == 1:
        return [[p] for p in checkpoint_files(path)]
    if not path.is_dir():
        try:
            return [ensemble_members(path, k)]
        except CheckpointError as e:
            raise cli.UserError(str(e)) from None
    run = _run_dir_of(path)
    found = list_networks(run)
    heads = set(list_checkpoints(run))
    last = [i for i, p in enumerate(found) if p in heads and i >= k - 1]
    if not last:
        raise cli.UserError(f"--ensemble {k}: {run} has no checkpoint with {k - 1} before it "
                            f"({len(found)} checkpoints and policy snapshots in all)")
    return [found[i - k + 1:i + 1] for i in last]


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    cli.setup_logging(args.log_level, "evaluator")
    os.nice(args.nice)  # before any worker starts: they inherit it (0: unchanged)

    def body() -> int:
        if args.scene:
            try:
                load_scene(args.scene)  # fail here, in one line, not in every worker
            except ValueError as e:
                raise cli.UserError(str(e)) from None
        try:
            device = str(resolve_device(args.device))
        except ValueError as e:
            raise cli.UserError(str(e)) from None
        options = EvalOptions(flights=args.flights, workers=args.workers, split=args.split,
                              scene=args.scene, seed=args.seed, epsilon=args.epsilon,
                              camera=args.camera, max_steps=args.max_steps,
                              depth_noise=args.depth_noise, dropout=args.dropout,
                              progress=not args.no_progress, device=device,
                              trace=args.trace)
        out = args.out or default_out(args)
        stop = cli.stop_on_signals()
        if args.follow:
            _make_folder(out)
            return _follow(args, options, out, stop)
        if args.baseline:
            if args.baseline == "navigator" and args.epsilon > 0:
                log.warning("the navigator baseline has no network: --epsilon ignored")
            policies = [baseline(args.baseline, args.seed)]
        elif args.policy_service:
            try:
                policies = [from_service(args.policy_service, args.namespace)]
            except (ConnectionError, ValueError) as e:
                raise cli.UserError(str(e)) from None
        else:
            groups = ensemble_files(args.ckpt, args.ensemble)
            try:  # every checkpoint checked (once) before hours of flights are spent
                loaded = {p: load_policy(p) for group in groups for p in group}
                policies = [from_policy([loaded[p] for p in group]) for group in groups]
            except (CheckpointError, ValueError) as e:
                raise cli.UserError(str(e)) from None
            if args.pessimism:
                policies = [_pessimistic(p, args.pessimism) for p in policies]
        _make_folder(out)  # only now: a refused checkpoint leaves nothing behind
        evaluations: list[Evaluation] = []
        for policy in policies:
            try:
                _, evaluations = evaluate(policy, options, out, stop)
            except EvaluationInterrupted:
                print("evaluator: interrupted; the report keeps the finished evaluations",
                      file=sys.stderr)
                return 130
        _print_table(evaluations, out)
        return 0

    cli.run_main("evaluator", body)


def _pessimistic(policy: Policy, k: float) -> Policy:
    """`policy` flying its networks by mean - k std (`--pessimism`), named so."""
    if not policy.ensemble_with:
        raise cli.UserError(f"--pessimism needs several networks: {policy.name} has one "
                            "(a run trained with networks > 1, or --ensemble K)")
    return dataclasses.replace(policy, pessimism=k, name=f"{policy.name}#pessimism={k:g}")


def _follow(args: argparse.Namespace, options: EvalOptions, out: Path,
            stop: threading.Event) -> int:
    from evaluator.follow import Follower

    with cli.open_transport(args) as transport:
        follower = Follower(args.run_dir, out, options, transport, namespace=args.namespace,
                            poll_interval=args.poll_interval)
        with cli.serve_metrics(args, follower):
            run_role(follower, stop)
    evaluations = report.load_evaluations(out)
    if evaluations:
        _print_table(evaluations, out)
    return 0


def _make_folder(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise cli.UserError(f"cannot create the report folder {out}: {e.strerror}") from None


def _print_table(evaluations: list[Evaluation], out: Path) -> None:
    print(report.format_table(evaluations))
    print(f"\nreport: {out / report.REPORT_JSON} (and report.md, {report.FIG3}, {report.FIG4})")


if __name__ == "__main__":
    main()
