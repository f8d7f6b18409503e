#!/usr/bin/env bash
# docker-compose.yml on a real engine: podman (Debian's), driven by Docker Compose v2.
#
#   bash scripts/compose-e2e.sh
#
# For a machine like the project's (Debian 12, root, no Docker engine, no registry images):
#  1. installs podman, runc and debootstrap from the distribution (apt);
#  2. applies the limits this kind of sandbox needs: runc instead of crun (crun fails on its cgroup
#     set-up) and explicit nofile/nproc ulimits (containers lack CAP_SYS_RESOURCE);
#  3. makes a base image with debootstrap (python3.11 + venv), cached under $CACHE;
#  4. builds the project's Dockerfile on it (BASE_IMAGE build argument; torch from /opt/wheels);
#  5. runs `docker compose up` (Compose v2: the binary bundled in PyPI's compose-go, not its
#     wrapper, which exits 0 whatever happens) against `podman system service`'s socket for
#     $RUN_S seconds, stops it (the nodes get SIGTERM and stop_grace_period to write summaries);
#  6. checks the vehicle's run folder: frames delivered, CPMs that decode, the three summaries;
#  7. cleans up (containers, network, service, run folder) and prints each step's duration.
#
# Environment: VENV (default .venv, made by scripts/setup.sh), CACHE (default /var/cache/bevsplit-compose), RUN_S (default 60), COMPOSE (the
# compose binary; default: the one bundled in .venv's compose-go).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
VENV=${VENV:-.venv}
CACHE=${CACHE:-/var/cache/bevsplit-compose}
RUN_S=${RUN_S:-60}
BASE_TAG=localhost/bevsplit-base:bookworm-py311
BASE_TAR=base-bookworm-py311.tar  # python3.11 with venv and headers (pyzmq is built in the image)
T_ALL=$(date +%s)
step() { STEP=$1; T0=$(date +%s); echo "== $STEP"; }
done_step() { echo "== $STEP: $(($(date +%s) - T0)) s"; }
die() { echo "compose-e2e: $*" >&2; exit 1; }

[ "$(id -u)" -eq 0 ] || die "needs root (apt-get, podman's rootful socket, debootstrap)"
[ -x "$VENV/bin/python" ] || die "$VENV not found: run scripts/setup.sh first"

step "install podman, runc, debootstrap (apt)"
if ! command -v podman >/dev/null || ! command -v runc >/dev/null || ! command -v debootstrap >/dev/null \
  || [ ! -x /usr/lib/podman/netavark ] || [ ! -x /usr/lib/podman/aardvark-dns ]; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
    podman runc debootstrap netavark aardvark-dns containernetworking-plugins \
    fuse-overlayfs uidmap iptables >/dev/null
fi
podman --version
done_step

step "container limits for this sandbox (runc; nofile/nproc ulimits)"
mkdir -p /etc/containers/containers.conf.d
# Limits a container may set here (runc refuses the host's own nproc, 96352 on these machines,
# with EPERM; 4096 processes and 4096 files are ample for one node).
cat >/etc/containers/containers.conf.d/50-bevsplit-e2e.conf <<EOF
# scripts/compose-e2e.sh: crun fails on this sandbox's cgroup set-up, and containers cannot raise
# their limits (no CAP_SYS_RESOURCE), so they get explicit ones.
# netavark with aardvark-dns: the compose services find each other by name.
[engine]
runtime = "runc"
[network]
network_backend = "netavark"
[containers]
default_ulimits = ["nofile=4096:4096", "nproc=4096:4096"]
EOF
done_step

COMPOSE=${COMPOSE:-$("$VENV/bin/python" -c 'import compose, pathlib; print(pathlib.Path(compose.__file__).parent / "docker-compose")' 2>/dev/null || true)}
if [ -z "$COMPOSE" ] || [ ! -x "$COMPOSE" ]; then
  "$VENV/bin/python" -m pip install -q "compose-go==2.40.3"
  COMPOSE=$("$VENV/bin/python" -c 'import compose, pathlib; print(pathlib.Path(compose.__file__).parent / "docker-compose")')
fi
"$COMPOSE" version

step "base image (debootstrap bookworm + python3.11, cached in $CACHE)"
mkdir -p "$CACHE"
if ! podman image exists "$BASE_TAG"; then
  if [ ! -f "$CACHE/$BASE_TAR" ]; then
    ROOTFS=$(mktemp -d /tmp/bevsplit-rootfs.XXXXXX)
    debootstrap --variant=minbase \
      --include=python3.11,python3.11-venv,python3.11-dev,python3-venv,python-is-python3,ca-certificates \
      bookworm "$ROOTFS" http://deb.debian.org/debian >"$CACHE/debootstrap.log" 2>&1 \
      || { tail -n 20 "$CACHE/debootstrap.log" >&2; rm -rf "$ROOTFS"; die "debootstrap failed"; }
    cat >"$ROOTFS/etc/apt/sources.list" <<'EOF'
