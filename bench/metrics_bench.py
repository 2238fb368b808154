"""What `--metrics-port` costs: the CPU time of a learner serving `/metrics`.

The metrics are made when scraped, from counters the learner keeps anyway; the hot paths
(ingest, training, acting) do no metrics work at all. So their whole cost is the scrapes.
Figure: the share of one core that serving one scrape per second takes (Prometheus scrapes
every 15 s by default), for a learner with 32 actors: the CPU time of this process (server
and client both, an upper bound) over many HTTP scrapes, per scrape, over one second.
Reference: 1 % of one core, the most the metrics may take of the throughput.
"""

from __future__ import annotations

import tempfile
import time
import urllib.request

from common.config import load_config
from common.metrics import MetricsServer
from common.transport.memory import InMemoryBus, InMemoryTransport
from learner.ledger import ActorTrack
from learner.service import Learner


def run(quick: bool = False) -> dict[str, float | str]:
    scrapes = 200 if quick else 1000
    with tempfile.TemporaryDirectory() as tmp, InMemoryTransport(InMemoryBus()) as transport:
        learner = Learner(load_config("paper"), transport, tmp)
        try:
            for actor in range(32):
                learner.ledger.actors[actor] = ActorTrack(flying_version=0, received=1000)
                learner.ledger.join(actor)
            for reason in ("garbage", "schema", "value"):
                learner.ledger.reject(reason)
            with MetricsServer(learner, 0, host="127.0.0.1") as server:
                url = f"http://127.0.0.1:{server.port}/metrics"
                size = len(urllib.request.urlopen(url).read())
                cpu, wall = time.process_time(), time.perf_counter()
                for _ in range(scrapes):
                    urllib.request.urlopen(url).read()
                cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        finally:
            learner.weights.close()
            learner._dir_lock.close()
    per_scrape = cpu / scrapes
    share = per_scrape / 1.0 * 100  # one scrape per second, % of one core
    return {"value": round(share, 3), "unit": "% of one core at 1 scrape/s", "reference": 1.0,
            "ratio": round(share / 1.0, 3), "cpu_ms_per_scrape": round(per_scrape * 1e3, 2),
            "wall_ms_per_scrape": round(wall / scrapes * 1e3, 2), "page_bytes": size,
            "actors": 32}
