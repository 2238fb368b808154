"""`python -m deploy.secure`: every file of a secured cluster, for any number of actors.

    python -m deploy.secure --actors 4 --out secured --hosts learner,learner.example,10.0.0.1

makes, in OUT (docs/deployment.md, "Secured"):

    ca/                   the cluster's CA: ca.pem, and ca.key, which never leaves this machine
    learner/              ca.pem, cert.pem, key.pem, users.txt, zenoh.json5
    actor-0/ .. actor-N-1/, evaluator/
                          ca.pem, cert.pem, key.pem, zenoh.json5 (with that process's password)
    docker-compose.secured.yml
                          a compose override for this cluster (--compose to put it elsewhere)

Copy each process's directory into INSTALL_DIR on its machine (default /etc/quadnav:
/etc/quadnav/learner/, /etc/quadnav/actor-0/, ...; the configs name their files there) and start
it with `--zenoh-config INSTALL_DIR/NAME/zenoh.json5` (an actor also with `--id N`, the id its
certificate names). The learner is the Zenoh router the others connect to, over TLS only,
with mutual TLS (a certificate of the CA: CN `learner`, `actor-N`, `evaluator`) and a user
name and password from its users.txt; its access control, generated for exactly actors
0..N-1 and the evaluator, lets each process send only its own messages.

Run again on OUT with another --actors to grow or shrink the cluster: the CA, the certificates
and the passwords already made are kept (only the new processes' files are made, and the
learner's certificate and every config are rewritten); the files of actors no longer in the
cluster are deleted, and with them their user names and rules. OUT gets a .gitignore of `*`:
it holds private keys. Needs the `openssl` command.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import re
import secrets
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn

from common.protocol import routes
from deploy.pki import CA_DAYS, LEAF_DAYS, PkiError, issue, issued_by, make_ca
from deploy.zenoh_access import EVALUATOR, LEARNER, actor_name, client_config, json5, learner_config

PROG = "python -m deploy.secure"
DEFAULT_PORT = 7447
DEFAULT_INSTALL_DIR = "/etc/quadnav"
DEFAULT_HOSTS = ("learner",)
"""The learner certificate's names by default: the compose service name."""
COMPOSE_FILE = "docker-compose.secured.yml"
COMPOSE_PORT = 7447
"""The learner's Zenoh port inside the compose network (the base file's)."""
BASE_COMPOSE_DIR = Path(__file__).resolve().parent
"""Where deploy/docker-compose.yml is: compose resolves an override's relative paths from it."""

_HOSTNAME = re.compile(r"(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*")
_ACTOR_DIR = re.compile(r"actor-(0|[1-9][0-9]*)")


class SecureError(Exception):
    """A mistake in what the user asked for, or a step that failed: one line, exit code 2."""


# --- the compose override ------------------------------------------------------------------


def _yaml(value: str) -> str:
    """A YAML scalar: JSON's double-quoted string (valid YAML), `$` escaped from compose's
    interpolation unless it is one of ours (`${QUADNAV_...}`)."""
    return json.dumps(re.sub(r"\$(?!\{QUADNAV_)", "$$", value))


def compose_override(actors: int, namespace: str, mounts: dict[str, tuple[str, str]]) -> str:
    """The compose override for this cluster, to use with the base file:
    `docker-compose -f deploy/docker-compose.yml -f <this file> ...`.

    `mounts[name]` is (host directory, path inside the container) of each process's files.
    The base file's `actor` service (replicas, which cannot hold distinct certificates) is
    put in a profile nobody starts; services actor-0..actor-N-1, one per certificate, take its
    place. Every process gets its directory mounted read-only and runs with its config; the
    namespace is the one the access control was made for. Inside the compose network the
    learner listens on the base file's port, 7447, whatever the configs' (`--port`) say."""
    ns = routes.check_namespace(namespace)
    connect = f"tls/learner:{COMPOSE_PORT}"
    run = "/runs/${QUADNAV_RUN:-exp1}"
    preset = ["--preset", "${QUADNAV_PRESET:-paper}", "--config", "${QUADNAV_CONFIG:-/dev/null}"]

    def config(name: str) -> str:
        return f"{mounts[name][1]}/zenoh.json5"

    def block(name: str, command: list[str], *, actor: bool = False) -> list[str]:
        lines = [f"  {name}:"]
        if actor:
            lines.append("    <<: *secured-actor")
        lines.append("    command:")
        lines += [f"      - {_yaml(arg)}" for arg in command]
        lines.append("    volumes:")
        if actor:
            lines.append("      - runs:/runs")
        source, target = mounts[name]
        lines += ["      - type: bind", f"        source: {_yaml(source)}",
                  f"        target: {_yaml(target)}", "        read_only: true"]
        return lines

    lines = [
        "# quadnav, secured (docs/deployment.md, \"Secured\"): an override of docker-compose.yml",
        f"# for {actors} actor{'s' if actors != 1 else ''}, namespace {ns}, made by `{PROG}` with "
        f"the files in {os.path.dirname(mounts[LEARNER][0])}:",
        "#",
        "#   docker-compose -f deploy/docker-compose.yml -f <this file> up",
        "#",
        "# Each process has its own certificate and password, so each actor is a service of its",
        "# own (actor-0, actor-1, ...; the base file's replicated `actor` service is kept off in",
        "# the `unsecured` profile) and every service mounts its directory of the script's",
        "# output read-only. The learner is the Zenoh router (TLS only, mTLS, user/password,",
        "# access control); the others connect to it as tls/learner. QUADNAV_PRESET,",
        "# QUADNAV_CONFIG, QUADNAV_RUN, QUADNAV_EVAL_FLIGHTS and QUADNAV_PORT apply as in the",
        "# base file; the actors and the namespace are fixed here: run the script again to",
        "# change them.",
        "",
        "x-secured-actor: &secured-actor",
        "  build:",
        "    context: ..",
        "    dockerfile: deploy/Dockerfile",
        "  image: quadnav:latest",
        "  depends_on:",
        "    - learner",
        "  restart: on-failure",
        "  stop_signal: SIGTERM",
        "  stop_grace_period: 60s",
        "",
        "services:",
    ]
    lines += block(LEARNER, ["learner", "--run-dir", run, "--resume", *preset,
                             "--namespace", ns, "--zenoh-config", config(LEARNER),
                             "--listen", f"tls/0.0.0.0:{COMPOSE_PORT}"])
    lines += ["  actor:", "    profiles:", "      - unsecured"]
    for i in range(actors):
        name = actor_name(i)
        lines += block(name, ["actor", "--id", str(i), *preset, "--namespace", ns,
                              "--zenoh-config", config(name), "--connect", connect],
                       actor=True)
    lines += block(EVALUATOR, ["evaluator", "--follow", "--run-dir", run, "--flights",
                               "${QUADNAV_EVAL_FLIGHTS:-1000}", "--namespace", ns,
                               "--zenoh-config", config(EVALUATOR), "--connect", connect])
    return "\n".join(lines) + "\n"


def compose_source(directory: Path) -> str:
    """How an override names a host directory: relative to deploy/ (where compose resolves
    relative paths, the first -f file's directory) when it lies in this checkout, else
    absolute."""
    directory = directory.resolve()
    if directory.is_relative_to(BASE_COMPOSE_DIR.parent):
        return os.path.relpath(directory, BASE_COMPOSE_DIR)
    return str(directory)


# --- the whole cluster ---------------------------------------------------------------------


@dataclass(frozen=True)
class Plan:
    """What to make: see `parse_args` for each field's meaning."""

    actors: int
    out: Path
    namespace: str = routes.DEFAULT_NAMESPACE
    hosts: tuple[str, ...] = DEFAULT_HOSTS
    port: int = DEFAULT_PORT
    install_dir: str | None = DEFAULT_INSTALL_DIR
    """Where the processes' directories will be on their machines (process NAME's files in
    INSTALL_DIR/NAME); None: OUT itself, where they are made."""
    compose: Path | None = None
    """Where the compose override goes (default OUT/docker-compose.secured.yml)."""
    days: int = LEAF_DAYS


@dataclass(frozen=True)
class Made:
    """What `make_cluster` did."""

    names: list[str]
    """Every process of the cluster: learner, actor-0.., evaluator."""
    issued: list[str]
    """The processes that got a new certificate this time."""
    removed: list[str]
    """Actors no longer in the cluster whose files were deleted."""
    compose: Path


