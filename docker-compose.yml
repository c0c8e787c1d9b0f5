# SQLite (default):        docker compose up --build
# PostgreSQL (the path to scale):  docker compose --profile postgres up --build wayfinder-pg
# Set WAYFINDER_ADMIN_TOKEN in the environment or an .env file; without it the
# service prints a generated token once at start (docker compose logs wayfinder).
services:
  wayfinder:
    build: .
    image: wayfinder:latest
    ports:
      - "8000:8000"
    environment:
      WAYFINDER_DATABASE_URL: sqlite:////data/wayfinder.db
      WAYFINDER_ADMIN_TOKEN: ${WAYFINDER_ADMIN_TOKEN:-}
    volumes:
      - wayfinder-data:/data
    restart: unless-stopped

  postgres:
    image: postgres:16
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
    build: .
    image: wayfinder:latest
    profiles: ["postgres"]
    ports:
      - "8001:8000"
    environment:
      WAYFINDER_DATABASE_URL: postgresql+psycopg://wayfinder:${POSTGRES_PASSWORD:-wayfinder}@postgres:5432/wayfinder
      WAYFINDER_ADMIN_TOKEN: ${WAYFINDER_ADMIN_TOKEN:-}
    depends_on:
      postgres:
        condition: service_healthy
    restart: unless-stopped

volumes:
  wayfinder-data:
  postgres-data:
