"""How a process that opened a Zenoh session ends (`common.cli.run_main`): with the exit code
its main returned and every effect of Python's exit (threads joined, `atexit` hooks, logs and
streams flushed), but past the interpreter's finalization, where Zenoh's native threads could
abort it (docs/design.md §3.8)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from common.runtime import free_port

CHILD = textwrap.dedent("""
    import atexit, logging, sys, threading, time
    from concurrent.futures import ThreadPoolExecutor
    from common.cli import run_main, setup_logging

    class Finalized:
        def __del__(self):
            print("finalized", flush=True)

    left = Finalized()  # a global: only the interpreter's finalization destroys it
    setup_logging("INFO", "child")

    def body():
        if sys.argv[1] == "zenoh":
            from common.transport.zenoh_transport import ZenohTransport, make_zenoh_config
            with ZenohTransport.open(make_zenoh_config(listen=[sys.argv[2]])) as t:
                t.subscribe("exit-test/**", lambda key, payload: None)
        atexit.register(print, "hook ran")
        late = threading.Thread(target=lambda: (time.sleep(0.5), print("thread done")))
        late.start()  # not a daemon: the exit waits for it
        pool = ThreadPoolExecutor(1)
        pool.submit(print, "pooled").result()  # left idle, not shut down: the exit ends it
        logging.getLogger("quadnav").info("logged")
        print("buffered")  # a pipe's stdout is block-buffered: the exit must flush it
        return 3

    run_main("child", body)
""")


@pytest.mark.parametrize("opens", ["zenoh", "nothing"])
def test_a_main_ends_with_its_code_and_every_exit_effect(opens):
    child = subprocess.run(
        [sys.executable, "-c", CHILD, opens, f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True, text=True, timeout=60)
    assert child.returncode == 3, child.stderr
    out = child.stdout.splitlines()
    assert "thread done" in out and "hook ran" in out and "pooled" in out
    assert out.index("thread done") < out.index("hook ran")  # Python's order: threads first
    assert "buffered" in out and "logged" in child.stderr
    # Past the finalization only where Zenoh ran: the global is never destroyed there.
    assert ("finalized" in out) == (opens == "nothing")
