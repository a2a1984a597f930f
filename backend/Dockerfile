# syntax=docker/dockerfile:1
# The control service (afm serve). Build from the repository root, which
# holds shared/ as well:  docker build -f backend/Dockerfile -t afm-backend .
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    # numba caches compiled kernels next to the sources by default, which the
    # service user cannot write in site-packages
    NUMBA_CACHE_DIR=/var/cache/afm/numba \
    AFM_DATA_DIR=/data

# gcc: what the project asks of a machine (wheels cover the rest on x86-64)
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /src
COPY shared/ shared/
COPY backend/ backend/
RUN pip install ./shared ./backend

RUN useradd --system --uid 10001 --home-dir /data afm \
    && mkdir -p /data /var/cache/afm/numba \
    && chown afm /data /var/cache/afm/numba
USER afm
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8000

# The operator token comes from the compose secret when there is one (the
# service reads AFM_OPERATOR_TOKEN); otherwise the service creates
# /data/operator-token itself. Listening on every interface of the container
# is what a container needs; docker-compose.yml publishes the port locally.
# The simulated instrument runs in a process of its own (--loop-process):
# however many browsers watch and whatever the design jobs do, its loop keeps
# real time (README "The service"). A hardware target (--target tcp://...)
# replaces it: give the command without --loop-process then.
CMD ["sh", "-c", "if [ -r /run/secrets/operator_token ]; then AFM_OPERATOR_TOKEN=\"$(cat /run/secrets/operator_token)\"; export AFM_OPERATOR_TOKEN; fi; exec afm serve --host 0.0.0.0 --port 8000 --data /data --loop-process"]
