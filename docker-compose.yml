# The labeling service on PostgreSQL, a trainer that sends it queries, and (profile `teacher`)
# a scripted teacher that labels them. Every knob is an environment variable (the shell or a
# .env file beside this one); docs/deploy.md lists them and the token bootstrap.
#
#   docker compose up -d db api                                  # the service on :8000
#   docker compose run --rm api rlhf token create --role trainer --name trainer
#   RLHF_TRAINER_TOKEN=... docker compose up -d trainer
#   RLHF_TEACHER_TOKEN=... docker compose --profile teacher up -d teacher

x-rlhf-image: &rlhf-image
  build: .
  image: ${RLHF_IMAGE:-rlhf-duo:latest}

services:
  db:
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: rlhf
      POSTGRES_DB: rlhf
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-rlhf}
    volumes:
      - db-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "rlhf", "-d", "rlhf"]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 10s

  api:
    <<: *rlhf-image
    restart: unless-stopped
    command: ["rlhf", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "${RLHF_WORKERS:-4}"]
    environment:
      RLHF_DATABASE_URL: postgresql+psycopg://rlhf:${POSTGRES_PASSWORD:-rlhf}@db:5432/rlhf
      RLHF_MEDIA_DIR: /data/media
      # Empty: the key is generated once into the media volume and shared by every worker.
      RLHF_SECRET_KEY: ${RLHF_SECRET_KEY:-}
      RLHF_MAX_VIDEO_BYTES: ${RLHF_MAX_VIDEO_BYTES:-20971520}
      RLHF_MAX_BODY_BYTES: ${RLHF_MAX_BODY_BYTES:-8388608}
      RLHF_LEASE_S: ${RLHF_LEASE_S:-300}
      RLHF_MAX_SKIPS_PER_QUERY: ${RLHF_MAX_SKIPS_PER_QUERY:-3}
      RLHF_MEDIA_URL_TTL_S: ${RLHF_MEDIA_URL_TTL_S:-21600}
      RLHF_SESSION_S: ${RLHF_SESSION_S:-604800}
      RLHF_DB_POOL_SIZE: ${RLHF_DB_POOL_SIZE:-20}
      RLHF_DB_WRITERS: ${RLHF_DB_WRITERS:-4}
      RLHF_AUTH_CACHE_S: ${RLHF_AUTH_CACHE_S:-2}
      RLHF_TELEMETRY: ${RLHF_TELEMETRY:-false}
    volumes:
      - media:/data/media
    ports:
      - "${RLHF_PORT:-8000}:8000"
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 30s

  trainer:
    <<: *rlhf-image
    command:
      - rlhf
      - train
      - --preset
      - cpu
      - --env
      - ${RLHF_ENV:-walker_walk}
      - --scheme
      - ${RLHF_SCHEME:-duo}
      - --seed
      - ${RLHF_SEED:-0}
      - --server
      - http://api:8000
      - --no-wait
      - --no-progress
      - --out
      - /data/runs/${RLHF_ENV:-walker_walk}-${RLHF_SCHEME:-duo}-${RLHF_SEED:-0}
    environment:
      # A `trainer` token (docs/deploy.md); empty, the trainer stops at once and says so.
      RLHF_TOKEN: ${RLHF_TRAINER_TOKEN:-}
    volumes:
      - runs:/data/runs
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      disable: true

  teacher:
    <<: *rlhf-image
    profiles: [teacher]
    command: ["rlhf", "teacher", "--preset", "${RLHF_TEACHER:-oracle}", "--server", "http://api:8000"]
    environment:
      # A `teacher` token (docs/deploy.md); empty, the teacher stops at once and says so.
      RLHF_TOKEN: ${RLHF_TEACHER_TOKEN:-}
    depends_on:
      api:
        condition: service_healthy
    healthcheck:
      disable: true

volumes:
  db-data:
  media:
  runs:
