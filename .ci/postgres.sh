# Sourced by .ci/run: a throw-away PostgreSQL server for tests/test_tuning.py (two tuning
# workers share one Optuna study in it). pg_start installs the server if it is missing
# (apt-get, as root on Debian), starts a cluster in a temporary directory on 127.0.0.1 on a
# free port, creates a database and exports TUNE_TEST_POSTGRES_URL; pg_stop stops it and
# removes the directory. Neither ever fails the run: where something is missing it says why,
# exports nothing, and the test skips with that reason.

PG_TMP=""
PG_BIN=""

_pg_say() { echo "[ci postgres] $*" >&2; }

_pg_find_bin() {
  local d
  for d in $(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V -r); do
    if [ -x "$d/initdb" ] && [ -x "$d/pg_ctl" ]; then PG_BIN="$d"; return 0; fi
  done
  if command -v initdb >/dev/null 2>&1 && command -v pg_ctl >/dev/null 2>&1; then
    PG_BIN="$(dirname "$(command -v initdb)")"; return 0
  fi
  return 1
}

# run a command as the server's owner: the postgres user when we are root (initdb refuses root)
_pg_as_owner() {
  if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi
}

pg_start() {
  if ! _pg_find_bin; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
      _pg_say "no PostgreSQL server binaries; installing the Debian package postgresql"
      if ! { DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null \
             && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null; }; then
        _pg_say "apt-get install postgresql failed; the PostgreSQL tuning test will skip"
        return 0
      fi
    else
      _pg_say "no PostgreSQL server binaries and no apt-get as root; the PostgreSQL tuning test will skip"
      return 0
    fi
    _pg_find_bin || { _pg_say "postgresql installed but no initdb found; the test will skip"; return 0; }
  fi
  if [ "$(id -u)" = 0 ] && ! id postgres >/dev/null 2>&1; then
    _pg_say "running as root and there is no postgres user to own the cluster; the test will skip"
    return 0
  fi
  local port
  port="$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')" \
    || { _pg_say "no free port found; the test will skip"; return 0; }
  PG_TMP="$(mktemp -d /tmp/ci-postgres.XXXXXX)" || { _pg_say "no temporary directory; the test will skip"; PG_TMP=""; return 0; }
  [ "$(id -u)" = 0 ] && chown postgres "$PG_TMP"
  if ! _pg_as_owner "$PG_BIN/initdb" -D "$PG_TMP/data" -U tune -A trust -E UTF8 >"$PG_TMP/initdb.log" 2>&1; then
    _pg_say "initdb failed (log below); the test will skip"; cat "$PG_TMP/initdb.log" >&2; pg_stop; return 0
  fi
  if ! _pg_as_owner "$PG_BIN/pg_ctl" -D "$PG_TMP/data" -l "$PG_TMP/server.log" -w -t 60 \
       -o "-c listen_addresses=127.0.0.1 -p $port -k $PG_TMP -c max_connections=50" start >/dev/null; then
    _pg_say "the server did not start (log below); the test will skip"; cat "$PG_TMP/server.log" >&2; pg_stop; return 0
  fi
  if ! _pg_as_owner "$PG_BIN/createdb" -h 127.0.0.1 -p "$port" -U tune tune_test; then
    _pg_say "createdb failed; the test will skip"; pg_stop; return 0
  fi
  export TUNE_TEST_POSTGRES_URL="postgresql://tune@127.0.0.1:$port/tune_test"
  _pg_say "PostgreSQL $("$PG_BIN/pg_ctl" --version | awk '{print $3}') on 127.0.0.1:$port ($PG_TMP): $TUNE_TEST_POSTGRES_URL"
}

pg_stop() {
  if [ -n "$PG_TMP" ] && [ -d "$PG_TMP" ]; then
    if [ -f "$PG_TMP/data/postmaster.pid" ]; then
      _pg_as_owner "$PG_BIN/pg_ctl" -D "$PG_TMP/data" -m fast -w stop >/dev/null 2>&1 || true
    fi
    rm -rf "$PG_TMP"
  fi
  PG_TMP=""
  unset TUNE_TEST_POSTGRES_URL
}
