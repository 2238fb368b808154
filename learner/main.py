"""`learner`: the learner process (docs/design.md §3.5, §5).

    learner --run-dir runs/exp1 --listen tcp/0.0.0.0:7447 [--preset paper] [--resume]

Trains until the preset's flights are done or SIGINT/SIGTERM, then writes a final checkpoint.
"""

from __future__ import annotations

import argparse
import json
import logging

import torch

from common import cli
from common.contracts import run_role
from common.protocol.checkpoint import CheckpointError
from common.runtime import DirectoryInUse
from learner.service import Learner


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="learner", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run-dir", required=True, metavar="DIR",
                        help="where checkpoints and learner_stats.json go")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the run directory's latest checkpoint")
    parser.add_argument("--seed", type=int, default=0, help="network initialisation seed")
    parser.add_argument("--keep-replay", action=argparse.BooleanOptionalAction, default=True,
                        help="save the replay buffer with every checkpoint (about 8 KB per "
                             "transition, the newest only) and restore it on --resume "
                             "(default: on)")
    parser.add_argument("--torch-threads", type=cli.positive_int, default=1,
                        help="intra-op threads for training (default 1: actors need the rest)")
    cli.add_common_args(parser)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    cli.setup_logging(args.log_level, "learner")

    def body() -> int:
        cfg = cli.train_config(args)
        torch.set_num_threads(args.torch_threads)
        stop = cli.stop_on_signals()
        with cli.open_transport(args) as transport:
            try:
                learner = Learner(cfg, transport, args.run_dir, namespace=args.namespace,
                                  resume=args.resume, seed=args.seed,
                                  keep_replay=args.keep_replay)
            except (CheckpointError, DirectoryInUse) as e:
                raise cli.UserError(str(e)) from None
            learner.health_timeout = args.health_timeout
            with cli.serve_metrics(args, learner):
                run_role(learner, stop)
            stats = learner.stats()
        logging.getLogger("quadnav").info("learner done: %s", json.dumps(
            {k: stats[k] for k in ("flights", "env_steps", "updates", "weights_version",
                                   "transitions_received", "transitions_lost")}))
        return 0

    cli.run_main("learner", body)


if __name__ == "__main__":
    main()
