"""A synthetic actor for the ingest benchmark: real messages, no rendering, as fast as it can.

    python -m bench.synthetic_actor --id N --connect ENDPOINT --namespace NS --seconds S

Publishes `TransitionBatch`es of 25-step episodes (a batch of 16 with the reset frame, then 9
ending in a collision) with BLOCK congestion control and correct sequence numbers, then
prints `{"actor": N, "transitions_sent": ...}`.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from common.protocol import routes, wire
from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config

FRAMES = np.random.default_rng(0).integers(0, 256, (16, 80, 80), dtype=np.uint8)


def encode(actor: int, seq: int, episode: int, n: int, first: bool) -> bytes:
    terminated = np.zeros(n, bool)
    terminated[-1] = not first
    return wire.encode(wire.TransitionBatch(
        actor=actor, seq=seq, episode=episode, first_frame=FRAMES[-1] if first else None,
        frames=FRAMES[:n], actions=np.zeros(n, np.uint8), rewards=np.full(n, 0.5, np.float32),
        terminated=terminated, truncated=np.zeros(n, bool)))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--id", type=int, required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--namespace", required=True)
    p.add_argument("--seconds", type=float, required=True)
    args = p.parse_args()
    key = routes.TRANSITIONS.key(args.namespace, args.id)
    sent, episode = 0, 0
    with ZenohTransport.open(make_zenoh_config(connect=[args.connect])) as t:
        probe = t.session.declare_publisher(key)  # wait until the learner's subscriber is known
        deadline = time.monotonic() + 30
        while not probe.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        probe.undeclare()
        end = time.monotonic() + args.seconds
        while time.monotonic() < end:
            for n, first in ((16, True), (9, False)):
                t.publish(key, encode(args.id, sent, episode, n, first), block=True)
                sent += n
            episode += 1
        # the same drain as actors.actor.Actor.drain: a session closed right after a put
        # drops what is still queued; the query's answer comes behind the transitions
        t.query(routes.WEIGHTS_LATEST.key(args.namespace), timeout=5.0)
    print(json.dumps({"actor": args.id, "transitions_sent": sent}), flush=True)


if __name__ == "__main__":
    main()
