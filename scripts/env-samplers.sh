#!/usr/bin/env bash
# Speed against error for the environment-light samplers: each scene rendered at 1, 4,
# 16, 64 and 256 samples per pixel with the uniform, cosine and importance samplers,
# timed, and compared with a converged reference (importance sampling, REF_SPP samples)
# by relative MSE in linear HDR. Writes a CSV and a Markdown table on stdout.
# Plots (with matplotlib): docs/plots/env-samplers-SCENE.png.
# Usage: scripts/env-samplers.sh [SCALE] [REF_SPP]   (after cargo build --release)
set -euo pipefail
cd "$(dirname "$0")/.."
scale=${1:-0.2}
ref_spp=${2:-4096}
bin=target/release/tessera
cc0=$(cd ../shared/scenes/ceng795/2019/hw5/inputs/cc0 && pwd)
envmaps=$(cd ../shared/envmaps && pwd)
work=${WORK:-$(mktemp -d)}
mkdir -p "$work"

# scene name | source XML | environment map
scenes=(
  "sphere_sunset|$cc0/sphere_env_light.xml|$envmaps/sunset_latlong.exr"
  "sphere_city|$cc0/sphere_env_light.xml|$envmaps/city_latlong.exr"
  "head_sunset|$cc0/head_env_light.xml|$envmaps/sunset_latlong.exr"
)

variant() { # name src map sampler spp -> xml path
  local out="$work/$1-$4-$5.xml"
  sed -e "s|<SphericalDirectionalLight id=\"1\">|<SphericalDirectionalLight id=\"1\" sampler=\"$4\">|" \
      -e "s|<Image id=\"1\">[^<]*</Image>|<Image id=\"1\">$3</Image>|" \
      -e "s|<NumSamples>[0-9]*</NumSamples>|<NumSamples>$5</NumSamples>|" \
      -e "s|<ImageName>[^<]*</ImageName>|<ImageName>$1-$4-$5.exr</ImageName>|" \
      -e "s|plyFile=\"|plyFile=\"$cc0/|" "$2" > "$out"
  echo "$out"
}
seconds() { sed -n 's/.*rendered in \([0-9.]*\) s.*/\1/p'; }

echo "scene,sampler,spp,seconds,relative_mse" > "$work/env-samplers.csv"
for entry in "${scenes[@]}"; do
  IFS='|' read -r name src map <<< "$entry"
  ref="$work/$name-importance-$ref_spp.exr"
  [ -f "$ref" ] || "$bin" render "$(variant "$name" "$src" "$map" importance "$ref_spp")" --out "$work" --scale "$scale" --seed 1 > /dev/null
  for sampler in uniform cosine importance; do
    for spp in 1 4 16 64 256; do
      t=$("$bin" render "$(variant "$name" "$src" "$map" "$sampler" "$spp")" --out "$work" --scale "$scale" | seconds)
      mse=$("$bin" compare "$work/$name-$sampler-$spp.exr" "$ref" | sed -n 's/.*relative MSE \([^,]*\),.*/\1/p')
      echo "$name,$sampler,$spp,$t,$mse" >> "$work/env-samplers.csv"
    done
  done
done
cat "$work/env-samplers.csv"
python3 - "$work/env-samplers.csv" "$ref_spp" <<'PY'
import csv, math, sys
rows = list(csv.DictReader(open(sys.argv[1])))
print()
print(f"| scene | sampler | spp | time (s) | relative MSE vs importance@{sys.argv[2]} |")
print("|---|---|---|---|---|")
for r in rows:
    print(f"| {r['scene']} | {r['sampler']} | {r['spp']} | {float(r['seconds']):.3f} | {float(r['relative_mse']):.3e} |")
print()
print("| scene | uniform@256 error | its time (s) | importance time to that error (s) | ratio |")
print("|---|---|---|---|---|")
for scene in dict.fromkeys(r['scene'] for r in rows):
    u = [r for r in rows if r['scene'] == scene and r['sampler'] == 'uniform' and r['spp'] == '256'][0]
    target, tu = float(u['relative_mse']), float(u['seconds'])
    imp = [(float(r['seconds']), float(r['relative_mse'])) for r in rows if r['scene'] == scene and r['sampler'] == 'importance']
    t_hit = None
    for (t0, e0), (t1, e1) in zip(imp, imp[1:]):
        if e0 >= target >= e1 and e0 > 0 and e1 > 0:
            # log-log interpolation between the two ladder points around the target
            f = (math.log(target) - math.log(e0)) / (math.log(e1) - math.log(e0))
            t_hit = math.exp(math.log(t0) + f * (math.log(t1) - math.log(t0)))
            break
    if t_hit is None and imp[0][1] <= target:
        t_hit = imp[0][0]
    ratio = f"{t_hit / tu:.3f}" if t_hit else "not reached"
    print(f"| {scene} | {target:.3e} | {tu:.3f} | {t_hit if t_hit is None else round(t_hit, 3)} | {ratio} |")
try:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    for scene in dict.fromkeys(r['scene'] for r in rows):
        plt.figure(figsize=(5, 4))
        for s in ("uniform", "cosine", "importance"):
            pts = [(float(r['seconds']), float(r['relative_mse'])) for r in rows if r['scene'] == scene and r['sampler'] == s]
            plt.loglog([p[0] for p in pts], [p[1] for p in pts], marker="o", label=s)
        plt.xlabel("render time (s)"); plt.ylabel("relative MSE"); plt.title(scene); plt.legend(); plt.grid(True, which="both", alpha=.3)
        plt.savefig(f"docs/plots/env-samplers-{scene}.png", dpi=100, bbox_inches="tight")
except ImportError:
    print("\n(matplotlib is not installed: no plots)")
PY
