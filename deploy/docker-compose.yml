# quadnav as a containerised cluster (docs/design.md §6): one learner, N actors, the evaluator following
# the learner's checkpoints, and one named volume for the runs. From the repository root:
#
#   deploy/build-image.sh                                               # the image, once
#   docker-compose -f deploy/docker-compose.yml up                      # 2 actors, paper preset
#   QUADNAV_ACTORS=4 QUADNAV_PRESET=smoke docker-compose -f deploy/docker-compose.yml up
#
# When the learner has trained the preset's flights it announces the end of the run: the actors
# exit, the evaluator finishes the checkpoints it has and writes its report, every container
# exits 0 and `docker-compose up` returns. A container that fails is restarted (on-failure).
#
# Settings (environment, all optional): QUADNAV_PRESET (paper), QUADNAV_ACTORS (2),
# QUADNAV_NAMESPACE (quadnav), QUADNAV_RUN (the run directory's name in the volume, exp1),
# QUADNAV_EVAL_FLIGHTS (test flights per checkpoint, 1000: the paper's protocol),
# QUADNAV_CONFIG (a TOML file of overrides of the preset, as a path inside the containers,
# e.g. in the volume: /runs/my.toml; default none, /dev/null being an empty file),
# QUADNAV_PORT (the host port the learner's Zenoh port is published on, 7447).
# Zenoh: peer mode with explicit endpoints, the learner listens on 7447 and everyone connects
# to it by its service name; multicast scouting is off (the processes' default).
#
# Actor ids: replicas of one service are identical, so each actor makes a unique id itself;
# its rank among the actors (for per-actor ε) and the cluster's size come from the learner.
# tests/cluster/test_compose.py runs each service's command natively, so this file cannot drift from
# the code, and runs the whole cluster in Docker.

x-quadnav: &quadnav
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: quadnav:latest
  volumes:
    - runs:/runs
  restart: on-failure
  stop_signal: SIGTERM
  stop_grace_period: 60s
  # Every service serves Prometheus metrics and /health on 9100 (--metrics-port; see
  # deploy/prometheus.yml and deploy/grafana/). /health fails when a learner stalls while its
  # actors send, or when an actor hears no weights (docs/deployment.md).
  healthcheck:
    test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:9100/health', timeout=5)"]
    interval: 10s
    timeout: 10s
    retries: 3
    start_period: 60s

services:
  learner:
    <<: *quadnav
    command:
      - learner
      - --run-dir
      - /runs/${QUADNAV_RUN:-exp1}
      - --resume
      - --preset
      - ${QUADNAV_PRESET:-paper}
      - --config
      - ${QUADNAV_CONFIG:-/dev/null}
      - --namespace
      - ${QUADNAV_NAMESPACE:-quadnav}
      - --listen
      - tcp/0.0.0.0:7447
      - --metrics-port
      - "9100"
    ports:
      - "${QUADNAV_PORT:-7447}:7447"

  actor:
    <<: *quadnav
    depends_on:
      - learner
    deploy:
      replicas: ${QUADNAV_ACTORS:-2}
    command:
      - actor
      - --preset
      - ${QUADNAV_PRESET:-paper}
      - --config
      - ${QUADNAV_CONFIG:-/dev/null}
      - --namespace
      - ${QUADNAV_NAMESPACE:-quadnav}
      - --connect
      - tcp/learner:7447
      - --metrics-port
      - "9100"

  evaluator:
    <<: *quadnav
    depends_on:
      - learner
    command:
      - evaluator
      - --follow
      - --run-dir
      - /runs/${QUADNAV_RUN:-exp1}
      - --flights
      - ${QUADNAV_EVAL_FLIGHTS:-1000}
      - --namespace
      - ${QUADNAV_NAMESPACE:-quadnav}
      - --connect
      - tcp/learner:7447
      - --metrics-port
      - "9100"

volumes:
  runs:
