#!/usr/bin/env bash
# Farm overhead: the same scene through the farm (one local worker) against
# `tessera render`, both with the same thread count, for two tile sizes.
# Usage: scripts/farm-overhead.sh [SAMPLES] [THREADS]   (after cargo build --release --workspace)
set -euo pipefail
cd "$(dirname "$0")/.."
samples=${1:-256}
threads=${2:-2}
bin=target/release
work=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$work"' EXIT
mkdir -p "$work/scene/ply"
cp scenes/demo/ply/*.ply "$work/scene/ply/"
sed -e "s|<NumSamples>4</NumSamples>|<NumSamples>$samples</NumSamples>|" scenes/demo/showcase.xml > "$work/scene/bench.xml"

now() { date +%s.%N; }
t0=$(now)
"$bin/tessera" render "$work/scene/bench.xml" --out "$work/direct" --threads "$threads" --exr > /dev/null
t1=$(now)
direct=$(echo "$t1 - $t0" | bc -l)
echo "direct render: ${direct} s"

port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
for tile in 0 32; do
  "$bin/tessera-server" --listen "127.0.0.1:$port" --data "$work/data-$tile" --workers 1 --threads "$threads" \
    --tile-size "$tile" > /dev/null 2> "$work/server-$tile.log" &
  server=$!
  sleep 0.5
  t0=$(now)
  out=$("$bin/tessera" submit "$work/scene/bench.xml" --server "http://127.0.0.1:$port" --wait "$work/farm-$tile")
  job=${out%%$'\n'*}
  t1=$(now)
  farm=$(echo "$t1 - $t0" | bc -l)
  tiles=$(curl -s "http://127.0.0.1:$port/api/v1/jobs/$job" | python3 -c 'import json,sys; print(json.load(sys.stdin)["tiles_total"])')
  for n in showcase_front showcase_top; do
    cmp -s "$work/direct/$n.exr" "$work/farm-$tile/$n.exr" || { echo "farm EXR differs for $n" >&2; exit 1; }
  done
  echo "farm, tile size ${tile} (0 = auto): ${farm} s for $tiles tiles; overhead $(echo "($farm - $direct) / $direct * 100" | bc -l | cut -c1-5)%, $(echo "($farm - $direct) / $tiles * 1000" | bc -l | cut -c1-6) ms per tile"
  kill $server; wait $server 2>/dev/null || true
done
