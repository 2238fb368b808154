"""`--metrics-port`: Prometheus text on `/metrics` and a health check on `/health`.

Every role (`learner`, `actor`, `evaluator`, `quadnav serve`) can serve its figures over HTTP
for Prometheus (prometheus-client's text format) and for health checks (compose, Kubernetes):

- ``GET /metrics``: the role's metrics, all named ``quadnav_*`` (docs/deployment.md lists
  them), made when scraped from the counters the role keeps anyway: nothing is added to the
  hot paths, so a scrape costs what it costs and nothing more (`bench metrics`);
- ``GET /health``: ``200 ok`` while the role is healthy, else ``503`` and the reason, one
  line (the role's `Observable.health`).

The server is off unless a port is given; it listens on every interface (containers), so
firewall it like any other port of the cluster.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterable, Mapping
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Protocol

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric

__all__ = ["PREFIX", "Metric", "Observable", "counter", "gauge", "MetricsServer"]
from prometheus_client.exposition import CONTENT_TYPE_LATEST

log = logging.getLogger("quadnav.metrics")

PREFIX = "quadnav_"


class Observable(Protocol):
    """What a role with `--metrics-port` provides."""

    def metrics(self) -> Iterable[Metric]:
        """The role's metrics now (`counter`, `gauge`)."""

    def health(self) -> str | None:
        """None while healthy, else why not (one line)."""


def counter(name: str, doc: str, value: float | Mapping[tuple[str, ...], float], *,
            labels: tuple[str, ...] = ()) -> Metric:
    """A counter ``quadnav_<name>_total``: one `value`, or a value per label values."""
    family = CounterMetricFamily(PREFIX + name, doc, labels=list(labels) or None)
    _fill(family, value)
    return family


def gauge(name: str, doc: str, value: float | Mapping[tuple[str, ...], float], *,
          labels: tuple[str, ...] = ()) -> Metric:
    """A gauge ``quadnav_<name>``: one `value`, or a value per label values."""
    family = GaugeMetricFamily(PREFIX + name, doc, labels=list(labels) or None)
    _fill(family, value)
    return family


def _fill(family: Any, value: float | Mapping[tuple[str, ...], float]) -> None:
    if isinstance(value, Mapping):
        for label_values, v in value.items():
            family.add_metric(list(label_values), float(v))
    else:
        family.add_metric([], float(value))


class _Collector:
    def __init__(self, role: Observable) -> None:
        self.role = role

    def collect(self) -> Iterable[Metric]:
        return list(self.role.metrics())


class MetricsServer:
    """Serves `role`'s `/metrics` and `/health` on `port` (0: a free one, see `.port`) from
    a daemon thread until `close`."""

    def __init__(self, role: Observable, port: int, host: str = "0.0.0.0") -> None:
        registry = CollectorRegistry(auto_describe=False)
        registry.register(_Collector(role))
        handler = _handler(lambda: generate_latest(registry), role.health)
        try:
            self._server = ThreadingHTTPServer((host, port), handler)
        except OSError as e:
            raise ConnectionError(f"cannot serve metrics on {host}:{port}: {e.strerror}") from None
        self._server.daemon_threads = True
        self.port = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever, name="metrics",
                                        daemon=True)
        self._thread.start()
        log.info("metrics on http://%s:%d/metrics, health on /health", host, self.port)

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)

    def __enter__(self) -> MetricsServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _handler(scrape: Callable[[], bytes],
             health: Callable[[], str | None]) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (the http.server API)
            path = self.path.split("?", 1)[0]
            if path == "/metrics":
                self._send(200, scrape(), CONTENT_TYPE_LATEST)
            elif path == "/health":
                problem = health()
                self._send(200 if problem is None else 503,
                           f"{problem or 'ok'}\n".encode(), "text/plain; charset=utf-8")
            else:
                self._send(404, b"not found: try /metrics or /health\n", "text/plain")

        def _send(self, code: int, body: bytes, content_type: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002
            log.debug("%s " + format, self.address_string(), *args)

    return Handler
