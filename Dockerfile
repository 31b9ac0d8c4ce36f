# One image for every project service of compose.yaml (setup, sim, radio, agents, telemetry,
# collector): the entrypoint is `swarm`, so a service's command is what follows it on the
# command line, the same as the local launcher runs.  Built once, by the `setup` service of
# `docker compose up --build`; the others run it by name.
FROM python:3.11-slim

# Where torch comes from.  The default index (PyPI) serves the CUDA build on Linux, several GB
# that the nodes never use on a CPU-only container host; PyTorch's CPU index serves the same
# version without CUDA.  A GPU host builds with its CUDA index instead, e.g.
#   TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 docker compose build
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=2.13.0

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app

# torch first and pinned (the project pins the same version), in its own layer: the largest
# one, and project edits do not rebuild it.  `pip install .` then finds it satisfied.
RUN pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"

COPY pyproject.toml README.md ./
COPY sim ./sim
COPY agents ./agents
COPY policies ./policies
COPY swarm ./swarm
# /runs and /broker are named volumes in compose.yaml: a fresh volume takes the ownership of
# the image's directory, so the services (uid 1000) can write there.
RUN pip install . \
    && useradd --create-home --uid 1000 swarm \
    && mkdir -p /runs /broker \
    && chown swarm:swarm /runs /broker

USER swarm
VOLUME ["/runs"]
ENTRYPOINT ["swarm"]
CMD ["--help"]
