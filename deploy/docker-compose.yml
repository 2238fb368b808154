# quadnav as a containerised cluster (docs/design.md §6): one learner, N actors, the evaluator following
# the learner's checkpoints, and one named volume for the runs. From the repository root:
#
#   docker-compose -f deploy/docker-compose.yml up --build            # 2 actors, paper preset
#   QUADNAV_ACTORS=4 QUADNAV_PRESET=smoke docker-compose -f deploy/docker-compose.yml up
#
# Settings (environment, all optional): QUADNAV_PRESET (paper), QUADNAV_ACTORS (2),
# QUADNAV_NAMESPACE (quadnav), QUADNAV_RUN (the run directory's name in the volume, exp1),
# QUADNAV_EVAL_FLIGHTS (test flights per checkpoint, 1000: the paper's protocol).
# Zenoh: peer mode with explicit endpoints, the learner listens on 7447 and everyone connects
# to it by its service name; multicast scouting is off (the processes' default).
#
# Actor ids: replicas of one service are identical, so each actor takes its id from its own
# address on the compose network (third and fourth octet: 256 * c + d, unique within the
# network's /16 or smaller subnet); set ACTOR_ID to choose one yourself.
# tests/cluster/test_compose.py runs each service's command natively, so this file cannot drift from
# the code.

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
      - --namespace
      - ${QUADNAV_NAMESPACE:-quadnav}
      - --listen
      - tcp/0.0.0.0:7447
    ports:
      - "7447:7447"

  actor:
    <<: *quadnav
    depends_on:
      - learner
    deploy:
      replicas: ${QUADNAV_ACTORS:-2}
    command:
      - sh
      - -c
      - >-
        set -- $$(hostname -i | tr . ' ');
        exec actor --id "$${ACTOR_ID:-$$(($$3 * 256 + $$4))}"
        --num-actors ${QUADNAV_ACTORS:-2}
        --preset ${QUADNAV_PRESET:-paper}
        --namespace ${QUADNAV_NAMESPACE:-quadnav}
        --connect tcp/learner:7447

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

volumes:
  runs:
