"""What every process's command line shares: config, namespace, Zenoh endpoints, exit codes.

`learner`, `actor` and `evaluator` all take `--preset NAME` / `--config FILE`, `--namespace`,
`--listen ENDPOINT`, `--connect ENDPOINT` (repeatable) and `--zenoh-config FILE` (a Zenoh JSON5
file for anything else: TLS, auth, router). A user's mistake (bad config, unreadable file)
exits 2 with one line on stderr, never a traceback (docs/design.md §5).
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import difflib
import logging
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, NoReturn

from common.config import TrainConfig, load_config, preset_names
from common.protocol import routes
from common.runtime import reuse_large_buffers

if TYPE_CHECKING:  # zenoh is imported only by the processes that open a session
    from common.metrics import Observable
    from common.transport.zenoh_transport import ZenohTransport


class UserError(Exception):
    """A mistake in what the user gave us: reported in one line, exit code 2."""


class Stopped(Exception):
    """SIGINT/SIGTERM arrived before the process got going (a client waiting for its router):
    reported in one line, exit code 0 (stopped as asked)."""


class Parser(argparse.ArgumentParser):
    """Every command's parser: its help keeps the docstring's layout, and it takes an option
    only as spelled in full. argparse's default would take `quadnav up --actor 3` as
    `--actors 3`, and an option added later that begins alike would change what an old
    command line means. An option it does not know is refused by the subcommand it was given
    to, with that subcommand's usage and the option closest to it (`quadnav up --presett x`:
    "did you mean --preset?"); argparse's own refusal shows the top command's usage."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        kwargs.setdefault("allow_abbrev", False)
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)

    def parse_args(self, args: Sequence[str] | None = None,  # type: ignore[override]
                   namespace: argparse.Namespace | None = None) -> argparse.Namespace:
        parsed, unknown = self.parse_known_args(args, namespace)
        if unknown:
            parser: argparse.ArgumentParser = self
            while (chosen := _chosen_subcommand(parser, parsed)) is not None:
                parser = chosen
            known = [s for action in parser._actions for s in action.option_strings]
            near = [m for word in unknown if word.startswith("-")
                    for m in difflib.get_close_matches(word.split("=", 1)[0], known, n=1)]
            parser.error(f"unrecognized arguments: {' '.join(unknown)}"
                         + (f" (did you mean {', '.join(near)}?)" if near else ""))
        return parsed


def _chosen_subcommand(parser: argparse.ArgumentParser,
                       parsed: argparse.Namespace) -> argparse.ArgumentParser | None:
    """The subcommand's parser that `parsed` names under `parser`, if any."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices.get(getattr(parsed, action.dest, None))
    return None


_stop_event: threading.Event | None = None
"""The event `stop_on_signals` made, so that `open_transport` can give up when it is set."""


def positive_int(text: str) -> int:
    """An argparse type: an int >= 1."""
    return _checked(int(text), 1, None)


def non_negative_int(text: str) -> int:
    """An argparse type: an int >= 0 (seeds, ids)."""
    return _checked(int(text), 0, None)


def nice_increment(text: str) -> int:
    """An argparse type: how much to lower a process's CPU priority (`nice`), 0 to 19."""
    return _checked(int(text), 0, 19)


def positive_float(text: str) -> float:
    """An argparse type: a float > 0."""
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def nonzero_float(text: str) -> float:
    """An argparse type: a finite float other than 0."""
    value = float(text)
    if value == 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number other than 0, got {value}")
    return value


def probability(text: str) -> float:
    """An argparse type: a float in [0, 1]."""
    return _checked(float(text), 0.0, 1.0)


def _checked(value: float, lo: float, hi: float | None) -> float:
    if value < lo or (hi is not None and value > hi):
        raise argparse.ArgumentTypeError(
            f"must be >= {lo}, got {value}" if hi is None else f"must be in [{lo}, {hi}], got "
            f"{value}")
    return value


