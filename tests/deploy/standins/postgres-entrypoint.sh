#!/bin/sh
# The official postgres image's start-up, in short: a first start creates the cluster with
# POSTGRES_USER/POSTGRES_PASSWORD and the database POSTGRES_DB; every start runs the server
# as the postgres user. Local socket connections are trusted, TCP ones need the password.
set -eu
if [ "$1" = "postgres" ]; then
    as_postgres="setpriv --reuid=postgres --regid=postgres --init-groups"
    mkdir -p "$PGDATA" /var/run/postgresql
    chown postgres:postgres "$PGDATA" /var/run/postgresql
    chmod 700 "$PGDATA"
    if [ ! -s "$PGDATA/PG_VERSION" ]; then
        : "${POSTGRES_PASSWORD:?POSTGRES_PASSWORD must be set}"
        user="${POSTGRES_USER:-postgres}"
        printf '%s\n' "$POSTGRES_PASSWORD" > /tmp/pwfile
        chown postgres /tmp/pwfile
        $as_postgres initdb --username="$user" --pwfile=/tmp/pwfile --auth-local=trust \
            --auth-host=scram-sha-256 --encoding=UTF8 --locale=C.UTF-8 >/dev/null
        rm /tmp/pwfile
        echo "host all all all scram-sha-256" >> "$PGDATA/pg_hba.conf"
        db="${POSTGRES_DB:-$user}"
        if [ "$db" != "postgres" ]; then
            $as_postgres postgres --single -D "$PGDATA" postgres >/dev/null <<SQL
CREATE DATABASE "$db" OWNER "$user";
SQL
        fi
    fi
    exec $as_postgres "$@"
fi
exec "$@"