def _read_users(path: Path) -> dict[str, str]:
    users = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            user, sep, password = line.partition(":")
            if sep and user and password:
                users[user] = password
    return users


def _write(path: Path, text: str, mode: int) -> None:
    """Write `text` to `path` with permissions `mode` from the start (secrets never sit in a
    world-readable file)."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def check_out_dir(out: Path) -> bool:
    """Whether OUT holds an earlier run's files (True), or is new or empty (False); anything
    else is a `SecureError`, so that nobody's directory is written into by mistake."""
    if not out.exists():
        return False
    if not out.is_dir():
        raise SecureError(f"--out {out} exists and is not a directory")
    if not any(out.iterdir()):
        return False
    if (out / "ca" / "ca.pem").is_file() and (out / "ca" / "ca.key").is_file():
        return True
    raise SecureError(f"--out {out} is not empty and holds no earlier output of this script "
                      "(no ca/ca.pem and ca/ca.key): give a new or empty directory")


def make_cluster(plan: Plan) -> Made:
    """Make (or bring up to date) every file of the cluster in `plan.out`."""
    out = plan.out
    ns = routes.check_namespace(plan.namespace)
    check_plan(plan)
    earlier = check_out_dir(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / ".gitignore").write_text("# private keys and passwords: never commit them\n*\n")
    ca_dir = out / "ca"
    if not earlier:
        make_ca(ca_dir)
    actors = [actor_name(i) for i in range(plan.actors)]
    clients = [*actors, EVALUATOR]
    names = [LEARNER, *clients]
    users = _read_users(out / LEARNER / "users.txt")
    issued = []
    issue(ca_dir, out / LEARNER, LEARNER, plan.hosts, server=True, days=plan.days)
    issued.append(LEARNER)
    for name in clients:
        if not issued_by(ca_dir, out / name, name):
            issue(ca_dir, out / name, name, [name], server=False, days=plan.days)
            issued.append(name)
            users.pop(name, None)  # a new certificate, a new password
    removed = []
    for stale in sorted(out.iterdir()):
        m = _ACTOR_DIR.fullmatch(stale.name)
        if stale.is_dir() and m and int(m.group(1)) >= plan.actors:
            shutil.rmtree(stale)
            removed.append(stale.name)
    passwords = {name: users.get(name) or secrets.token_urlsafe(24) for name in clients}

    base = str(out.resolve()) if plan.install_dir is None else plan.install_dir.rstrip("/")

    def files(name: str) -> str:
        return f"{base}/{name}"

    for name in names:
        shutil.copyfile(ca_dir / "ca.pem", out / name / "ca.pem")
    _write(out / LEARNER / "users.txt",
           "".join(f"{name}:{passwords[name]}\n" for name in clients), 0o600)
    _write(out / LEARNER / "zenoh.json5", json5(
        learner_config(files(LEARNER), ns, plan.actors, plan.port, secrets.token_urlsafe(24)),
        f"quadnav, secured: the learner's Zenoh config ({PROG}; docs/deployment.md).\n"
        f"Router, TLS only, mTLS, user/password; access control for actors 0..{plan.actors - 1}"
        f" and the evaluator, namespace {ns}; files in {files(LEARNER)}.\n"
        f"  learner --zenoh-config {files(LEARNER)}/zenoh.json5 --run-dir ... "
        f"--namespace {ns}"), 0o600)
    for name in clients:
        role = (f"actor --id {name.removeprefix('actor-')}" if name != EVALUATOR
                else "evaluator --follow")
        _write(out / name / "zenoh.json5", json5(
            client_config(files(name), name, passwords[name], plan.hosts[0], plan.port),
            f"quadnav, secured: {name}'s Zenoh config ({PROG}; docs/deployment.md).\n"
            f"A client of the learner over TLS, CN and user {name}; files in {files(name)}.\n"
            f"  {role} --zenoh-config {files(name)}/zenoh.json5 --namespace {ns} ..."), 0o600)
    compose = plan.compose or out / COMPOSE_FILE
    mounts = {name: (compose_source(out / name), files(name)) for name in names}
    compose.parent.mkdir(parents=True, exist_ok=True)
    compose.write_text(compose_override(plan.actors, ns, mounts))
    return Made(names=names, issued=issued, removed=removed, compose=compose)