deb http://deb.debian.org/debian bookworm main
deb http://deb.debian.org/debian bookworm-updates main
deb http://deb.debian.org/debian-security bookworm-security main
EOF
    rm -rf "$ROOTFS/var/cache/apt/archives/"*.deb "$ROOTFS/var/lib/apt/lists/"*
    tar -C "$ROOTFS" -cf "$CACHE/$BASE_TAR" .
    rm -rf "$ROOTFS"
  fi
  podman import --change 'CMD ["/bin/bash"]' "$CACHE/$BASE_TAR" "$BASE_TAG" >/dev/null
fi
done_step

step "build the project's Dockerfile on it (podman build)"
# Host networking for apt and pip in the build; torch's CPU wheel from /opt/wheels when present.
# The host's CA bundle, for pip where the registry is reached through a TLS-inspecting proxy.
WHEEL_ARGS=(--volume /etc/ssl/certs/ca-certificates.crt:/etc/ssl/certs/host-ca.crt:ro
            --build-arg PIP_CERT=/etc/ssl/certs/host-ca.crt)
if [ -d /opt/wheels ]; then
  WHEEL_ARGS+=(--volume /opt/wheels:/opt/wheels:ro --build-arg PIP_FIND_LINKS=/opt/wheels)
fi
podman build --network host --ulimit nofile=4096:4096 --ulimit nproc=4096:4096 \
  --build-arg BASE_IMAGE="$BASE_TAG" "${WHEEL_ARGS[@]}" \
  -t localhost/bevsplit:latest -t bevsplit:latest -f Dockerfile . >"$CACHE/build.log" 2>&1 \
  || { tail -n 40 "$CACHE/build.log" >&2; die "podman build failed (log: $CACHE/build.log)"; }
done_step

SOCK=/run/podman/podman.sock
WORK=$(mktemp -d /tmp/bevsplit-compose.XXXXXX)
SERVICE_PID=""
cleanup() {
  set +e
  if [ -n "$SERVICE_PID" ]; then
    DOCKER_HOST=unix://$SOCK "$COMPOSE" -p bevsplit-e2e --project-directory "$WORK" \
      -f "$WORK/docker-compose.yml" down --remove-orphans >/dev/null 2>&1
    kill "$SERVICE_PID" 2>/dev/null; wait "$SERVICE_PID" 2>/dev/null
  fi
  rm -rf "$WORK"
}
trap cleanup EXIT

step "podman system service + docker compose up ($RUN_S s)"
mkdir -p /run/podman
podman system service --time=0 "unix://$SOCK" >"$CACHE/service.log" 2>&1 &
SERVICE_PID=$!
for _ in $(seq 50); do [ -S "$SOCK" ] && break; sleep 0.2; done
[ -S "$SOCK" ] || die "podman system service did not open $SOCK"
export DOCKER_HOST=unix://$SOCK
# The compose file as it is, in a scratch project folder with its keys and runs.
cp docker-compose.yml "$WORK/"
"$VENV/bin/python" -m bevsplit.cli keys generate --vehicles 1 --out "$WORK/keys/keys.json" >/dev/null
mkdir -p "$WORK/runs"
chmod -R a+rwX "$WORK/runs"
DC=("$COMPOSE" -p bevsplit-e2e --project-directory "$WORK" -f "$WORK/docker-compose.yml")
"${DC[@]}" up --no-build -d
sleep "$RUN_S"
"${DC[@]}" ps -a
"${DC[@]}" stop
"${DC[@]}" logs --no-color >"$CACHE/compose.log" 2>&1 || true
done_step

step "check the vehicle's run folder"
"$VENV/bin/python" - "$WORK/runs" <<'EOF'
import json
import sys
from pathlib import Path

runs = Path(sys.argv[1])
summary = json.loads((runs / "vehicle" / "summary.json").read_text())
rows = [json.loads(x) for x in (runs / "vehicle" / "telemetry.jsonl").read_text().splitlines() if x]
decoded = [r for r in rows if r.get("cpm_decoded")]
print(f"vehicle: {summary['frames']} frames, {summary['delivered']} delivered, "
      f"{len(decoded)} with a CPM that decodes")
assert summary["delivered"] > 0 and decoded, "no frame delivered with a CPM that decodes"
assert all(r["cpm_objects"] == r["objects"] for r in decoded), "a CPM lost objects"
for name in ("cloud.json", "link.json"):
    node = json.loads((runs / name).read_text())
    print(f"{name}: written ({len(node)} keys)")
EOF
done_step
echo "== compose-e2e: passed in $(($(date +%s) - T_ALL)) s"
