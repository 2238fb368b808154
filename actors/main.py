"""`actor`: one actor process (docs/design.md §3.6, §5).

    actor --connect tcp/LEARNER:7447 [--preset paper] [--id N]

Flies until the learner announces the end of the run, SIGINT/SIGTERM, or `--episodes N`
flights, then prints one JSON line with what it sent. Its rank among the actors (for
per-actor ε) and the cluster's size come from the learner.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

import torch

from common import cli
from common.contracts import run_role
from common.protocol import routes


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = cli.Parser(prog="actor", description=__doc__)
    parser.add_argument("--id", type=cli.non_negative_int, default=None, metavar="N",
                        help="this actor's id, unique in the cluster (default: a random one; "
                             "a secured cluster's actor takes the id its certificate names)")
    parser.add_argument("--seed", type=int, default=0, help="seed of flights and ε-greedy")
    parser.add_argument("--episodes", type=cli.positive_int, default=None,
                        help="stop after this many flights (default: run until stopped)")
    parser.add_argument("--nice", type=cli.nice_increment, default=0, metavar="N",
                        help="lower this actor's CPU priority by N (0-19): where the learner "
                             "shares its cores, paced actors wait for its updates anyway, so "
                             "the updates should go first; quadnav up uses 5 (default 0)")
    cli.add_common_args(parser)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.id is None:
        args.id = routes.new_actor_id()
    cli.setup_logging(args.log_level, f"actor-{args.id}")
    os.nice(args.nice)  # 0: unchanged

    def body() -> int:
        cfg = cli.train_config(args)
        cli.check_network_args(args)
        from actors.actor import Actor  # after the checks: pybullet prints a banner on import

        torch.set_num_threads(1)  # one core per actor; the env is single-threaded too
        stop = cli.stop_on_signals()
        with cli.open_transport(args) as transport:
            actor = Actor(cfg, transport, args.id, namespace=args.namespace, seed=args.seed,
                          max_episodes=args.episodes)
            actor.health_timeout = args.health_timeout
            with cli.serve_metrics(args, actor):
                run_role(actor, stop)
        print(json.dumps({"actor": args.id, **dataclasses.asdict(actor.stats)}), flush=True)
        return 0

    cli.run_main("actor", body)


if __name__ == "__main__":
    main()