def check_plan(plan: Plan) -> None:
    """Raise `SecureError` for a plan that cannot make a working cluster."""
    if plan.actors < 1:
        raise SecureError(f"--actors must be at least 1, got {plan.actors}")
    try:
        routes.check_namespace(plan.namespace)
    except ValueError as e:
        raise SecureError(str(e)) from None
    if not plan.hosts:
        raise SecureError("--hosts needs at least one name or address of the learner")
    for host in plan.hosts:
        try:
            ipaddress.ip_address(host)
        except ValueError:
            if not _HOSTNAME.fullmatch(host):
                raise SecureError(f"--hosts: {host!r} is neither a host name nor an IP "
                                  "address") from None
    if not 1 <= plan.port <= 65535:
        raise SecureError(f"--port must be in 1..65535, got {plan.port}")
    if plan.days < 1:
        raise SecureError(f"--days must be at least 1, got {plan.days}")
    if plan.install_dir is not None and not plan.install_dir.startswith("/"):
        raise SecureError(f"--install-dir must be an absolute path, got {plan.install_dir!r}")


# --- the command line ----------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors in one line (exit code 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None


def _hosts(text: str) -> tuple[str, ...]:
    return tuple(h.strip() for h in text.split(",") if h.strip())


def parse_args(argv: Sequence[str] | None = None) -> Plan:
    """The command line as a `Plan`; a bad argument exits 2 with one line."""
    parser = _Parser(prog=PROG, description=__doc__,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--actors", type=_int, required=True, metavar="N",
                        help="actors in the cluster: ids 0..N-1, each with its own certificate")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="where the files go: a new or empty directory, or an earlier "
                             "output of this script (brought up to date)")
    parser.add_argument("--namespace", default=routes.DEFAULT_NAMESPACE,
                        help="the cluster's key prefix, as every process's --namespace "
                             "(default: quadnav); the access control names it")
    parser.add_argument("--hosts", type=_hosts, default=DEFAULT_HOSTS, metavar="H1,H2,...",
                        help="names and addresses the others reach the learner by, for its "
                             "certificate; the first is the one the configs connect to "
                             "(default: learner, the compose service)")
    parser.add_argument("--port", type=_int, default=DEFAULT_PORT,
                        help=f"the learner's TLS port (default {DEFAULT_PORT})")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--install-dir", default=DEFAULT_INSTALL_DIR, metavar="PATH",
                       help="where the processes' directories will be on their machines "
                            "(NAME's files in PATH/NAME); the configs name their files there "
                            f"(default {DEFAULT_INSTALL_DIR})")
    where.add_argument("--in-place", action="store_true",
                       help="the configs name the files where they are made (every process "
                            "on this machine, or OUT shared at the same path)")
    parser.add_argument("--compose", type=Path, metavar="FILE",
                        help=f"where the compose override goes (default OUT/{COMPOSE_FILE})")
    parser.add_argument("--days", type=_int, default=LEAF_DAYS,
                        help=f"the certificates' validity in days (default {LEAF_DAYS}; the "
                             f"CA's: {CA_DAYS})")
    args = parser.parse_args(argv)
    plan = Plan(actors=args.actors, out=args.out, namespace=args.namespace, hosts=args.hosts,
                port=args.port, install_dir=None if args.in_place else args.install_dir,
                compose=args.compose, days=args.days)
    try:
        check_plan(plan)
    except SecureError as e:
        parser.error(str(e))
    return plan


def main(argv: Sequence[str] | None = None) -> int:
    plan = parse_args(argv)
    try:
        made = make_cluster(plan)
    except (SecureError, PkiError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    out = plan.out
    print(f"made in {out}: {', '.join(made.names)} (new certificates: "
          f"{', '.join(made.issued)})")
    if made.removed:
        print(f"removed (no longer in the cluster): {', '.join(made.removed)}")
    print(f"compose override: {made.compose}")
    if LEARNER not in plan.hosts:
        print("note: --hosts lacks 'learner': containers of the compose override could not "
              "verify the learner's certificate", file=sys.stderr)
    if plan.install_dir is None:
        print("the configs name the files where they are: run the processes on this machine")
    else:
        print(f"copy each process's directory into {plan.install_dir}/ on its machine")
    print(f"keep {out / 'ca' / 'ca.key'} on this machine only")
    return 0


if __name__ == "__main__":
    sys.exit(main())
