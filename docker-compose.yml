# SQLite (default):        docker compose up --build
# PostgreSQL (the path to scale):  docker compose --profile postgres up --build wayfinder-pg
# Scale-out: PostgreSQL, 2 API replicas behind nginx on :8080, 1 job worker:
#                           docker compose --profile cluster up --build proxy worker
# Set WAYFINDER_ADMIN_TOKEN in the environment or an .env file; without it the
# service prints a generated token once at start (docker compose logs wayfinder).
# The bases are Docker Hub's unless WAYFINDER_BASE_IMAGE, POSTGRES_IMAGE and NGINX_IMAGE
# name others (deploy/bases/build.sh makes stand-ins from Debian's packages).
# WAYFINDER_PUBLISH_ADDRESS (default 0.0.0.0) is the host address the ports are published on.
x-build: &build
  context: .
  args:
    BASE_IMAGE: ${WAYFINDER_BASE_IMAGE:-python:3.11-slim}

services:
  wayfinder:
    build: *build
    image: ${WAYFINDER_IMAGE:-wayfinder:latest}
    init: true
    ports:
      - "${WAYFINDER_PUBLISH_ADDRESS:-0.0.0.0}:${WAYFINDER_PORT:-8000}:8000"
    environment:
      WAYFINDER_DATABASE_URL: sqlite:////data/wayfinder.db
      WAYFINDER_ADMIN_TOKEN: ${WAYFINDER_ADMIN_TOKEN:-}
    volumes:
      - wayfinder-data:/data
    restart: unless-stopped

  postgres:
    image: ${POSTGRES_IMAGE:-postgres:16}
    profiles: ["postgres"]
    environment:
      POSTGRES_USER: wayfinder
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-wayfinder}
      POSTGRES_DB: wayfinder
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U wayfinder -d wayfinder"]
      interval: 5s
      timeout: 5s
      retries: 10

  wayfinder-pg:
    build: *build
    image: ${WAYFINDER_IMAGE:-wayfinder:latest}
    init: true
    profiles: ["postgres"]
    ports:
      - "${WAYFINDER_PUBLISH_ADDRESS:-0.0.0.0}:${WAYFINDER_PG_PORT:-8001}:8000"
    environment:
      WAYFINDER_DATABASE_URL: postgresql+psycopg://wayfinder:${POSTGRES_PASSWORD:-wayfinder}@postgres:5432/wayfinder
      WAYFINDER_ADMIN_TOKEN: ${WAYFINDER_ADMIN_TOKEN:-}
    depends_on:
      postgres:
        condition: service_healthy
    restart: unless-stopped

  # The cluster profile: the schema is migrated once (migrate), then two stateless replicas
  # that leave jobs to the worker and follow new index versions through the database.
  migrate:
    build: *build
    image: ${WAYFINDER_IMAGE:-wayfinder:latest}
    profiles: ["cluster"]
    command: ["python", "-c", "import os; from app.db import migrate_to_head; migrate_to_head(os.environ['WAYFINDER_DATABASE_URL'])"]
    environment: &cluster-env
      WAYFINDER_DATABASE_URL: postgresql+psycopg://wayfinder:${POSTGRES_PASSWORD:-wayfinder}@postgres-cluster:5432/wayfinder
      # Set it: without one, each replica would generate (and print) a token of its own.
      WAYFINDER_ADMIN_TOKEN: ${WAYFINDER_ADMIN_TOKEN:-}
      WAYFINDER_RUN_JOBS: "false"
    healthcheck:
      disable: true
    depends_on:
      postgres-cluster:
        condition: service_healthy

  postgres-cluster:
    image: ${POSTGRES_IMAGE:-postgres:16}
    profiles: ["cluster"]
    environment:
      POSTGRES_USER: wayfinder
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-wayfinder}
      POSTGRES_DB: wayfinder
    volumes:
      - postgres-cluster-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U wayfinder -d wayfinder"]
      interval: 5s
      timeout: 5s
      retries: 10

  api-1: &replica
    build: *build
    image: ${WAYFINDER_IMAGE:-wayfinder:latest}
    init: true
    profiles: ["cluster"]
    environment:
      <<: *cluster-env
      # uvicorn takes the client's address from nginx's X-Forwarded-For only from trusted
      # peers; the replicas are reachable only through the proxy, so the per-client rate
      # then counts each phone rather than one bucket for everyone behind nginx.
      FORWARDED_ALLOW_IPS: "*"
    depends_on:
      migrate:
        condition: service_completed_successfully
    restart: unless-stopped

  api-2: *replica

  worker:
    build: *build
    image: ${WAYFINDER_IMAGE:-wayfinder:latest}
    init: true
    profiles: ["cluster"]
    command: ["wayfinder", "worker"]
    environment:
      <<: *cluster-env
      WAYFINDER_RUN_JOBS: "true"
    # The image's check asks for an HTTP server, which a worker does not run.
    healthcheck:
      disable: true
    depends_on:
      migrate:
        condition: service_completed_successfully
    restart: unless-stopped

  proxy:
    image: ${NGINX_IMAGE:-nginx:1.27-alpine}
    profiles: ["cluster"]
    ports:
      - "${WAYFINDER_PUBLISH_ADDRESS:-0.0.0.0}:${WAYFINDER_PROXY_PORT:-8080}:80"
    volumes:
      - ./deploy/nginx.conf:/etc/nginx/conf.d/default.conf:ro
    depends_on:
      api-1:
        condition: service_healthy
      api-2:
        condition: service_healthy
    restart: unless-stopped

volumes:
  wayfinder-data:
  postgres-data:
  postgres-cluster-data:
