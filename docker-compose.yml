# The AFM control product in two containers: the control service (the
# simulated AFM unless given a hardware target) and the operator UI.
# Docker Compose v2 (the Compose Specification; the token secret is read
# from the environment, Compose >= 2.23):
#
#   export AFM_OPERATOR_TOKEN="$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))')"
#   docker compose up --build
#
# then open the one-time login link `docker compose logs frontend` shows (the
# UI, logged in as operator), or http://localhost:8080 to watch (log in with the
# token to operate), or http://localhost:8000/docs (the API).
# Both ports are published on this machine only; who can do what is in
# docs/threat-model.md.
name: afm

services:
  backend:
    build:
      context: .  # the backend installs shared/ too: the context is the repository
      dockerfile: backend/Dockerfile
    image: afm-backend:0.1.0
    # the Dockerfile's command: afm serve --host 0.0.0.0 --port 8000 --data /data --loop-process
    # (with AFM_OPERATOR_TOKEN read from the secret below; the simulated instrument in a process of its own,
    # out of reach of the viewers and the design jobs; for a board: --target tcp://HOST:PORT instead of it)
    environment:
      AFM_ALLOWED_HOSTS: backend  # the UI container reaches it by its service name (the Host allow-list)
    secrets:
      - operator_token
    volumes:
      - afm-data:/data  # SQLite database: designs, jobs, sweeps, event log
    # the live loop's thread asks for real-time scheduling (SCHED_RR 1): without this capability it runs at
    # normal priority and a busy neighbour makes it late (afm/realtime.py, GET /api/health)
    cap_add:
      - SYS_NICE
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/api/health', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 60s  # the first start compiles the simulator's kernels
    restart: unless-stopped
    stop_grace_period: 20s  # the service retracts and closes the database on SIGTERM

  frontend:
    build:
      context: .
      dockerfile: frontend/Dockerfile
    image: afm-ui:0.1.0
    command:
      - afm-ui
      - --host
      - 0.0.0.0
      - --port
      - "8080"
      - --backend
      - http://backend:8000
      - --token-file
      - /run/secrets/operator_token
      - --login-link  # the UI reads the token only to redeem its one-time link
    secrets:
      - operator_token
    ports:
      - "127.0.0.1:8080:8080"
    depends_on:
      backend:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8080/', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 20s
    restart: unless-stopped
    stop_grace_period: 10s

volumes:
  afm-data:

secrets:
  operator_token:
    environment: AFM_OPERATOR_TOKEN  # never written into the compose file or an image
