"""`quadnav`: the user's front door.

    quadnav up [--actors N] [--preset NAME] [--config FILE] [--seed N] [--run-dir DIR] [--router]
    quadnav serve --ckpt FILE [--onnx] [--listen ENDPOINT]
    quadnav router [--listen ENDPOINT]
    quadnav sweep --seeds N --out DIR [--preset NAME] [--config FILE] [--split S ...]

`up` starts the local cluster (learner, N actors, evaluator) on this machine and ends with the
evaluation table (`deploy/cluster.py`); `serve` answers policy requests over Zenoh for flight
stacks of your own (`deploy/policy_service.py`, docs/policy.md); `router` is a Zenoh router
that fans the learner's weights out to many actors (`deploy/router.py`); `sweep` trains one
configuration from several seeds and reports each figure over them with its interval
(`deploy/sweep.py`).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from common.cli import Parser, add_network_args, positive_int
from common.config import preset_names
from common.protocol import routes
from deploy import cluster, router, sweep

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
"""Where `quadnav serve` listens when no endpoint is given."""


def build_parser() -> Parser:
    """`quadnav`'s command line: its subcommands and their options."""
    parser = Parser(prog="quadnav", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    u = sub.add_parser("up", help="run the local cluster: learner, actors, evaluator")
    u.add_argument("--actors", type=positive_int, default=2, help="actor processes (default 2)")
    u.add_argument("--preset", default="quickstart", choices=preset_names(),
                   help="training preset (default quickstart: 200 flights, minutes)")
    u.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="TOML file overriding fields of the preset (see common/config.py)")
    u.add_argument("--seed", type=int, default=0,
                   help="seed of the network initialisation and the actors' draws (default 0)")
    u.add_argument("--run-dir", type=Path, default=None,
                   help="where checkpoints, logs and the report go (default runs/<time>)")
    u.add_argument("--eval-flights", type=positive_int, default=100,
                   help="test flights per checkpoint (default 100; the paper: 1000)")
    u.add_argument("--eval-workers", type=positive_int, default=1,
                   help="evaluator worker processes (default 1: the actors need the cores)")
    u.add_argument("--namespace", default=None,
                   help="Zenoh key prefix (default: unique per run)")
    cluster.add_precision_arg(u)
    u.add_argument("--router", action="store_true",
                   help="start a Zenoh router and make every process its client (a weights "
                        "version leaves the learner once, whatever the number of actors), "
                        "instead of actors connecting to the learner as peers")
    s = sub.add_parser("serve", help="answer policy requests over Zenoh (docs/policy.md)",
                       description="Serve a trained policy over Zenoh: queryables ns/policy "
                                   "(requests in, actions out) and ns/policy/info (its card). "
                                   f"Listens on {DEFAULT_LISTEN} unless told otherwise.")
    s.add_argument("--ckpt", type=Path, required=True, metavar="FILE",
                   help="a checkpoint or policy file to serve")
    s.add_argument("--onnx", action="store_true",
                   help="run the network with ONNX Runtime (the onnx extra)")
    add_network_args(s)
    r = sub.add_parser("router", help="a Zenoh router fanning weights out to many actors",
                       description=router.__doc__)
    router.add_router_args(r)
    w = sub.add_parser("sweep", help="train from several seeds; figures over seeds, intervals",
                       description=sweep.__doc__)
    sweep.add_sweep_args(w)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "sweep":
        return sweep.main(args)
    if args.command == "router":
        router.main(args)
    if args.command == "serve":
        from deploy.policy_service import main as serve

        if not (args.listen or args.connect or args.zenoh_config):
            args.listen = [DEFAULT_LISTEN]

        serve(args)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = args.run_dir or Path("runs") / stamp
    namespace = args.namespace or f"quadnav-{stamp}"
    try:
        routes.check_namespace(namespace)
    except ValueError as e:
        parser.error(str(e))
    return cluster.up(run_dir, args.preset, args.actors, args.eval_flights, args.eval_workers,
                      namespace, config=args.config, seed=args.seed, router=args.router,
                      precision=args.precision)


if __name__ == "__main__":
    sys.exit(main())
