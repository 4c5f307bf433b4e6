#!/usr/bin/env bash
# Farm overhead: the same scene through the farm (one local worker) against
# `tessera render`, both with the same thread count, for two tile sizes. The three runs
# alternate for ROUNDS rounds, and the figures are medians of per-round ratios (this
# machine is shared: single runs vary by ±15%). CPU seconds are the server's and the
# worker's (user + system), beside the direct render's.
# With TARGET, the path-traced demo box rendered to that target error instead, both ways
# (`--target-error`), and the farm with its own tiles only (an adaptive image's tiles are
# its rounds' runs).
# Usage: scripts/farm-overhead.sh [SAMPLES] [THREADS] [ROUNDS] [TARGET]   (after cargo build --release --workspace)
set -euo pipefail
cd "$(dirname "$0")/.."
samples=${1:-256}
threads=${2:-2}
rounds=${3:-5}
target=${4:-}
bin=target/release
work=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$work"' EXIT
mkdir -p "$work/scene/ply"
if [ -n "$target" ]; then
  cp scenes/demo/path_cornell.xml "$work/scene/bench.xml"
  images=(path_cornell)
  adaptive=(--target-error "$target")
else
  cp scenes/demo/ply/*.ply "$work/scene/ply/"
  sed -e "s|<NumSamples>4</NumSamples>|<NumSamples>$samples</NumSamples>|" scenes/demo/showcase.xml > "$work/scene/bench.xml"
  images=(showcase_front showcase_top)
  adaptive=()
fi
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')

now() { date +%s.%N; }
# CPU seconds (user + system) of a process, from /proc.
cpu() { awk -v hz="$(getconf CLK_TCK)" '{ printf "%.2f", ($14 + $15) / hz }' "/proc/$1/stat"; }

# farm TILE -> "seconds cpu-seconds tiles"
farm() {
  rm -rf "$work/data" "$work/farm"
  "$bin/tessera-server" --listen "127.0.0.1:$port" --data "$work/data" --workers 1 --threads "$threads" \
    --tile-size "$1" > /dev/null 2> "$work/server.log" &
  local server=$! worker
  sleep 0.5
  worker=$(pgrep -P "$server")
  local t0 t1 out job tiles used
  t0=$(now)
  out=$("$bin/tessera" submit "$work/scene/bench.xml" --server "http://127.0.0.1:$port" "${adaptive[@]}" --wait "$work/farm")
  t1=$(now)
  job=${out%%$'\n'*}
  tiles=$(curl -s "http://127.0.0.1:$port/api/v1/jobs/$job" | python3 -c 'import json,sys; print(json.load(sys.stdin)["tiles_total"])')
  used=$(echo "$(cpu "$server") + $(cpu "$worker")" | bc -l)
  for n in "${images[@]}"; do
    cmp -s "$work/direct/$n.exr" "$work/farm/$n.exr" || { echo "farm EXR differs for $n" >&2; exit 1; }
  done
  kill "$server"; wait "$server" 2>/dev/null || true
  echo "$(echo "$t1 - $t0" | bc -l) $used $tiles"
}

ratios_auto=() ratios_32=()
for r in $(seq 1 "$rounds"); do
  /usr/bin/time -f '%e %U %S' -o "$work/time" \
    "$bin/tessera" render "$work/scene/bench.xml" --out "$work/direct" --threads "$threads" --exr "${adaptive[@]}" > /dev/null
  read -r direct du ds < "$work/time"
  dc=$(echo "$du + $ds" | bc -l)
  read -r fa ca ta < <(farm 0)
  if [ -n "$target" ]; then
    ratios_auto+=("$(echo "$fa / $direct" | bc -l)")
    printf 'round %d: direct %.2f s, %.1f CPU s; farm (%d tiles) %.2f s, %.1f CPU s\n' "$r" "$direct" "$dc" "$ta" "$fa" "$ca"
    continue
  fi
  read -r f32 c32 t32 < <(farm 32)
  ratios_auto+=("$(echo "$fa / $direct" | bc -l)")
  ratios_32+=("$(echo "$f32 / $direct" | bc -l)")
  printf 'round %d: direct %.2f s, %.1f CPU s; farm auto tiles (%d) %.2f s, %.1f CPU s; 32 px (%d) %.2f s, %.1f CPU s\n' \
"$r" "$direct" "$dc" "$ta" "$fa" "$ca" "$t32" "$f32" "$c32"
done
median() { printf '%s\n' "$@" | sort -g | awk '{ a[NR] = $1 } END { print (NR % 2) ? a[(NR + 1) / 2] : (a[NR / 2] + a[NR / 2 + 1]) / 2 }'; }
if [ -n "$target" ]; then
  printf 'median farm/direct over %d rounds, target error %s: %.3f\n' "$rounds" "$target" "$(median "${ratios_auto[@]}")"
  exit 0
fi
printf 'median farm/direct over %d rounds: auto tiles %.3f, 32 px tiles %.3f\n' "$rounds" \
  "$(median "${ratios_auto[@]}")" "$(median "${ratios_32[@]}")"
