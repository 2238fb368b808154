"""Evaluator flights/s with 2 workers vs 1.

Figure: test flights/s of `run_flights` with 2 spawned worker processes, an untrained network,
the default camera (the paper's 256x144 render), worker start-up included. Reference: the
same flights with 1 worker (in-process). The flights are the same (flight i is seeded from
(seed, i)), so the results must be equal, and are checked. `ratio` = figure / reference
(speed-up; target >= 1.7 on 2 cores).
"""

from __future__ import annotations

import time

from evaluator.policy import baseline
from evaluator.protocol import FlightSettings, run_flights


def run(quick: bool = False) -> dict[str, float | str]:
    flights = 40 if quick else 200
    policy, settings = baseline("untrained", seed=0), FlightSettings()
    rates, results = {}, {}
    for workers in (1, 2):
        start = time.perf_counter()
        results[workers] = run_flights(policy, settings, flights, workers, progress=False)
        rates[workers] = flights / (time.perf_counter() - start)
    if results[1] != results[2]:
        raise AssertionError("2 workers flew different flights than 1")
    return {"value": round(rates[2], 2), "unit": "flights/s (2 workers)",
            "reference": round(rates[1], 2), "ratio": round(rates[2] / rates[1], 3)}
