# One PostgreSQL, the dashboard, and workers that scale:
#   docker compose up -d db migrate dashboard
#   docker compose run --rm worker study create pendulum-groups
#   docker compose up -d --scale worker=8 worker
# The dashboard is at http://localhost:8000/ (bound to the host's loopback only).
services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: wqe
      POSTGRES_PASSWORD: wqe
      POSTGRES_DB: wqe
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U wqe -d wqe"]
      interval: 5s
      timeout: 3s
      retries: 20

  migrate:
    # The one schema owner: creates or migrates the schema, then exits. Workers never migrate.
    build: .
    command: ["db", "upgrade"]
    environment:
      WQE_DB: postgresql+psycopg://wqe:wqe@db:5432/wqe
    depends_on:
      db:
        condition: service_healthy

  dashboard:
    build: .
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      WQE_DB: postgresql+psycopg://wqe:wqe@db:5432/wqe
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      migrate:
        condition: service_completed_successfully
    restart: unless-stopped

  worker:
    build: .
    command: ["worker", "--forever"]
    environment:
      WQE_DB: postgresql+psycopg://wqe:wqe@db:5432/wqe
      OMP_NUM_THREADS: "1"
      # Every worker container shares one checkpoint folder: a run resumes wherever it is reclaimed.
      WQE_CHECKPOINT_DIR: /checkpoints
    volumes:
      - checkpoints:/checkpoints
    # docker stop sends SIGTERM: the worker checkpoints its runs and gives them back; give it the time to.
    stop_grace_period: 2m
    depends_on:
      migrate:
        condition: service_completed_successfully
    restart: unless-stopped

volumes:
  pgdata:
  checkpoints:
