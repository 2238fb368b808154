"""Synthetic actors for the scale benchmark: several Zenoh sessions in one process.

    python -m bench.scale_actors --first-id I --sessions K --connect EP --namespace NS \
        [--peer]

Each of the K sessions (ids I .. I+K-1) is a Zenoh client of the router at EP (a peer of the
learner with `--peer`, shared memory off: as between hosts) and behaves as an actor does on the
wire, without a simulator or a network:

- it decodes and checks every weights message on ``NS/weights`` (`wire.decode_weights`) and
  acknowledges its version on ``NS/bench/ack/<id>``;
- on ``NS/bench/go`` (payload: seconds) it publishes transitions (real `TransitionBatch`es of
  25-step episodes, `bench.synthetic_actor`'s) as fast as BLOCK congestion control lets it for
  that long, then says how many on ``NS/bench/done/<id>``;
- it holds the liveliness token ``NS/alive/actor/<id>`` once subscribed.

It runs until SIGTERM.
"""

from __future__ import annotations

import argparse
import threading
import time

from bench.synthetic_actor import encode
from bench.weights_bench import zenoh_config
from common import cli
from common.protocol import routes, wire
from common.transport.zenoh_transport import ZenohTransport


def fly(t: ZenohTransport, ns: str, actor: int, seconds: float) -> None:
    """Publish transitions for `seconds`, then the count on NS/bench/done/<actor>."""
    key = routes.TRANSITIONS.key(ns, actor)
    batches = [encode(actor, 0, 0, 16, True), encode(actor, 16, 0, 9, False)]
    sent, end = 0, time.monotonic() + seconds
    while time.monotonic() < end:
        for payload, n in zip(batches, (16, 9), strict=True):
            t.publish(key, payload, block=True)
            sent += n
    t.publish(f"{ns}/bench/done/{actor}", str(sent).encode())


def serve(t: ZenohTransport, ns: str, actor: int) -> None:
    def on_weights(_key: str, payload: bytes) -> None:
        version = wire.decode_weights(payload).version
        t.publish(f"{ns}/bench/ack/{actor}", str(version).encode())

    def on_go(_key: str, payload: bytes) -> None:
        threading.Thread(target=fly, args=(t, ns, actor, float(payload)), daemon=True).start()

    t.subscribe(routes.WEIGHTS.key(ns), on_weights)
    t.subscribe(f"{ns}/bench/go", on_go)
    t.declare_token(routes.ALIVE_ACTOR.key(ns, actor))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--first-id", type=int, required=True)
    p.add_argument("--sessions", type=int, required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--namespace", required=True)
    p.add_argument("--peer", action="store_true", help="peers of the learner, no router")
    args = p.parse_args()
    stop = cli.stop_on_signals()
    config = zenoh_config(False, connect=[args.connect],
                          mode="peer" if args.peer else "client")
    sessions = [ZenohTransport.open(config) for _ in range(args.sessions)]
    try:
        for i, t in enumerate(sessions):
            serve(t, args.namespace, args.first_id + i)
        stop.wait()
    finally:
        for t in sessions:
            t.close()


if __name__ == "__main__":
    main()
