# One image for every project service of compose.yaml (sim, radio, agents, telemetry, setup):
# the entrypoint is `swarm`, so a service's command is what follows it on the command line,
# the same as the local launcher runs.  Built by `docker compose up --build`.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app

# torch first and pinned, in its own layer (the largest one; project edits do not rebuild it).
RUN pip install torch==2.13.0

COPY pyproject.toml README.md ./
COPY sim ./sim
COPY agents ./agents
COPY policies ./policies
COPY swarm ./swarm
RUN pip install . \
    && useradd --create-home --uid 1000 swarm \
    && mkdir -p /runs \
    && chown swarm:swarm /runs

USER swarm
VOLUME ["/runs"]
ENTRYPOINT ["swarm"]
CMD ["--help"]
