"""Weights out: versioned messages published from their own thread (docs/design.md §3.5).

Versions number the publications of one run: the first is 1, each publication adds one, and
`learner --resume` continues from the checkpoint's count (so a resumed run's versions keep
increasing). A BLOCK publish can wait up to Zenoh's 5 s congestion limit when an actor is cut
off; here that never stalls training: versions made meanwhile coalesce to the newest. The
newest is also what the `weights/latest` queryable answers, for actors that join late.
"""

from __future__ import annotations

import collections
import logging
import threading
import time

import numpy as np

from common.contracts import Transport
from common.protocol import routes, wire

log = logging.getLogger("quadnav.learner")

REPUBLISH_S = 0.5
"""With pacing, an idle learner republishes (at most this often) when actors may go on."""
KEEP_TIMES = 4096
"""Versions whose publication time is kept (for the actors' policy lag in seconds)."""


class WeightsPublisher:
    """Publishes the newest weights; a `common.contracts.WeightsSource` for the queryable."""

    def __init__(self, transport: Transport, namespace: str, version: int = 0) -> None:
        self.transport, self.ns = transport, namespace
        self.version = version
        """The last version made (0: none yet)."""
        self._latest: bytes | None = None
        self._pending: bytes | None = None
        self._allowed, self._made_at = 0, 0.0
        self._times: collections.OrderedDict[int, float] = collections.OrderedDict()
        self._closed = False
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._loop, name="weights", daemon=True)
        self._thread.start()

    def publish(self, tensors: dict[str, np.ndarray], *, env_steps: int, epsilon: float,
                env_steps_allowed: int, actors: tuple[int, ...] = ()) -> int:
        """Make the next version of these tensors and hand it to the publishing thread."""
        payload = wire.encode(wire.Weights(
            version=self.version + 1, tensors=tensors, env_steps=env_steps, epsilon=epsilon,
            env_steps_allowed=env_steps_allowed, actors=actors))
        self._allowed, self._made_at = env_steps_allowed, time.monotonic()
        with self._cond:
            self.version += 1
            self._times[self.version] = self._made_at
            if len(self._times) > KEEP_TIMES:
                self._times.popitem(last=False)
            self._latest = self._pending = payload
            self._cond.notify()
        return self.version

    def lag(self, version: int) -> tuple[int, float]:
        """How far behind an actor flying `version` is: in versions, and in seconds since
        the first newer version was made (0, 0.0 when it flies the newest)."""
        with self._cond:
            newest = self.version
            behind = newest - version if version >= 0 else newest
            if behind <= 0:
                return 0, 0.0
            superseded = self._times.get(max(version, 0) + 1)
            if superseded is None:  # older than the times kept: as old as the oldest kept
                superseded = next(iter(self._times.values()), time.monotonic())
            return behind, time.monotonic() - superseded

    def should_release(self, env_steps_allowed: int) -> bool:
        """Whether paced actors, waiting on the last version's limit, may now go further
        (learning has not started, or training caught up) and it is time to tell them."""
        return (env_steps_allowed > self._allowed
                and time.monotonic() - self._made_at >= REPUBLISH_S)

    def latest(self) -> bytes | None:
        """The newest weights message (None before the first)."""
        return self._latest

    def _loop(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._closed)
                if self._closed:
                    return
                payload, self._pending = self._pending, None
            try:
                self.transport.publish(routes.WEIGHTS.key(self.ns), payload,
                                       block=routes.WEIGHTS.block)
            except Exception as e:  # never let the transport kill the publisher thread
                log.warning("weights publish failed: %s", e)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout=10)
