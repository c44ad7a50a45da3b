# One PostgreSQL, the dashboard, and workers that scale. Two passwords first (in the shell or in a .env file
# beside this one, never in here): the owner's, which migrate and the workers use, and the dashboard's, a role
# that may only read:
#   export WQE_DB_PASSWORD=... WQE_DASHBOARD_PASSWORD=...
#   docker compose up -d db migrate dashboard
#   docker compose run --rm worker study create pendulum-groups
#   docker compose up -d --scale worker=8 worker
# The dashboard is at http://localhost:8000/ (bound to the host's loopback only). The passwords reach libpq as
# PGPASSWORD, so the URLs hold none (and need no percent-encoding).
services:
  db:
    image: postgres:15.10-bookworm
    environment:
      POSTGRES_USER: wqe
      POSTGRES_PASSWORD: ${WQE_DB_PASSWORD:?set WQE_DB_PASSWORD (the database owner's password)}
      POSTGRES_DB: wqe
      # The dashboard's SELECT-only role, created once when the data folder is initialised (docker/initdb/).
      WQE_DASHBOARD_USER: wqe_dashboard
      WQE_DASHBOARD_PASSWORD: ${WQE_DASHBOARD_PASSWORD:?set WQE_DASHBOARD_PASSWORD (the read-only dashboard's password)}
    volumes:
      - pgdata:/var/lib/postgresql/data
      - ./docker/initdb:/docker-entrypoint-initdb.d:ro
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
      WQE_DB: postgresql+psycopg://wqe@db:5432/wqe
      PGPASSWORD: ${WQE_DB_PASSWORD:?set WQE_DB_PASSWORD (the database owner's password)}
    depends_on:
      db:
        condition: service_healthy

  dashboard:
    build: .
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      # Not the owner: a role granted SELECT only, so no statement of the dashboard's can write.
      WQE_DB: postgresql+psycopg://wqe_dashboard@db:5432/wqe
      PGPASSWORD: ${WQE_DASHBOARD_PASSWORD:?set WQE_DASHBOARD_PASSWORD (the read-only dashboard's password)}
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
      WQE_DB: postgresql+psycopg://wqe@db:5432/wqe
      PGPASSWORD: ${WQE_DB_PASSWORD:?set WQE_DB_PASSWORD (the database owner's password)}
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
