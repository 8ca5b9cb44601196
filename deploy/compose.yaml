# docker compose -f deploy/compose.yaml up --build
# The service keeps its jobs in PostgreSQL (`--store postgres://...`, the PostgreSQL job store)
# and their files in the `data` volume; it listens on localhost:8080.
name: material-transfer
services:
  postgres:
    image: postgres:16-bookworm
    restart: unless-stopped
    environment:
      POSTGRES_USER: mt
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-mt}
      POSTGRES_DB: mt
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "mt", "-d", "mt"]
      interval: 5s
      timeout: 3s
      retries: 10
  material-transfer:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: material-transfer:0.1.0
    restart: unless-stopped
    command: ["serve", "--store", "postgres://mt:${POSTGRES_PASSWORD:-mt}@postgres:5432/mt"]
    environment:
      MT_LOG_FORMAT: json
      MT_WORKERS: "1"
    depends_on:
      postgres:
        condition: service_healthy
    ports:
      - "127.0.0.1:8080:8080"
    volumes:
      - data:/data
    read_only: true
    tmpfs:
      - /tmp
    stop_grace_period: 45s
volumes:
  pgdata:
  data:
