# docker compose up -d  (secrets come from .env, see .env.example; compose refuses to start
# while one is missing). `migrate` runs `alembic upgrade head` once; api and workers start only
# after it succeeded, so no two processes race a migration.
x-geoloc-env: &geoloc-env
  GEOLOC_ENVIRONMENT: production  # API keys required on /jobs (geoloc api-key create NAME)
  GEOLOC_DATA_DIR: /data
  GEOLOC_DATASETS_DIR: /datasets
  GEOLOC_WEIGHTS: /weights
  GEOLOC_DATABASE_URL: postgresql+psycopg://geoloc:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@postgres:5432/geoloc
  GEOLOC_BROKER_URL: redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}@redis:6379/0
  GEOLOC_ADMIN_TOKEN: ${GEOLOC_ADMIN_TOKEN:?set GEOLOC_ADMIN_TOKEN in .env}
  GEOLOC_PUBLIC_BASE_URL: ${GEOLOC_PUBLIC_BASE_URL:-}

x-geoloc-image: &geoloc-image
  image: geoloc:latest
  build:
    context: .
    args:
      TORCH_VARIANT: ${TORCH_VARIANT:-cpu}

# API and workers share no disk: job images and the gallery travel through PostgreSQL (see
# docs/deployment.md), so each has a data volume of its own and workers may run on other
# hosts. Datasets and weights are read-only inputs from the host.

services:
  migrate:
    <<: *geoloc-image
    command: ["python", "-c", "from service.config import get_settings; from service.db import upgrade_database; upgrade_database(get_settings().resolved_database_url)"]
    environment: *geoloc-env
    healthcheck: {disable: true}
    restart: "no"
    depends_on:
      postgres: {condition: service_healthy}

  api:
    <<: *geoloc-image
    command: ["geoloc", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment: *geoloc-env
    ports: ["8000:8000"]
    restart: unless-stopped
    volumes: [api-data:/data]
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}
    # The image's HEALTHCHECK polls /healthz (database and broker reachable).

  worker:
    <<: *geoloc-image
    # Idle CPU priority: the API and the database on this host answer first, the job gets every
    # cycle they leave (status polls p99 11-17 ms instead of 20-36 ms beside a running job on 2
    # cores, the job no slower: bench/README.md, "Status polls").
    command: ["geoloc", "worker", "--idle"]
    environment: *geoloc-env
    # Replicas on this host share the volume (gallery sync takes a file lock); a worker on
    # another host starts with an empty one and fetches what it needs from the database.
    volumes: [worker-data:/data, "${GEOLOC_DATASETS_HOST_DIR:-./datasets}:/datasets:ro",
              "${GEOLOC_WEIGHTS_HOST_DIR:-./weights}:/weights:ro"]
    restart: unless-stopped
    # Warm shutdown waits for the running job; past the grace period Docker SIGKILLs the worker
    # and the SQL reaper of another worker re-sends the job once its heartbeat is 20 s stale.
    stop_grace_period: 30s
    deploy: {replicas: 1}  # scale workers, not --concurrency: a job uses every core
    healthcheck:
      test: ["CMD", "python", "-c", "from service.config import get_settings; from service.jobs.celery_app import make_celery; c = make_celery(get_settings()).connection_for_write(); c.ensure_connection(max_retries=1); c.default_channel"]
      interval: 30s
      timeout: 10s
      retries: 3
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}

  flower:
    # Celery's monitor (workers send task events): http://127.0.0.1:5555, basic auth.
    image: mher/flower:2.0.1
    command: ["celery", "--broker=redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}@redis:6379/0", "flower", "--port=5555"]
    environment:
      FLOWER_BASIC_AUTH: ${FLOWER_BASIC_AUTH:?set FLOWER_BASIC_AUTH=user:password in .env}
    ports: ["127.0.0.1:5555:5555"]
    restart: unless-stopped
    depends_on:
      redis: {condition: service_healthy}

  redis:
    image: redis:7.4.2
    # Queued jobs survive a Redis restart; the password comes from .env.
    command: ["redis-server", "--appendonly", "yes", "--requirepass", "${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}"]
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD-SHELL", "REDISCLI_AUTH=\"$$REDIS_PASSWORD\" redis-cli ping | grep -q PONG"]
      interval: 5s
      retries: 10
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}

  postgres:
    image: postgres:15.10
    environment:
      POSTGRES_USER: geoloc
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
      POSTGRES_DB: geoloc
    volumes: ["pg-data:/var/lib/postgresql/data"]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U geoloc"]
      interval: 5s
      retries: 10

volumes:
  api-data:
  worker-data:
  pg-data:
  redis-data:
