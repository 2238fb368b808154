# quadnav, secured (docs/deployment.md, "Secured"): an override of docker-compose.yml
# for 2 actors, namespace quadnav, made by `python -m deploy.secure` with the files in ../secured:
#
#   docker-compose -f deploy/docker-compose.yml -f <this file> up
#
# Each process has its own certificate and password, so each actor is a service of its
# own (actor-0, actor-1, ...; the base file's replicated `actor` service is kept off in
# the `unsecured` profile) and every service mounts its directory of the script's
# output read-only. The learner is the Zenoh router (TLS only, mTLS, user/password,
# access control); the others connect to it as tls/learner. QUADNAV_PRESET,
# QUADNAV_CONFIG, QUADNAV_RUN, QUADNAV_EVAL_FLIGHTS and QUADNAV_PORT apply as in the
# base file; the actors and the namespace are fixed here: run the script again to
# change them.

x-secured-actor: &secured-actor
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: quadnav:latest
  depends_on:
    - learner
  restart: on-failure
  stop_signal: SIGTERM
  stop_grace_period: 60s

services:
  learner:
    command:
      - "learner"
      - "--run-dir"
      - "/runs/${QUADNAV_RUN:-exp1}"
      - "--resume"
      - "--preset"
      - "${QUADNAV_PRESET:-paper}"
      - "--config"
      - "${QUADNAV_CONFIG:-/dev/null}"
      - "--namespace"
      - "quadnav"
      - "--zenoh-config"
      - "/etc/quadnav/learner/zenoh.json5"
      - "--listen"
      - "tls/0.0.0.0:7447"
    volumes:
      - type: bind
        source: "../secured/learner"
        target: "/etc/quadnav/learner"
        read_only: true
  actor:
    profiles:
      - unsecured
  actor-0:
    <<: *secured-actor
    command:
      - "actor"
      - "--id"
      - "0"
      - "--preset"
      - "${QUADNAV_PRESET:-paper}"
      - "--config"
      - "${QUADNAV_CONFIG:-/dev/null}"
      - "--namespace"
      - "quadnav"
      - "--zenoh-config"
      - "/etc/quadnav/actor-0/zenoh.json5"
      - "--connect"
      - "tls/learner:7447"
    volumes:
      - runs:/runs
      - type: bind
        source: "../secured/actor-0"
        target: "/etc/quadnav/actor-0"
        read_only: true
  actor-1:
    <<: *secured-actor
    command:
      - "actor"
      - "--id"
      - "1"
      - "--preset"
      - "${QUADNAV_PRESET:-paper}"
      - "--config"
      - "${QUADNAV_CONFIG:-/dev/null}"
      - "--namespace"
      - "quadnav"
      - "--zenoh-config"
      - "/etc/quadnav/actor-1/zenoh.json5"
      - "--connect"
      - "tls/learner:7447"
    volumes:
      - runs:/runs
      - type: bind
        source: "../secured/actor-1"
        target: "/etc/quadnav/actor-1"
        read_only: true
  evaluator:
    command:
      - "evaluator"
      - "--follow"
      - "--run-dir"
      - "/runs/${QUADNAV_RUN:-exp1}"
      - "--flights"
      - "${QUADNAV_EVAL_FLIGHTS:-1000}"
      - "--namespace"
      - "quadnav"
      - "--zenoh-config"
      - "/etc/quadnav/evaluator/zenoh.json5"
      - "--connect"
      - "tls/learner:7447"
    volumes:
      - type: bind
        source: "../secured/evaluator"
        target: "/etc/quadnav/evaluator"
        read_only: true
