#!/usr/bin/env bash
# A throwaway PostgreSQL server for the test suite, on loopback only.
#
#   tests/pg_test_server.sh start   # install (Debian) if needed, initdb, start; prints the URL
#                                   # (already running: prints the URL and leaves it running)
#   tests/pg_test_server.sh stop    # stop it and delete its data directory
#   tests/pg_test_server.sh status
#
# Run as root on a fresh Debian machine; the server itself runs as the unprivileged
# `postgres` user, with its data in $PGTEST_DIR (default /tmp/wayfinder-pgtest), its
# socket there too, and TCP on 127.0.0.1:$PGTEST_PORT (default 55432). Authentication
# is `trust` (loopback, throwaway), and durability is off (fsync=off) for speed, so
# never point it at data you care about. Then:
#
#   WAYFINDER_TEST_DATABASE_URL=postgresql+psycopg://postgres@127.0.0.1:55432/postgres pytest
set -euo pipefail

PGTEST_DIR=${PGTEST_DIR:-/tmp/wayfinder-pgtest}
PGTEST_PORT=${PGTEST_PORT:-55432}
PGDATA="$PGTEST_DIR/data"
LOG="$PGTEST_DIR/server.log"

pg_bin() {
    local dir
    dir=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1 || true)
    if [ -z "$dir" ]; then
        # To stderr: this function's stdout is the path its callers capture.
        apt-get update >&2
        DEBIAN_FRONTEND=noninteractive apt-get install -y postgresql >&2
        dir=$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -n 1)
    fi
    echo "$dir"
}

as_postgres() {
    if [ "$(id -u)" = 0 ]; then
        runuser -u postgres -- "$@"
    else
        "$@"
    fi
}

start() {
    local bin
    bin=$(pg_bin)
    mkdir -p "$PGTEST_DIR"
    [ "$(id -u)" = 0 ] && chown postgres:postgres "$PGTEST_DIR"
    if [ ! -s "$PGDATA/PG_VERSION" ]; then
        as_postgres "$bin/initdb" -D "$PGDATA" -U postgres --auth=trust --encoding=UTF8 --locale=C.UTF-8 >/dev/null
    fi
    # Already running (an earlier start): say where it is and leave it be.
    if as_postgres "$bin/pg_ctl" -D "$PGDATA" status >/dev/null 2>&1; then
        echo "WAYFINDER_TEST_DATABASE_URL=postgresql+psycopg://postgres@127.0.0.1:$PGTEST_PORT/postgres"
        return 0
    fi
    as_postgres "$bin/pg_ctl" -D "$PGDATA" -l "$LOG" -w -t 60 start -o \
        "-k $PGTEST_DIR -p $PGTEST_PORT -c listen_addresses=127.0.0.1 -c fsync=off -c synchronous_commit=off -c full_page_writes=off -c max_connections=200"
    echo "WAYFINDER_TEST_DATABASE_URL=postgresql+psycopg://postgres@127.0.0.1:$PGTEST_PORT/postgres"
}

stop() {
    local bin
    bin=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1 || true)
    if [ -n "$bin" ] && [ -s "$PGDATA/postmaster.pid" ]; then
        as_postgres "$bin/pg_ctl" -D "$PGDATA" -m fast -w -t 60 stop
    fi
    rm -rf "$PGTEST_DIR"
}

status() {
    local bin
    bin=$(pg_bin)
    as_postgres "$bin/pg_ctl" -D "$PGDATA" status
}

case "${1:-}" in
    start) start ;;
    stop) stop ;;
    status) status ;;
    *) echo "usage: $0 start|stop|status" >&2; exit 2 ;;
esac