def add_common_args(parser: argparse.ArgumentParser) -> None:
    """--preset/--config, the network flags and --log-level."""
    g = parser.add_argument_group("configuration")
    g.add_argument("--preset", default="paper", choices=preset_names(),
                   help="training preset (default: paper, the paper's settings)")
    g.add_argument("--config", metavar="FILE",
                   help="TOML file overriding fields of the preset (see common/config.py)")
    add_network_args(parser)


def add_network_args(parser: argparse.ArgumentParser) -> None:
    """--namespace, --listen, --connect, --zenoh-config and --log-level."""
    z = parser.add_argument_group("network (Zenoh)")
    z.add_argument("--namespace", default=routes.DEFAULT_NAMESPACE,
                   help="key prefix; clusters with different namespaces never see each "
                        "other's data (default: quadnav)")
    z.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    z.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/learner-host:7447 "
                        "(repeatable)")
    z.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 config (TLS, auth, router mode, ...); --listen and "
                        "--connect override its endpoints")
    add_operations_args(parser)


def add_operations_args(parser: argparse.ArgumentParser, *, health_timeout: bool = True) -> None:
    """--log-level, --metrics-port and (with `health_timeout`) --health-timeout."""
    parser.add_argument("--log-level", default="INFO",
                        choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    m = parser.add_argument_group("operations")
    m.add_argument("--metrics-port", type=non_negative_int, default=None, metavar="PORT",
                   help="serve Prometheus metrics on http://0.0.0.0:PORT/metrics and a health "
                        "check on /health (default: off)")
    if health_timeout:
        m.add_argument("--health-timeout", type=positive_float, default=60.0, metavar="S",
                       help="/health fails when the work has stalled this long: a learner "
                            "that made no update while actors send, an actor that heard no "
                            "weights (default: 60)")


def train_config(args: argparse.Namespace) -> TrainConfig:
    """The preset overridden by --config; a bad file is a `UserError`."""
    try:
        return load_config(args.preset, args.config)
    except ValueError as e:
        raise UserError(str(e)) from None


def check_network_args(args: argparse.Namespace) -> None:
    """`UserError` for a bad --namespace or a malformed --listen/--connect endpoint (before a
    process does anything slow: `open_transport` checks them too)."""
    from common.transport import check_endpoint

    try:
        routes.check_namespace(args.namespace)
        for endpoint in (*args.listen, *args.connect):
            check_endpoint(endpoint)
    except ValueError as e:
        raise UserError(str(e)) from None


def open_transport(args: argparse.Namespace) -> ZenohTransport:
    """The process's Zenoh session from `--listen`, `--connect`, `--zenoh-config`; a bad
    setting or a port in use is a `UserError`."""
    from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config

    check_network_args(args)
    try:
        config = make_zenoh_config(listen=args.listen, connect=args.connect,
                                   config_file=args.zenoh_config)
    except ValueError as e:
        raise UserError(str(e)) from None
    try:
        transport = ZenohTransport.open(config, stop=_stop_event)
    except ConnectionError as e:  # e.g. the listen address is in use
        if _stop_event is not None and _stop_event.is_set():
            raise Stopped(str(e)) from None
        raise UserError(str(e)) from None
    if args.connect:
        threading.Thread(target=_warn_while_unreachable, args=(transport, args.connect),
                         name="unreachable", daemon=True).start()
    return transport


UNREACHABLE_WARNING_S = (5.0, 30.0)
"""When to say that no `--connect` endpoint answers: after the first, then every second."""


def _warn_while_unreachable(transport: ZenohTransport, endpoints: list[str]) -> None:
    """While the session has no peer, warn (naming the endpoints) that none was reached, or,
    once one had been, that every peer is gone (a learner that finished and left, a network
    cut); the session keeps retrying them."""
    first, period = UNREACHABLE_WARNING_S
    wait, reached = first, False
    while not transport.closed_event.wait(wait):
        wait = period
        try:
            if transport.links():
                reached = True
                continue
        except Exception:  # the session closed meanwhile
            return
        logging.getLogger("quadnav").warning(
            "every Zenoh peer is gone (connected at %s); still trying" if reached else
            ("no Zenoh peer reached at %s yet (is the address right, is the learner up?); "
             "still trying"), ", ".join(endpoints))


def serve_metrics(args: argparse.Namespace,
                  role: Observable) -> contextlib.AbstractContextManager[object]:
    """`--metrics-port`'s server for `role` (a context manager), or nothing without it; a
    port in use is a `UserError`."""
    if args.metrics_port is None:
        return contextlib.nullcontext()
    from common.metrics import MetricsServer

    try:
        return MetricsServer(role, args.metrics_port)
    except ConnectionError as e:
        raise UserError(str(e)) from None


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so a process can finish cleanly (checkpoint...)."""
    global _stop_event
    stop = _stop_event = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        logging.getLogger("quadnav").info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    atexit.register(_ignore_stop_signals)
    return stop


STOP_POLL_S = 0.5
"""How often `wait_until_stopped` wakes to let a stop signal's handler run."""


def wait_until_stopped(stop: threading.Event) -> None:
    """Block until `stop` is set. The kernel may give SIGINT/SIGTERM to any thread of the
    process (Zenoh's, ONNX Runtime's); Python then runs the handler only when the main thread
    next runs bytecode, which an untimed `stop.wait()` never does: the process would ignore
    the signal. Waking every `STOP_POLL_S` lets the handler run."""
    while not stop.wait(STOP_POLL_S):
        pass


def _ignore_stop_signals() -> None:
    """At exit the work is done: a SIGTERM then (a supervisor stopping a process that is
    already ending) must not turn exit code 0 into -15, as it would once Python has put the
    default handlers back during shutdown. An ignored signal stays ignored through it."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)


def setup_logging(level: str, name: str) -> None:
    logging.basicConfig(level=level, stream=sys.stderr,
                        format=f"%(asctime)s {name} %(levelname)s %(message)s")


def run_main(prog: str, body: Callable[[], int]) -> NoReturn:
    """Run a process's main: a `UserError` (or `ValueError` from a config) exits 2; output
    read only in part (`... | head`) exits 1 without a traceback. A body that opened a Zenoh
    session ends the process without finalizing the interpreter (`_exit_past_finalization`),
    so only a process's own main, never a caller that goes on afterwards, may open one."""
    reuse_large_buffers()
    opened_before = _zenoh_sessions_opened()
    try:
        code = body()
        sys.stdout.flush()
    except UserError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        code = 2
    except Stopped as e:
        print(f"{prog}: {e}", file=sys.stderr)
        code = 0
    except BrokenPipeError:  # the reader has gone: what is still buffered goes nowhere
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        code = 1
    if _zenoh_sessions_opened() > opened_before:
        _exit_past_finalization(code)
    sys.exit(code)


def _zenoh_sessions_opened() -> int:
    transport = sys.modules.get("common.transport.zenoh_transport")
    return 0 if transport is None else transport.sessions_opened()


def _exit_past_finalization(code: int) -> NoReturn:
    """End the process as Python's exit does, except for finalizing the interpreter.

    A follower evaluator that had evaluated every checkpoint once died at exit with "FATAL:
    exception not rethrown" (SIGABRT). Our reading, not reproduced: Zenoh's runtime threads
    (native, not Python's) outlive the session, and one that takes the GIL while Python 3.11
    finalizes is ended by `pthread_exit`, whose forced unwind, caught in native frames, makes
    glibc abort the process. Here every step of the exit that has an effect runs, in
    Python's order: the threading module's exit hooks (transports still open are closed,
    thread pools told to end) and the join of the threads that are not daemons, the `atexit`
    hooks (logging's flush, multiprocessing's children), the standard streams' flush; then
    `os._exit` skips the finalization itself (destructors of what is left: every file and
    transport of ours is closed by then).
    """
    threading._shutdown()  # type: ignore[attr-defined]  # what the exit calls first
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):  # a reader that has gone: nothing to flush to
            stream.flush()
    os._exit(code)
