"""`quadnav router`: a Zenoh router for many actors (docs/deployment.md, docs/design.md §6).

    quadnav router [--listen tcp/0.0.0.0:7447] [--connect ENDPOINT] [--zenoh-config FILE]

In the default topology every actor is a direct peer of the learner, so each weights version
(3.6 MB) leaves the learner once per actor: 115 MB per version at 32 actors. With a router in
the middle, the learner and the actors are its *clients* (`--zenoh-config
deploy/zenoh/client.json5 --connect tcp/ROUTER:7447`): a version leaves the learner once and the
router sends it on to every actor that subscribes (`python -m bench scale` measures it). Put
the router where the bandwidth is: on the actors' side of a slow link, or on a machine of its
own. It forwards every key (it knows nothing of namespaces), so one router can serve several
clusters; `--connect` joins routers into a mesh across sites.

This is Zenoh's own router (the `zenoh` library in router mode, as `zenohd` runs it, without
its plugins), in a process that only waits: forwarding runs on Zenoh's threads. With
`--metrics-port` it serves its link count and a `/health` that is ok while it runs; with
`--exit-when-idle S` it ends by itself S seconds after its last client left, as the rest of a
compose cluster does when the run is trained (deploy/docker-compose.router.yml).
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections.abc import Iterable
from typing import TYPE_CHECKING, NoReturn

from common import cli
from common.metrics import Metric, gauge

if TYPE_CHECKING:
    from common.transport.zenoh_transport import ZenohTransport

log = logging.getLogger("quadnav.router")

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"
"""Where the router listens when neither --listen nor --zenoh-config says."""
IDLE_POLL_S = 1.0
"""How often `--exit-when-idle` counts the links."""


def add_router_args(parser: argparse.ArgumentParser) -> None:
    """The router's flags: endpoints, a Zenoh config file, metrics, log level."""
    z = parser.add_argument_group("network (Zenoh)")
    z.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_LISTEN})")
    z.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to join (repeatable: a mesh across sites)")
    z.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 config (TLS, auth, access control); its mode is "
                        "ignored (always router), --listen and --connect override its "
                        "endpoints")
    parser.add_argument("--exit-when-idle", type=cli.positive_float, default=None,
                        metavar="S", help="exit (0) once every client has left and none came "
                        "back for S seconds: the end of a compose cluster's run (default: "
                        "route until stopped)")
    cli.add_operations_args(parser, health_timeout=False)


class Router:
    """A Zenoh session in router mode; `common.metrics.Observable`."""

    def __init__(self, transport: ZenohTransport) -> None:
        self.transport = transport

    def links(self) -> int:
        """Zenoh links (clients, peers, routers) connected now."""
        return len(list(self.transport.session.info.links()))

    def metrics(self) -> Iterable[Metric]:
        yield gauge("router_links", "Zenoh links connected to the router", self.links())

    def health(self) -> str | None:
        return None  # forwarding is Zenoh's: while this process runs, the router does

    def run(self, stop: threading.Event, exit_when_idle: float | None = None) -> None:
        """Until `stop`; with `exit_when_idle`, also until every link that came has been
        gone for that many seconds."""
        if exit_when_idle is None:
            cli.wait_until_stopped(stop)
            return
        had_links, idle_since = False, time.monotonic()
        while not stop.wait(IDLE_POLL_S):
            if self.links():
                had_links, idle_since = True, time.monotonic()
            elif had_links and time.monotonic() - idle_since >= exit_when_idle:
                log.info("every client left %.0f s ago: exiting", exit_when_idle)
                return


def main(args: argparse.Namespace) -> NoReturn:
    """`quadnav router`: route until SIGINT/SIGTERM."""
    cli.setup_logging(args.log_level, "router")

    def body() -> int:
        from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config

        if not (args.listen or args.zenoh_config):
            args.listen = [DEFAULT_LISTEN]
        stop = cli.stop_on_signals()
        try:
            config = make_zenoh_config(listen=args.listen, connect=args.connect,
                                       config_file=args.zenoh_config, mode="router")
            transport = ZenohTransport.open(config, stop=stop)
        except (ValueError, ConnectionError) as e:  # a bad endpoint, a port in use
            raise cli.UserError(str(e)) from None
        with transport:
            router = Router(transport)
            log.info("Zenoh router listening on %s%s", ", ".join(args.listen) or
                     args.zenoh_config, f", joined to {', '.join(args.connect)}"
                     if args.connect else "")
            with cli.serve_metrics(args, router):
                router.run(stop, args.exit_when_idle)
            log.info("router stopping (%d links)", router.links())
        return 0

    cli.run_main("quadnav router", body)
