# quadnav as a containerised cluster with a Zenoh router in the middle (docs/deployment.md, "Many
# actors"): the learner, the actors and the evaluator are clients of `quadnav router`, so a
# weights version leaves the learner once and the router sends it on to every actor, however
# many there are; in docker-compose.yml each actor is a direct peer of the learner and gets its
# own copy from it. From the repository root:
#
#   deploy/build-image.sh                                                      # the image, once
#   QUADNAV_ACTORS=16 docker-compose -f deploy/docker-compose.router.yml up
#
# Everything else is as in docker-compose.yml, with the same settings (tests/cluster/
# test_compose.py checks that the two files differ only in the topology). QUADNAV_PORT is the
# host port the *router's* Zenoh port is published on (7447): actors on other machines connect
# there as clients (`--zenoh-config deploy/zenoh/client.json5 --connect tcp/HOST:7447`). When
# the run is trained every role exits 0 and the router, left without clients, follows 10 s later
# (--exit-when-idle), so `docker-compose up` returns.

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
  router:
    <<: *quadnav
    command:
      - quadnav
      - router
      - --listen
      - tcp/0.0.0.0:7447
      - --exit-when-idle
      - "10"
      - --metrics-port
      - "9100"
    ports:
      - "${QUADNAV_PORT:-7447}:7447"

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
      - --zenoh-config
      - /opt/quadnav/deploy/zenoh/client.json5
      - --connect
      - tcp/router:7447
      - --metrics-port
      - "9100"
    depends_on:
      - router

  actor:
    <<: *quadnav
    depends_on:
      - router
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
      - --zenoh-config
      - /opt/quadnav/deploy/zenoh/client.json5
      - --connect
      - tcp/router:7447
      - --metrics-port
      - "9100"

  evaluator:
    <<: *quadnav
    depends_on:
      - router
    command:
      - evaluator
      - --follow
      - --run-dir
      - /runs/${QUADNAV_RUN:-exp1}
      - --flights
      - ${QUADNAV_EVAL_FLIGHTS:-1000}
      - --namespace
      - ${QUADNAV_NAMESPACE:-quadnav}
      - --zenoh-config
      - /opt/quadnav/deploy/zenoh/client.json5
      - --connect
      - tcp/router:7447
      - --metrics-port
      - "9100"

volumes:
  runs:
