#!/usr/bin/env bash
# Set the project up on a fresh machine, idempotently: Debian packages, .venv, Python packages.
# Fast when nothing changed (a stamp records what was installed).
set -euo pipefail
cd "$(dirname "$0")/.."

# Debian packages the project needs: MuJoCo's off-screen rendering through EGL (Mesa's software
# driver where there is no GPU), Chromium for the web UI tests, PostgreSQL's server for the
# service tests (below).
APT_PACKAGES=(libegl1 libopengl0 libgl1-mesa-dri chromium python3-venv)  # EGL for MuJoCo; Chromium for the web UI tests; venv for a stock Debian python3

missing=()
for package in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed" || missing+=("$package")
done
# PostgreSQL's server binaries, for the test suite's throwaway cluster (tests/pgcluster.py);
# any installed version will do
postgres=0
if ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 && ! command -v initdb >/dev/null 2>&1; then
  missing+=(postgresql)
  postgres=1
fi
if ((${#missing[@]})); then
  echo "setup: installing Debian packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  guard=""
  if ((postgres)) && [ ! -e /usr/sbin/policy-rc.d ]; then
    # the package would start a cluster of its own; the suite needs only the binaries
    guard=/usr/sbin/policy-rc.d
    printf '#!/bin/sh\nexit 101\n' | $SUDO tee "$guard" >/dev/null
    $SUDO chmod +x "$guard"
  fi
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" || {
    [ -z "$guard" ] || $SUDO rm -f "$guard"; exit 1; }
  [ -z "$guard" ] || $SUDO rm -f "$guard"
fi

PYTHON="${PYTHON:-python3}"
if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  echo "setup: Python 3.11 or newer is needed; $PYTHON is $("$PYTHON" --version 2>&1)" >&2
  exit 1
fi
if [ ! -x .venv/bin/python ]; then
  echo "setup: making .venv"
  "$PYTHON" -m venv .venv
fi

stamp=".venv/.setup-$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ]; then
  echo "setup: installing Python packages into .venv"
  .venv/bin/python -m pip install -q --upgrade pip
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; then
    .venv/bin/python -m pip install -q "torch>=2.13"          # a CUDA build
  else
    # the CPU build: a local wheel where the machine keeps one (PIP_FIND_LINKS), else PyTorch's
    # CPU index (PyPI's own torch is the multi-GB CUDA build)
    if ls "${PIP_FIND_LINKS:-/nonexistent}"/torch-2.13.0+cpu-*.whl >/dev/null 2>&1; then
      .venv/bin/python -m pip install -q "torch==2.13.0"
    else
      .venv/bin/python -m pip install -q "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu \
        --extra-index-url https://pypi.org/simple
    fi
  fi
  .venv/bin/python -m pip install -q -e '.[trainer,dev,bench]'
  rm -f .venv/.setup-*
  touch "$stamp"
fi
