"""A secured cluster's Zenoh configs (docs/deployment.md, "Secured"): the learner a router
on TLS only with mutual TLS and user/password authentication, every other process its client,
and the learner's access control, which lets each process send only its own messages.
`deploy.secure` writes them; the certificates they name come from `deploy.pki`.
"""

from __future__ import annotations

import json
from typing import Any

from common.protocol import routes

LEARNER, EVALUATOR = "learner", "evaluator"


def actor_name(i: int) -> str:
    """The CN, user name and directory of actor `i`."""
    return f"actor-{routes.check_actor_id(i)}"


def _rule(rule_id: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages,
            "key_exprs": key_exprs}


def access_control(namespace: str, actors: int) -> dict[str, Any]:
    """The learner's `access_control` section for actors 0..`actors`-1 and the evaluator.

    Default deny. What crosses the learner's links *to* an authenticated process (egress) is
    what the learner sends: its declarations, its publications (weights, checkpoints, the end
    of the run) and its answers; only what the process subscribed to or asked for is routed to
    it. What comes *from* a process (ingress) is what its role sends, on its own keys:

    - actor i: `put` on `NS/transitions/i` and `NS/episodes/i`, the liveliness token
      `NS/alive/actor/i`, `declare_subscriber` on `NS/weights` and `NS/finished`, `query` on
      `NS/weights/latest`;
    - the evaluator: `put` on `NS/eval_reports`, the token `NS/alive/evaluator`,
      `declare_subscriber` on `NS/checkpoints` and `NS/finished`.

    A subject is a certificate CN *and* a user name: actor 1's certificate with actor 0's
    password matches no subject and may do nothing. Zenoh has no per-subject variables in
    rules, so each actor's keys are spelt out: two rules, a subject and a policy per actor.
    """
    ns = routes.check_namespace(namespace)
    finished = routes.FINISHED.key(ns)
    rules = [
        _rule("from-learner", "egress",
              ["put", "reply", "declare_subscriber", "declare_queryable",
               "declare_liveliness_subscriber", "liveliness_token"], [routes.everything(ns)]),
        _rule("actor-subscribe", "ingress", ["declare_subscriber"],
              [routes.WEIGHTS.key(ns), finished]),
        _rule("actor-query", "ingress", ["query"], [routes.WEIGHTS_LATEST.key(ns)]),
        _rule("evaluator-subscribe", "ingress", ["declare_subscriber"],
              [routes.CHECKPOINTS.key(ns), finished]),
        _rule("evaluator-publish", "ingress", ["put"], [routes.EVAL_REPORTS.key(ns)]),
        _rule("evaluator-alive", "ingress", ["liveliness_token"],
              [routes.ALIVE_EVALUATOR.key(ns)]),
    ]
    subjects = []
    policies = []
    for i in range(actors):
        name = actor_name(i)
        rules += [
            _rule(f"{name}-publish", "ingress", ["put"],
                  [routes.TRANSITIONS.key(ns, i), routes.EPISODES.key(ns, i)]),
            _rule(f"{name}-alive", "ingress", ["liveliness_token"],
                  [routes.ALIVE_ACTOR.key(ns, i)]),
        ]
        subjects.append({"id": name, "cert_common_names": [name], "usernames": [name]})
        policies.append({"id": name, "subjects": [name],
                         "rules": ["from-learner", "actor-subscribe", "actor-query",
                                   f"{name}-publish", f"{name}-alive"]})
    subjects.append({"id": EVALUATOR, "cert_common_names": [EVALUATOR],
                     "usernames": [EVALUATOR]})
    policies.append({"id": EVALUATOR, "subjects": [EVALUATOR],
                     "rules": ["from-learner", "evaluator-subscribe", "evaluator-publish",
                               "evaluator-alive"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def _tls_link(files: str, side: str) -> dict[str, Any]:
    """TLS only, mutual: the CA, and this process's key and certificate for its `side`
    ("listen" or "connect") of the links; `files` is its directory's path."""
    return {"protocols": ["tls"],
            "tls": {"root_ca_certificate": f"{files}/ca.pem",
                    f"{side}_private_key": f"{files}/key.pem",
                    f"{side}_certificate": f"{files}/cert.pem",
                    "enable_mtls": True}}


def learner_config(files: str, namespace: str, actors: int, port: int,
                   password: str) -> dict[str, Any]:
    """The learner's Zenoh config: a router listening on TLS only, mTLS and user/password
    required of every client, and the access control; `files` is its directory's path."""
    return {
        "mode": "router",
        "listen": {"endpoints": [f"tls/0.0.0.0:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": _tls_link(files, "listen"),
            "auth": {"usrpwd": {"user": LEARNER, "password": password,
                                "dictionary_file": f"{files}/users.txt"}},
        },
        "access_control": access_control(namespace, actors),
    }


def client_config(files: str, name: str, password: str, host: str,
                  port: int) -> dict[str, Any]:
    """An actor's or the evaluator's Zenoh config: a client of the learner over TLS only,
    with its certificate and its user name and password; `files` is its directory's path."""
    return {
        "mode": "client",
        "connect": {"endpoints": [f"tls/{host}:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": _tls_link(files, "connect"),
            "auth": {"usrpwd": {"user": name, "password": password}},
        },
    }


def json5(config: dict[str, Any], header: str) -> str:
    """`config` as a JSON5 file: `header`'s lines as `//` comments, then the JSON."""
    comment = "".join(f"// {line}".rstrip() + "\n" for line in header.splitlines())
    return comment + json.dumps(config, indent=2) + "\n"
