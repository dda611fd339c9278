x-geoloc-env: &geoloc-env
  GEOLOC_DATA_DIR: /data
  GEOLOC_DATABASE_URL: postgresql+psycopg://geoloc:geoloc@postgres:5432/geoloc
  GEOLOC_BROKER_URL: redis://redis:6379/0
  GEOLOC_ADMIN_TOKEN: ${GEOLOC_ADMIN_TOKEN:?set GEOLOC_ADMIN_TOKEN}

services:
  api:
    build: .
    command: ["geoloc", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment: *geoloc-env
    ports: ["8000:8000"]
    volumes: ["geoloc-data:/data"]
    depends_on:
      postgres: {condition: service_healthy}
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 10s
      timeout: 5s
      retries: 5

  worker:
    build: .
    command: ["geoloc", "worker"]
    environment: *geoloc-env
    volumes: ["geoloc-data:/data"]
    depends_on:
      postgres: {condition: service_healthy}
      redis: {condition: service_healthy}

  redis:
    image: redis:7
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 10

  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: geoloc
      POSTGRES_PASSWORD: geoloc
      POSTGRES_DB: geoloc
    volumes: ["pg-data:/var/lib/postgresql/data"]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U geoloc"]
      interval: 5s
      retries: 10

volumes:
  geoloc-data:
  pg-data:
