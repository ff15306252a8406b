#!/usr/bin/env bash
# The Docker engine and the base images that `make test-deploy` needs, on a machine without a
# container registry (docs/deploy.md, "Without a registry").
#
#   scripts/deploy-env.sh up     install what is missing (docker.io, a Compose, debootstrap), start
#                                dockerd if no engine answers, and build the Debian bookworm base
#                                images once (kept in the engine's store for later runs)
#   scripts/deploy-env.sh down   stop the dockerd that `up` started (an engine that was running
#                                before is left alone); images and the store are kept
#
# The base images, when `python:3.11-slim` cannot be pulled:
#   rlhf-debian:bookworm        `debootstrap --variant=minbase` of Debian bookworm with python3,
#                               imported with `docker import`
#   rlhf-python:3.11-bookworm   that, with a virtual environment on PATH (`python`, `pip`), as
#                               python:3.11-slim has (deploy/python-base.Dockerfile)
set -euo pipefail

STATE=${RLHF_DEPLOY_STATE:-/var/tmp/rlhf-deploy}
MIRROR=${RLHF_DEBIAN_MIRROR:-http://deb.debian.org/debian}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$STATE"

say() { echo "[deploy-env] $*" >&2; }

need_root() {
    if [ "$(id -u)" != 0 ]; then
        say "installing the Docker engine and starting it needs root"
        exit 1
    fi
}

install_missing() {
    local missing=()
    command -v dockerd >/dev/null || missing+=(docker.io)
    command -v debootstrap >/dev/null || missing+=(debootstrap)
    if [ ${#missing[@]} -gt 0 ]; then
        need_root
        say "installing ${missing[*]}"
        apt-get update -qq
        # policy-rc.d: the package's own service start is not wanted (there is no init here)
        printf '#!/bin/sh\nexit 101\n' > /usr/sbin/policy-rc.d && chmod +x /usr/sbin/policy-rc.d
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
        rm -f /usr/sbin/policy-rc.d
    fi
    docker compose version >/dev/null 2>&1 || install_compose
}

# Compose v2 (the `docker compose` plugin): bookworm has only the old Python docker-compose 1.29,
# which cannot reset a list in an override file (the test's override drops `api`'s published
# port for the host network). Debian trixie's docker-compose 2.26 is one static Go binary that
# needs libc6 >= 2.34 (bookworm has 2.36): fetched with apt through a source list of its own,
# so the machine's own apt sources are not touched.
install_compose() {
    need_root
    local apt="$STATE/apt"
    mkdir -p "$apt/lists/partial" "$apt/cache/archives/partial"
    echo "deb ${MIRROR} trixie main" > "$apt/trixie.list"
    local opts=(-o "Dir::Etc::SourceList=$apt/trixie.list" -o Dir::Etc::SourceParts=/dev/null
                -o "Dir::State::Lists=$apt/lists" -o "Dir::Cache=$apt/cache")
    say "installing Debian trixie's docker-compose (Compose v2)"
    apt-get "${opts[@]}" update -qq
    rm -f "$apt"/docker-compose_*.deb
    (cd "$apt" && apt-get "${opts[@]}" download docker-compose 2>/dev/null)
    if dpkg -s docker-compose >/dev/null 2>&1; then
        DEBIAN_FRONTEND=noninteractive apt-get remove -y -qq docker-compose >/dev/null
    fi
    dpkg -i "$apt"/docker-compose_*.deb >/dev/null
    docker compose version >/dev/null
}

start_engine() {
    if docker info >/dev/null 2>&1; then
        return
    fi
    need_root
    say "starting dockerd (vfs storage, no iptables; log: $STATE/dockerd.log)"
    # vfs: works on any filesystem, overlay mounts included; --iptables=false: this machine's
    # containers use the host network only, so no NAT rules are needed.
    setsid dockerd --storage-driver=vfs --iptables=false --pidfile "$STATE/dockerd.pid" \
        > "$STATE/dockerd.log" 2>&1 < /dev/null &
    echo started > "$STATE/dockerd.started"
    for _ in $(seq 1 60); do
        docker info >/dev/null 2>&1 && return
        sleep 1
    done
    say "dockerd did not answer within 60 s; see $STATE/dockerd.log"
    exit 1
}

can_pull() {
    timeout 60 docker pull -q "$1" >/dev/null 2>&1
}

build_bases() {
    if docker image inspect rlhf-python:3.11-bookworm >/dev/null 2>&1; then
        return
    fi
    if ! docker image inspect rlhf-debian:bookworm >/dev/null 2>&1; then
        need_root
        local rootfs="$STATE/rootfs"
        rm -rf "$rootfs"
        say "debootstrap bookworm from $MIRROR (about a minute)"
        debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
            bookworm "$rootfs" "$MIRROR" > "$STATE/debootstrap.log" 2>&1 \
            || { say "debootstrap failed; see $STATE/debootstrap.log"; exit 1; }
        rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
        tar -C "$rootfs" -c . | docker import \
            --change 'ENV LANG=C.UTF-8' --change 'CMD ["/bin/bash"]' - rlhf-debian:bookworm >/dev/null
        rm -rf "$rootfs"
    fi
    say "building rlhf-python:3.11-bookworm"
    docker build -q -t rlhf-python:3.11-bookworm -f "$ROOT/deploy/python-base.Dockerfile" "$ROOT/deploy" >/dev/null
}

case "${1:-}" in
    up)
        install_missing
        start_engine
        if ! docker image inspect python:3.11-slim >/dev/null 2>&1 && ! can_pull python:3.11-slim; then
            build_bases
            echo "base=rlhf-python:3.11-bookworm" > "$STATE/bases"
        else
            echo "base=python:3.11-slim" > "$STATE/bases"
        fi
        say "engine up; $(cat "$STATE/bases")"
        ;;
    down)
        if [ -f "$STATE/dockerd.started" ] && [ -f "$STATE/dockerd.pid" ]; then
            pid=$(cat "$STATE/dockerd.pid")
            say "stopping the dockerd this script started (pid $pid)"
            kill "$pid" 2>/dev/null || true
            for _ in $(seq 1 30); do kill -0 "$pid" 2>/dev/null || break; sleep 1; done
            rm -f "$STATE/dockerd.started"
        fi
        ;;
    *)
        echo "usage: $0 up|down" >&2
        exit 2
        ;;
esac
