# docker compose -f deploy/compose.yaml up --build
# The service keeps its jobs in PostgreSQL (the PostgreSQL job store) and their files in the
# `data` volume; it listens on localhost:8080. The secrets are files in deploy/secrets/ that
# compose mounts at /run/secrets/ (deploy/README.md says how to create them); without them
# nothing starts, and no password has a default.
name: material-transfer
services:
  postgres:
    image: postgres:16-bookworm
    restart: unless-stopped
    environment:
      POSTGRES_USER: mt
      POSTGRES_PASSWORD_FILE: /run/secrets/postgres_password
      POSTGRES_DB: mt
    secrets:
      - postgres_password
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
    command: ["serve"]
    environment:
      MT_LOG_FORMAT: json
      MT_WORKERS: "1"
      # The store URL with the database password in it (user mt, host postgres, database mt).
      MT_STORE_FILE: /run/secrets/store_url
      MT_WEBHOOK_SECRET_FILE: /run/secrets/webhook_secret
      MT_API_KEYS: /run/secrets/api_keys
    secrets:
      - store_url
      - webhook_secret
      - api_keys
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
secrets:
  postgres_password:
    file: ./secrets/postgres_password
  store_url:
    file: ./secrets/store_url
  webhook_secret:
    file: ./secrets/webhook_secret
  api_keys:
    file: ./secrets/api_keys
volumes:
  pgdata:
  data:
