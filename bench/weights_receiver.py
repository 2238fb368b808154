"""A receiver process for the weights-latency benchmark.

    python -m bench.weights_receiver --mode actor|bare --id N --connect EP --namespace NS \
        [--no-shared-memory]

`actor`: a real `actors.actor.Actor` (its weights subscription, validation, load into the
standby network and swap), acknowledging each version on `NS/bench/ack/N` once it runs.
`bare`: a plain Zenoh subscriber on `NS/bench/bare` that takes the payload's bytes and
acknowledges. Both announce themselves with the liveliness token `NS/alive/actor/N` once
subscribed, and run until SIGTERM.
"""

from __future__ import annotations

import argparse

from actors.actor import Actor
from bench.weights_bench import zenoh_config
from common import cli
from common.config import load_config
from common.protocol import routes
from common.runtime import reuse_large_buffers
from common.transport.zenoh_transport import ZenohTransport


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--mode", choices=("actor", "bare"), required=True)
    p.add_argument("--id", type=int, required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--namespace", required=True)
    p.add_argument("--no-shared-memory", action="store_true")
    args = p.parse_args()
    reuse_large_buffers()  # as an actor process does (common.cli.run_main)
    stop = cli.stop_on_signals()
    ack_key = f"{args.namespace}/bench/ack/{args.id}"
    config = zenoh_config(not args.no_shared_memory, connect=[args.connect])
    with ZenohTransport.open(config) as t:
        if args.mode == "actor":

            class AckingActor(Actor):
                def _on_swapped(self, version: int) -> None:
                    t.publish(ack_key, str(version).encode())

            actor = AckingActor(load_config("paper"), t, args.id, namespace=args.namespace)
            actor.start()
        else:
            def on_bare(key: str, payload: bytes) -> None:
                t.publish(ack_key, payload[:16].split(b":")[0])  # the version prefix

            t.subscribe(f"{args.namespace}/bench/bare", on_bare)
            t.declare_token(routes.ALIVE_ACTOR.key(args.namespace, args.id))
        stop.wait()
        if args.mode == "actor":
            actor.close()


if __name__ == "__main__":
    main()
