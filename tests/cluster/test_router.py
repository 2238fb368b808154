"""`quadnav router`: the command behaves, and through it a weights version leaves the learner
once whatever the number of actors (where direct peers get one copy each)."""

from __future__ import annotations

import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest
from support.procs import signal_another_thread
from support.waits import wait_for

from bench import scale_bench
from common.runtime import free_port
from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config

pytestmark = pytest.mark.slow

QUADNAV = str(Path(sys.executable).parent / "quadnav")


def links(metrics_port: int) -> float | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5) as r:
            text = r.read().decode()
    except OSError:
        return None
    return next((float(line.split()[1]) for line in text.splitlines()
                 if line.startswith("quadnav_router_links ")), None)


def test_router_serves_clients_reports_links_and_stops_on_sigterm(processes):
    endpoint, metrics = f"tcp/127.0.0.1:{free_port()}", free_port()
    router = processes.start("router", "quadnav", "router", "--listen", endpoint,
                             "--metrics-port", str(metrics))
    wait_for(lambda: links(metrics) == 0, 30, "the router's metrics")
    with ZenohTransport.open(make_zenoh_config(connect=[endpoint], mode="client"), timeout=30):
        wait_for(lambda: links(metrics) == 1, 30, "the client's link")
    wait_for(lambda: links(metrics) == 0, 30, "the client's link to go")
    with urllib.request.urlopen(f"http://127.0.0.1:{metrics}/health", timeout=5) as r:
        assert r.status == 200
    assert processes.stop(router) == 0
    assert "router stopping" in processes.output(router, "err")


def test_router_stops_on_a_sigterm_given_to_any_of_its_threads(processes):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = processes.start("router", "quadnav", "router", "--listen", endpoint)
    wait_for(lambda: "listening on" in processes.output(router, "err"), 30, "the router")
    signal_another_thread(router.pid)
    assert router.wait(10) == 0  # would wait for ever in an untimed stop.wait()
    assert "SIGTERM: stopping" in processes.output(router, "err")


@pytest.mark.parametrize("args, message", [
    (["--listen", "tcp/nowhere"], "bad Zenoh endpoint 'tcp/nowhere'"),
    (["--zenoh-config", "/no/such.json5"], "cannot load Zenoh config /no/such.json5"),
    (["--metrics-port", "-1"], "must be >= 0"),
])
def test_router_bad_input_is_one_line_and_exit_2(args, message):
    done = subprocess.run([QUADNAV, "router", *args], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2, done.stderr
    assert message in done.stderr and "Traceback" not in done.stderr


def test_router_port_in_use_is_one_line_and_exit_2(processes):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    first = processes.start("router", "quadnav", "router", "--listen", endpoint)
    wait_for(lambda: "listening on" in processes.output(first, "err"), 30, "the first router")
    done = subprocess.run([QUADNAV, "router", "--listen", endpoint], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.startswith("quadnav router: error: cannot open Zenoh session")
    assert done.stderr.count("\n") == 1


def test_a_weights_version_leaves_a_client_learner_once(processes):
    """4 actors through the router: about one payload per version leaves the learner; as
    direct peers: one per actor (bench/scale_bench.py, measured by the kernel's counters)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    processes.start("router", "quadnav", "router", "--listen", endpoint)
    routed = scale_bench.measure(4, rounds=3, seconds=0.5, endpoint=endpoint, router=True)
    peers = scale_bench.measure(4, rounds=3, seconds=0.5,
                                 endpoint=f"tcp/127.0.0.1:{free_port()}", router=False)
    payload = routed["payload"]
    assert payload <= routed["bytes"] < 1.2 * payload, routed
    assert 4 * payload <= peers["bytes"] < 4.2 * payload, peers
    assert routed["ingest"] > 0 and peers["ingest"] > 0
