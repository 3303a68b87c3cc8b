#!/usr/bin/env bash
# Installs marionette's build and test dependencies from Debian 12's packages.
#   bash scripts/setup.sh          # library, tests, tools
#   bash scripts/setup.sh --bench  # also python3-torch and friends for the PyTorch baselines
set -euo pipefail
SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO=sudo; fi
PKGS=(g++ cmake ninja-build ccache libeigen3-dev libnanoflann-dev doctest-dev libcereal-dev libcli11-dev
      nlohmann-json3-dev libstb-dev assimp-testmodels assimp-utils libassimp-dev)
if [ "${1:-}" = "--bench" ]; then
  PKGS+=(python3-torch python3-numpy libopenblas0-openmp libjemalloc2)
fi
missing=()
for p in "${PKGS[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}"
fi
echo "setup: all dependencies present"
