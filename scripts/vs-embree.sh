#!/usr/bin/env bash
# Closest-hit camera rays on one thread, ours against Embree's, on the same triangles and
# rays, alternated in rounds so that the machine's drift falls on both alike.
#
# Usage: scripts/vs-embree.sh ROUNDS SCENE.xml...
#
# Needs a release build (target/release/tessera) and a Python with `embreex` and numpy
# (`python3 -m venv /tmp/emb && /tmp/emb/bin/pip install embreex numpy`; set PYTHON to
# that interpreter). Exports each scene's triangles and primary rays under target/emb,
# then per round runs `scripts/embree-rays.py` (best of 10) and `tessera bench --rays
# --reps 10` (its one-thread primary column) and prints both; at the end, per scene, the
# medians and the median and range of ours / Embree.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=$1
shift
python=${PYTHON:-python3}
bin=target/release/tessera
mkdir -p target/emb
results=$(mktemp)
for scene in "$@"; do
  name=$(basename "$scene" .xml)
  "$bin" export "$scene" --ply "target/emb/$name.ply" --rays "target/emb/$name.rays" >/dev/null
done
for _ in $(seq "$rounds"); do
  for scene in "$@"; do
    name=$(basename "$scene" .xml)
    embree=$("$python" scripts/embree-rays.py "target/emb/$name.ply" "target/emb/$name.rays" 10 |
      sed 's/.* \([0-9.]*\) M rays.*/\1/')
    ours=$("$bin" bench --rays --reps 10 "$scene" 2>/dev/null | grep '^|.*xml' | cut -d'|' -f6 | tr -d ' ')
    echo "$name $ours $embree" | tee -a "$results"
  done
done
python3 - "$results" <<'EOF'
import collections, statistics, sys
runs = collections.defaultdict(list)
for line in open(sys.argv[1]):
    name, ours, embree = line.split()
    runs[name].append((float(ours), float(embree)))
for name, v in runs.items():
    r = [a / b for a, b in v]
    print(f"{name}: ours {statistics.median(a for a, _ in v):.2f}, Embree {statistics.median(b for _, b in v):.2f} "
          f"M rays/s; ours/Embree median {statistics.median(r):.2f} (range {min(r):.2f}-{max(r):.2f}, {len(r)} rounds)")
EOF
rm -f "$results"
