# quadnav: one image for every role (learner, actor, evaluator), see docs/deployment.md.
#
#   deploy/build-image.sh                          # any machine, with or without a registry
#   docker build -f deploy/Dockerfile -t quadnav . # with a registry (python:3.11-slim)
#
# Build context: the repository root. Build arguments (all optional):
#   BASE_IMAGE        a Python 3.11 image with pip (default python:3.11-slim); build-image.sh
#                     makes one with debootstrap where no registry can be reached
#   PIP_FIND_LINKS    where pip also looks for wheels; build-image.sh serves the CPU-only torch
#                     wheel there (build with --network host to reach 127.0.0.1)
#   PIP_EXTRA_INDEX_URL  another index, e.g. PyTorch's CPU-only wheel index
# The project pins torch==2.13.0, and pip's default index serves its multi-GB CUDA build; a
# CPU build 2.13.0+cpu from either of the above sorts above 2.13.0, so pip takes it instead.
# pybullet, opencv-python-headless and eclipse-zenoh ship manylinux wheels: no compiler needed.
ARG BASE_IMAGE=python:3.11-slim

# The dependency list of pyproject.toml, alone: the layer that installs it is rebuilt only when
# the list changes, not on every edit of pyproject.toml or of the code.
FROM ${BASE_IMAGE} AS requirements
COPY pyproject.toml /tmp/
RUN python3 -c "import tomllib; print('\n'.join(tomllib.load(open('/tmp/pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt
LABEL org.opencontainers.image.title="quadnav"

FROM ${BASE_IMAGE}
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
WORKDIR /opt/quadnav
# Build arguments are in the environment of every RUN below (not in the image's).
ARG PIP_FIND_LINKS=
ARG PIP_EXTRA_INDEX_URL=
COPY --from=requirements /tmp/requirements.txt /tmp/
RUN python3 -m pip install -r /tmp/requirements.txt && rm /tmp/requirements.txt \
    && python3 -c "import torch, pybullet, zenoh, cv2; print('torch', torch.__version__)"

COPY pyproject.toml README.md ./
COPY common ./common
COPY actors ./actors
COPY learner ./learner
COPY evaluator ./evaluator
COPY deploy ./deploy
COPY bench ./bench
RUN python3 -m pip install --no-deps . && rm -rf build *.egg-info \
    && learner --help >/dev/null && actor --help >/dev/null && evaluator --help >/dev/null \
    && quadnav router --help >/dev/null

# Runs (checkpoints, stats, reports) go to the shared volume mounted here by docker-compose.
VOLUME /runs
WORKDIR /runs
# Zenoh's port: the learner listens on it, the other roles connect to it.
EXPOSE 7447
CMD ["learner", "--help"]
# build-image.sh removes the untagged images of earlier builds (both stages) by this label.
LABEL org.opencontainers.image.title="quadnav"
