"""Process plumbing: the run directory's lock, endpoint checks, the warning while no peer
answers, ranks from the learner's list of actors, a main whose output is read only in part."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from actors.actor import rank_of
from common import cli
from common.runtime import DirectoryInUse, DirectoryLock, python_module
from common.schedule import actor_epsilon
from common.transport import check_endpoint


def test_a_directory_lock_is_exclusive_names_its_holder_and_is_released(tmp_path):
    first = DirectoryLock(tmp_path, "a learner")
    with pytest.raises(DirectoryInUse, match=f"in use by a learner \\(pid {os.getpid()} on"):
        DirectoryLock(tmp_path, "another learner")
    first.close()
    DirectoryLock(tmp_path, "another learner").close()  # free again


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tls/learner:7447", "tcp/[::1]:0",
                                      "udp/10.0.0.1:7447#iface=eth0", "unixsock-stream//tmp/s"])
def test_well_formed_endpoints_pass(endpoint):
    assert check_endpoint(endpoint) == endpoint


@pytest.mark.parametrize("endpoint", ["tcp/nohost:abc", "tcp/host", "learner:7447", "tcp/:7447",
                                      "tcp/h:70000", "", "tcp/h:-1", None])
def test_malformed_endpoints_say_what_is_wrong(endpoint):
    with pytest.raises(ValueError, match="bad Zenoh endpoint"):
        check_endpoint(endpoint)


class _Links:
    """A session whose peers are `seen` in turn (one list per look), then closed (its last
    look finds a peer, so that it adds no warning)."""

    def __init__(self, seen: list[list[str]]) -> None:
        self.closed_event, self._seen = threading.Event(), iter(seen)

    def links(self) -> list[str]:
        now = next(self._seen, None)
        if now is None:
            self.closed_event.set()
            return ["peer"]
        return now


def test_the_warning_says_never_reached_then_gone_once_a_peer_had_answered(monkeypatch, caplog):
    monkeypatch.setattr(cli, "UNREACHABLE_WARNING_S", (0.001, 0.001))
    with caplog.at_level("WARNING", logger="quadnav"):
        cli._warn_while_unreachable(_Links([[], ["peer"], []]), ["tcp/10.0.0.9:7447"])
    said = [r.getMessage() for r in caplog.records]
    assert len(said) == 2, said
    assert said[0].startswith("no Zenoh peer reached at tcp/10.0.0.9:7447 yet")
    assert said[1].startswith("every Zenoh peer is gone (connected at tcp/10.0.0.9:7447)")


def test_ranks_are_the_ids_order_with_the_actor_itself_counted():
    assert rank_of(7, (7, 12)) == (0, 2) and rank_of(12, (7, 12)) == (1, 2)
    assert rank_of(12, ()) == (0, 1)  # not yet seen by the learner: alone
    assert rank_of(5, (7, 12)) == (0, 3)  # just joined, not yet in the list
    eps = 0.4
    assert actor_epsilon(eps, *rank_of(7, (7, 12)), per_actor=True) == eps
    assert actor_epsilon(eps, *rank_of(12, (7, 12)), per_actor=True) == pytest.approx(eps ** 8)


def test_a_main_whose_reader_goes_away_exits_1_without_a_traceback():
    """`evaluator.compare ... | head`: the rest of the table goes nowhere, quietly."""
    body = "lambda: print('a line of the table\\n' * 100_000) or 0"
    child = subprocess.Popen(
        [sys.executable, "-c", f"from common.cli import run_main; run_main('x', {body})"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert child.stdout.readline() == b"a line of the table\n"
        child.stdout.close()  # more than a pipe holds is still to come
        assert child.wait(timeout=60) == 1
        assert b"Traceback" not in child.stderr.read()
    finally:
        child.kill()
        child.wait()


def test_a_role_started_from_another_checkout_runs_this_quadnav(tmp_path):
    """A `quadnav up` or `sweep` started inside another clone: its roles must not import
    that clone's `evaluator/` (Python's `-m` puts the working directory first otherwise)."""
    shadow = tmp_path / "evaluator"
    shadow.mkdir()
    (shadow / "__init__.py").write_text("")
    (shadow / "main.py").write_text("print('the other checkout')\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}

    def run(command: list[str]) -> subprocess.CompletedProcess:
        return subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True,
                              timeout=120)

    assert run([sys.executable, "-m", "evaluator.main", "--help"]).stdout.strip() == \
        "the other checkout"  # what this guards against
    ours = run(python_module("evaluator.main", "--help"))
    assert ours.returncode == 0, ours.stderr
    assert "--ckpt" in ours.stdout and "the other checkout" not in ours.stdout
