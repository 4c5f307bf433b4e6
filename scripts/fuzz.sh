#!/usr/bin/env bash
# Runs each fuzz target for SECONDS (default 600), seeded with the shared course scenes
# (XML and PLY files) and archives of our demo scenes. Corpora and findings stay under
# server/fuzz/ (ignored by git); a finding is fixed and kept as a regression test.
#   scripts/fuzz.sh [SECONDS] [TARGET...]
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:-600}
shift || true
targets=${*:-scene_xml ply archive exr results}
shared=../shared/scenes/ceng795
corpus=server/fuzz/corpus
mkdir -p "$corpus/scene_xml" "$corpus/ply" "$corpus/archive" "$corpus/exr" "$corpus/results"
# Seeds: small files only (libFuzzer's default limit is 4 KiB an input; larger seeds
# are truncated, still a useful start).
find "$shared" scenes -name '*.xml' -size -64k -exec cp -n {} "$corpus/scene_xml/" \; 2>/dev/null || true
find "$shared" scenes -name '*.ply' -size -64k -exec cp -n {} "$corpus/ply/" \; 2>/dev/null || true
find "$shared" ../shared/envmaps -name '*.exr' -size -64k -exec cp -n {} "$corpus/exr/" \; 2>/dev/null || true
tmp=$(mktemp -d)
cp scenes/demo/showcase.xml "$tmp/"
mkdir -p "$tmp/ply" && cp scenes/demo/ply/*.ply "$tmp/ply/"
(cd "$tmp" && tar cf a.tar showcase.xml ply && gzip -k a.tar && python3 -c "
import zipfile
with zipfile.ZipFile('a.zip', 'w', zipfile.ZIP_DEFLATED) as z:
    z.write('showcase.xml'); z.write('ply/box.ply')")
# The target reads the first byte as the kind: 0 zip, 1 tar, 2 tar.gz.
{ printf '\x00'; cat "$tmp/a.zip"; } > "$corpus/archive/seed-zip"
{ printf '\x01'; cat "$tmp/a.tar"; } > "$corpus/archive/seed-tar"
{ printf '\x02'; cat "$tmp/a.tar.gz"; } > "$corpus/archive/seed-tgz"
# An EXR of the demo at a few pixels, and a batch of two results (the framing of
# `wire::encode_results`: job id length, tile, pixel bytes, render time, as LE u32s).
cargo run --release -q -p tessera -- render scenes/demo/showcase.xml --camera top --scale 0.03 --exr --out "$tmp" > /dev/null
cp "$tmp/showcase_top.exr" "$corpus/exr/seed.exr"
python3 -c "
import struct, sys
rec = lambda job, tile, px: struct.pack('<4I', len(job), tile, len(px), 7) + job + px
px = struct.pack('<12f', *([0.5] * 12))
sys.stdout.buffer.write(rec(b'j1-0123456789', 0, px) + rec(b'j1-0123456789', 3, px))" > "$corpus/results/seed"
rm -rf "$tmp"
cd server/fuzz
for t in $targets; do
  mkdir -p "artifacts/$t"
  echo "== $t for ${secs}s"
  # A finding stops the run of that target (its input is in artifacts/); the others go on.
  if cargo +nightly fuzz run "$t" "corpus/$t" -- -max_total_time="$secs" -rss_limit_mb=2048 -max_len=65536 \
    -artifact_prefix="artifacts/$t/" > "artifacts/$t/log" 2>&1; then
    echo "$t: no finding; $(grep -E '^Done|stat::number_of_executed_units' "artifacts/$t/log" | tail -n 1)"
  else
    echo "$t: FINDING, see server/fuzz/artifacts/$t/"
    grep -E "panicked at|ERROR: libFuzzer|SUMMARY" "artifacts/$t/log" | head -n 5
  fi
done
