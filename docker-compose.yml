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
    restart: unless-stopped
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
    # Shares /data with the api: uploads land in jobs/<id>/ there, renders go to SQL.
    volumes: ["geoloc-data:/data"]
    restart: unless-stopped
    # Warm shutdown waits for the running job; past the grace period Docker SIGKILLs the worker
    # and the SQL reaper of another worker re-sends the job once its heartbeat is 20 s stale.
    stop_grace_period: 30s
    deploy: {replicas: 1}  # scale workers, not --concurrency: a job uses every core
    healthcheck:
      test: ["CMD", "python", "-c", "from service.config import get_settings; from worker.celery_app import make_celery; c = make_celery(get_settings()).connection_for_write(); c.ensure_connection(max_retries=1); c.default_channel"]
      interval: 30s
      timeout: 10s
      retries: 3
    depends_on:
      postgres: {condition: service_healthy}
      redis: {condition: service_healthy}

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]  # queued jobs survive a Redis restart
    volumes: ["redis-data:/data"]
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
  redis-data:
