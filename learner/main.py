"""`learner`: the learner process (docs/design.md §3.5, §5).

    learner --run-dir runs/exp1 --listen tcp/0.0.0.0:7447 [--preset paper] [--resume]

Trains until the preset's flights are done or SIGINT/SIGTERM, then writes a final checkpoint.
"""

from __future__ import annotations

import argparse
import json
import logging
import os

import torch

from common import cli
from common.contracts import run_role
from common.devices import DEVICES, PRECISIONS, resolve_device
from common.protocol.checkpoint import CheckpointError
from common.runtime import DirectoryInUse
from learner.service import Learner


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = cli.Parser(prog="learner", description=__doc__)
    parser.add_argument("--run-dir", required=True, metavar="DIR",
                        help="where checkpoints and learner_stats.json go")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the run directory's latest checkpoint")
    parser.add_argument("--seed", type=int, default=0, help="network initialisation seed")
    parser.add_argument("--keep-replay", action=argparse.BooleanOptionalAction, default=True,
                        help="save the replay buffer with every checkpoint (about 8 KB per "
                             "transition, the newest only) and restore it on --resume "
                             "(default: on)")
    parser.add_argument("--pipeline", action=argparse.BooleanOptionalAction, default=None,
                        help="a helper thread draws the next batch during an update and, on "
                             "a CPU, computes the Q-values of s' alongside it (default: on "
                             "with CUDA or with 2 or more cores: paced actors leave one idle)")
    parser.add_argument("--torch-threads", type=cli.positive_int, default=None, metavar="N",
                        help="intra-op threads of each training thread (default: the cores "
                             "this process may use, halved on a CPU with the pipeline)")
    parser.add_argument("--device", choices=DEVICES, default="auto",
                        help="where to train (default auto: CUDA when present, else the CPU)")
    parser.add_argument("--precision", choices=PRECISIONS, default="auto",
                        help="fp32, or mixed precision: bf16 (CPU, CUDA), fp16 (CUDA). Default "
                             "auto: mixed on CUDA; on a CPU bf16 where a probe at start finds "
                             "it faster")
    cli.add_common_args(parser)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    cli.setup_logging(args.log_level, "learner")

    def body() -> int:
        cfg = cli.train_config(args)
        cli.check_network_args(args)
        try:
            device = resolve_device(args.device)
        except ValueError as e:
            raise cli.UserError(str(e)) from None
        cores = len(os.sched_getaffinity(0))
        pipeline = args.pipeline if args.pipeline is not None else (
            device.type == "cuda" or cores >= 2)
        torch.set_num_threads(args.torch_threads or (
            max(1, cores // 2) if pipeline and device.type == "cpu" else cores))
        # Denormal floats (gradients and Adam moments decaying towards zero) slow the CPU's
        # arithmetic: without this, an update in a 2-actor cluster went from 29 to 45 ms
        # within a minute of training (Intel Xeon); flushed to zero, as TensorFlow does.
        torch.set_flush_denormal(True)
        stop = cli.stop_on_signals()
        with cli.open_transport(args) as transport:
            try:
                learner = Learner(cfg, transport, args.run_dir, namespace=args.namespace,
                                  resume=args.resume, seed=args.seed,
                                  keep_replay=args.keep_replay, device=str(device),
                                  precision=args.precision, pipeline=pipeline)
            except (CheckpointError, DirectoryInUse, ValueError) as e:  # ValueError: precision
                raise cli.UserError(str(e)) from None
            learner.health_timeout = args.health_timeout
            with cli.serve_metrics(args, learner):
                run_role(learner, stop)
            stats = learner.stats()
        logging.getLogger("quadnav").info("learner done: %s", json.dumps(
            {"flights_asked": cfg.flights, "flights_ended": stats["flights"]}
            | {k: stats[k] for k in ("env_steps", "updates", "weights_version",
                                     "transitions_received", "transitions_lost")}))
        return 0

    cli.run_main("learner", body)


if __name__ == "__main__":
    main()
