#!/bin/sh
# Run once by the postgres image's entrypoint, when it initialises an empty data folder: the dashboard's
# SELECT-only role (dashboard-role.psql; the entrypoint itself runs only *.sh and *.sql files).
set -eu
psql --no-psqlrc --username "$POSTGRES_USER" --dbname "$POSTGRES_DB" \
    -v owner="$POSTGRES_USER" -v dbname="$POSTGRES_DB" -v dashboard="${WQE_DASHBOARD_USER:-wqe_dashboard}" \
    -v dashboard_password="$WQE_DASHBOARD_PASSWORD" \
    -f /docker-entrypoint-initdb.d/dashboard-role.psql
