# quadnav: one image for every role (learner, actor, evaluator), see docs/deployment.md.
#
#   docker build -f deploy/Dockerfile -t quadnav .
#
# Build context: the repository root. The project pins torch==2.13.0; pip's default index
# serves its multi-GB CUDA build. For a small CPU-only image, point pip at PyTorch's CPU wheel
# index: docker build --build-arg PIP_EXTRA_INDEX_URL=<that index> ... (its 2.13.0+cpu sorts
# above 2.13.0, so pip takes the CPU wheel). pybullet,
# opencv-python-headless and eclipse-zenoh ship manylinux wheels: no compiler needed.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/quadnav
COPY pyproject.toml README.md ./
COPY common ./common
COPY actors ./actors
COPY learner ./learner
COPY evaluator ./evaluator
COPY deploy ./deploy
COPY bench ./bench
ARG PIP_EXTRA_INDEX_URL=
RUN PIP_EXTRA_INDEX_URL="${PIP_EXTRA_INDEX_URL}" pip install . \
    && python -c "import torch, pybullet, zenoh, cv2; print('torch', torch.__version__)"

# Runs (checkpoints, stats, reports) go to the shared volume mounted here by docker-compose.
VOLUME /runs
WORKDIR /runs
# Zenoh's port: the learner listens on it, the other roles connect to it.
EXPOSE 7447
CMD ["learner", "--help"]
