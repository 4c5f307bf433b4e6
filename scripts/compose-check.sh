#!/usr/bin/env bash
# The container image and docker-compose.yml, run for real with podman: builds the
# image from the Dockerfile, starts the server and three workers
# (`--scale worker=3`), submits a course scene from the host, kills a worker container
# and restarts the server container mid-job, then checks that the job still finishes
# and that its EXR is byte-identical to `tessera render` on the host. Cleans up after
# itself (containers, network, volume); the base images and the built image stay, so
# that a second run skips their build.
#
#   scripts/compose-check.sh            # needs root, podman, runc, debootstrap, podman-compose
#
# No image registry need be reachable: the base images are made from Debian's packages
# (debootstrap), passed to the Dockerfile as BUILD_IMAGE and RUN_IMAGE; the build stage
# uses the host's Rust toolchain and crate cache, mounted (cargo runs offline).
# Environment: TESSERA_COURSE_SCENES (default ../shared/scenes/ceng795), TESSERA_CHECK_PORT
# (the host's loopback port the server is published on, default 18080).
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$PWD
work=$repo/target/containers
mkdir -p "$work"
scenes=${TESSERA_COURSE_SCENES:-$repo/../shared/scenes/ceng795}
scene=$scenes/hw1/cornellbox.xml
port=${TESSERA_CHECK_PORT:-18080}
project=tessera-check
t_start=$(date +%s)
say() { printf '[compose-check %4ss] %s\n' "$(($(date +%s) - t_start))" "$*"; }
fail() { say "FAILED: $*"; exit 1; }
for tool in podman runc debootstrap podman-compose cargo; do
  command -v "$tool" >/dev/null || fail "$tool is missing (apt-get install podman runc debootstrap; pip install podman-compose)"
done
[ -f "$scene" ] || fail "$scene is missing (TESSERA_COURSE_SCENES names the course's scenes)"

# podman's defaults fail on hosts like CI's: crun refuses hybrid cgroups (runc does not),
# and its default ulimits exceed the shell's hard limits (setrlimit: not permitted).
nofile=$(ulimit -Hn)
nproc=$(ulimit -Hu)
[ "$nproc" = unlimited ] || [ "$nproc" -gt 32768 ] && nproc=32768
[ "$nofile" = unlimited ] && nofile=1048576
cat >"$work/containers.conf" <<EOF
[containers]
default_ulimits = ["nofile=$nofile:$nofile", "nproc=$nproc:$nproc"]
[engine]
runtime = "runc"
EOF
export CONTAINERS_CONF=$work/containers.conf

# The run image: Debian bookworm, minimal, from its packages.
if ! podman image exists localhost/tessera-run-base:bookworm; then
  say "making the run base image (debootstrap --variant=minbase bookworm)"
  [ -x "$work/rootfs-run/usr/bin/apt-get" ] ||
    debootstrap --variant=minbase bookworm "$work/rootfs-run" http://deb.debian.org/debian >"$work/debootstrap.log"
  tar -C "$work/rootfs-run" -c . | podman import - localhost/tessera-run-base:bookworm >/dev/null
fi
# The build image: the same, with the C toolchain (ring, SQLite) and the host's Rust on
# PATH at /opt/rust (mounted at build time), its crates offline from the mounted cache.
if ! podman image exists localhost/tessera-build-base:bookworm; then
  say "making the build base image (build-essential)"
  podman build -q -t localhost/tessera-build-base:bookworm -f - "$work" >/dev/null <<'EOF'
FROM localhost/tessera-run-base:bookworm
RUN apt-get update && apt-get install -y --no-install-recommends build-essential ca-certificates \
    && rm -rf /var/lib/apt/lists/*
ENV PATH=/opt/rust/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    CARGO_HOME=/usr/local/cargo CARGO_NET_OFFLINE=true
EOF
fi

say "building the image from the Dockerfile"
toolchain=$(rustc --print sysroot)
registry=${CARGO_HOME:-$HOME/.cargo}/registry
# The crates the lock file names, in the host's cache, for the offline build.
cargo fetch --locked -q
t_build=$(date +%s)
podman build -q -t localhost/tessera:latest \
  --build-arg BUILD_IMAGE=localhost/tessera-build-base:bookworm \
  --build-arg RUN_IMAGE=localhost/tessera-run-base:bookworm \
  -v "$toolchain:/opt/rust:ro" -v "$registry:/usr/local/cargo/registry" . >/dev/null
build_s=$(($(date +%s) - t_build))
say "image built in ${build_s} s"

# The compose file as users run it, with a .env of fresh tokens and the server on a
# loopback port of the host.
token=$(openssl rand -hex 32)
cat >"$work/.env" <<EOF
TESSERA_TOKEN=$token
TESSERA_WORKER_TOKEN=$(openssl rand -hex 32)
TESSERA_PUBLISH=127.0.0.1
EOF
sed "s|\"\${TESSERA_PUBLISH:-127.0.0.1}:8080:8080\"|\"\${TESSERA_PUBLISH:-127.0.0.1}:$port:8080\"|; s|image: tessera:latest|image: localhost/tessera:latest|" \
  docker-compose.yml >"$work/docker-compose.yml"
grep -q ":$port:8080" "$work/docker-compose.yml" || fail "docker-compose.yml's port line changed; adapt this script"
compose() { podman-compose --env-file "$work/.env" -p "$project" -f "$work/docker-compose.yml" "$@"; }
cleanup() { compose down -v --remove-orphans >/dev/null 2>&1 || true; }
trap cleanup EXIT
cleanup
say "starting the server and three workers"
compose up -d --no-build --scale worker=3 >"$work/compose-up.log" 2>&1 || { cat "$work/compose-up.log"; fail "compose up"; }

cargo build --release -q -p tessera
tessera=$repo/target/release/tessera
export TESSERA_SERVER=http://127.0.0.1:$port TESSERA_TOKEN=$token
until "$tessera" status >/dev/null 2>&1; do
  [ $(($(date +%s) - t_start)) -lt 3600 ] || fail "the server never answered on $TESSERA_SERVER"
  sleep 0.5
done
workers() { podman ps --format '{{.Names}}' | grep -c "^${project}_worker_" || true; }
[ "$(workers)" = 3 ] || fail "$(workers) worker containers run, not 3"
# The compose file's health check, run by hand: podman runs its timer through systemd,
# which a CI container lacks.
podman healthcheck run "${project}_server_1" >/dev/null 2>&1 || fail "the server container's health check fails"

say "rendering the scene on the host (tessera render --samples 128)"
rm -rf "$work/direct" "$work/farm"
"$tessera" render "$scene" --out "$work/direct" --exr --samples 128 >/dev/null
say "submitting it to the farm in containers"
job=$("$tessera" submit "$scene" --samples 128 --tile-size 16 | head -n 1)
# Mid-job: some tiles stored, not all.
progress() { "$tessera" status "$job" --json | python3 -c 'import json,sys; v=json.load(sys.stdin); print(v["tiles_done"], v["tiles_total"])'; }
until read -r done total < <(progress) && [ "$done" -gt 0 ]; do sleep 0.2; done
[ "$done" -lt "$total" ] || fail "the job finished before the faults ($done of $total tiles); give it more samples"
say "job $job is running ($done of $total tiles): killing a worker container, restarting the server container"
podman kill "${project}_worker_1" >/dev/null
# (podman's complaint that it cannot reach systemd for the health check's timer goes.)
podman restart "${project}_server_1" >/dev/null 2>&1 || fail "podman restart of the server container"
"$tessera" fetch "$job" --wait --out "$work/farm" >/dev/null || fail "the job did not finish after the kill and the restart"
for exr in "$work"/direct/*.exr; do
  cmp -s "$exr" "$work/farm/$(basename "$exr")" || fail "$(basename "$exr") differs between the farm and tessera render"
done
say "PASSED: $(ls "$work"/direct/*.exr | wc -l) EXR byte-identical to tessera render, after a worker kill and a server restart (build ${build_s} s, total $(($(date +%s) - t_start)) s)"
