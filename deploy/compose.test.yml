# The override `make test-deploy` runs docker-compose.yml with (tests/deploy/test_stack.py), on a
# machine whose network lets traffic through loopback only: every service on the host network,
# on ports of the test's own on 127.0.0.1 (never PostgreSQL's 5432), no container network
# addresses. The trainer makes a `tiny` run that waits for each batch's labels, so that the
# test can check that every query was labelled once. Needs Compose v2 (`!reset`).
#
#   RLHF_DEPLOY_API_PORT  the service's port on 127.0.0.1 (required)
#   RLHF_DEPLOY_DB_PORT   PostgreSQL's port on 127.0.0.1 (required)
#   RLHF_DB_IMAGE         the database image: postgres:16, or where it cannot be pulled
#                         rlhf-postgres:test (deploy/postgres.Dockerfile)

services:
  db:
    image: ${RLHF_DB_IMAGE:-postgres:16}
    network_mode: host
    environment:
      PGPORT: ${RLHF_DEPLOY_DB_PORT:?the PostgreSQL port}
    healthcheck:
      test: ["CMD", "pg_isready", "-h", "127.0.0.1", "-p", "${RLHF_DEPLOY_DB_PORT}", "-U", "rlhf", "-d", "rlhf"]
      interval: 2s

  api:
    network_mode: host
    ports: !reset []
    command: ["rlhf", "serve", "--host", "127.0.0.1", "--port", "${RLHF_DEPLOY_API_PORT:?the service port}", "--workers", "2"]
    environment:
      RLHF_DATABASE_URL: postgresql+psycopg://rlhf:${POSTGRES_PASSWORD:-rlhf}@127.0.0.1:${RLHF_DEPLOY_DB_PORT}/rlhf
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:${RLHF_DEPLOY_API_PORT}/healthz', timeout=4).status == 200 else 1)"]
      interval: 2s

  trainer:
    network_mode: host
    command: ["rlhf", "train", "--preset", "tiny", "--env", "walker_walk", "--scheme", "duo", "--seed", "0",
              "--server", "http://127.0.0.1:${RLHF_DEPLOY_API_PORT}", "--no-progress", "--out", "/data/runs/deploy-test"]

  teacher:
    network_mode: host
    command: ["rlhf", "teacher", "--preset", "oracle", "--server", "http://127.0.0.1:${RLHF_DEPLOY_API_PORT}"]
