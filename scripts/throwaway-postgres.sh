#!/usr/bin/env bash
# Starts a throw-away PostgreSQL for the tests: a new cluster in a temporary folder,
# listening on a loopback port only, trusting local connections (nothing else can reach
# it). Prints the base URL (`postgres://tessera@127.0.0.1:PORT`) on stdout; the tests
# make a database of their own under it. It speaks TLS too, with a certificate for
# 127.0.0.1 from a CA of its own at DIR/ca.crt (what `sslrootcert` names in the tests of
# TLS to the store); connections without TLS stay allowed.
#
#   url=$(scripts/throwaway-postgres.sh start DIR)   # DIR must not exist yet
#   scripts/throwaway-postgres.sh stop DIR
#
# PostgreSQL's initdb refuses to run as root, so as root the cluster belongs to the
# `postgres` user (Debian's package creates it).
set -euo pipefail

bin=${PG_BIN:-$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1)}
[ -x "$bin/initdb" ] || { echo "no PostgreSQL server found (install postgresql, or set PG_BIN)" >&2; exit 1; }

as_owner() {
  if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi
}

case "${1:-}" in
  start)
    dir=${2:?start DIR}
    mkdir -p "$dir"
    [ "$(id -u)" = 0 ] && chown postgres: "$dir"
    as_owner "$bin/initdb" -D "$dir/data" -U tessera --auth=trust --no-sync -E UTF8 >"$dir/initdb.log" 2>&1 ||
      { cat "$dir/initdb.log" >&2; exit 1; }
    # A CA of its own (DIR/ca.crt) and the server's certificate for 127.0.0.1, signed by
    # it (a self-signed CA certificate is refused as a server's own).
    {
      as_owner openssl req -x509 -newkey rsa:2048 -nodes -days 2 -subj "/CN=tessera test CA" \
        -keyout "$dir/ca.key" -out "$dir/ca.crt" &&
        as_owner openssl req -newkey rsa:2048 -nodes -subj /CN=127.0.0.1 \
          -keyout "$dir/server.key" -out "$dir/server.csr" &&
        printf 'subjectAltName=IP:127.0.0.1\nbasicConstraints=CA:FALSE\n' >"$dir/server.ext" &&
        as_owner openssl x509 -req -in "$dir/server.csr" -CA "$dir/ca.crt" -CAkey "$dir/ca.key" \
          -CAcreateserial -days 2 -extfile "$dir/server.ext" -out "$dir/server.crt"
    } >"$dir/openssl.log" 2>&1 || { cat "$dir/openssl.log" >&2; exit 1; }
    chmod 600 "$dir/server.key"
    port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
    # fsync stays on: the durability the store claims is PostgreSQL's own.
    as_owner "$bin/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w -t 60 \
      -o "-c listen_addresses=127.0.0.1 -p $port -k $dir -c max_connections=300 \
        -c ssl=on -c ssl_cert_file=$dir/server.crt -c ssl_key_file=$dir/server.key" start >/dev/null ||
      { cat "$dir/server.log" >&2; exit 1; }
    echo "postgres://tessera@127.0.0.1:$port"
    ;;
  stop)
    dir=${2:?stop DIR}
    [ -d "$dir/data" ] && as_owner "$bin/pg_ctl" -D "$dir/data" -m fast -w stop >/dev/null || true
    rm -rf "$dir"
    ;;
  *)
    echo "usage: $0 start|stop DIR" >&2
    exit 2
    ;;
esac
