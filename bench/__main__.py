"""Run every benchmark: `python -m bench [--quick] [NAME ...]`."""

from __future__ import annotations

import json
import sys

from bench import (
    actor_bench,
    checkpoint_bench,
    cluster_bench,
    env_bench,
    eval_bench,
    ingest_bench,
    metrics_bench,
    policy_bench,
    scale_bench,
    soak,
    train_speed_bench,
    update_bench,
    weights_bench,
    wire_bench,
)
from common.cli import Parser
from common.runtime import reuse_large_buffers

BENCHMARKS = {
    "env_step": env_bench.run,
    "actor_step": actor_bench.run,
    "wire_bytes": wire_bench.run,
    "learner_update": update_bench.run,
    "ingest": ingest_bench.run,
    "weights_latency": weights_bench.run,
    "checkpoint": checkpoint_bench.run,
    "metrics": metrics_bench.run,
    "evaluator_workers": eval_bench.run,
    "policy_latency": policy_bench.run,
    "cluster": cluster_bench.run,
    "train_speed": train_speed_bench.run,
    "scale": scale_bench.run,
    "soak": soak.run,
}


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m bench", description=__doc__)
    parser.add_argument("names", nargs="*", choices=[[], *BENCHMARKS], metavar="NAME",
                        help=f"benchmarks to run (default: all of {', '.join(BENCHMARKS)})")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = parser.parse_args(argv)
    reuse_large_buffers()  # as every quadnav process does (common.cli.run_main)
    for name in args.names or list(BENCHMARKS):
        result = BENCHMARKS[name](quick=args.quick)
        print(json.dumps({"name": name, **result}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
