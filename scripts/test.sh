#!/usr/bin/env bash
# Builds marionette and runs the whole test suite (unit tests + examples as smoke tests).
#   bash scripts/test.sh              # release preset
#   bash scripts/test.sh asan-ubsan   # under AddressSanitizer + UndefinedBehaviorSanitizer
#   bash scripts/test.sh scalar       # the no-SIMD reference build
set -euo pipefail
cd "$(dirname "$0")/.."
preset="${1:-release}"
bash scripts/setup.sh
launcher=()
if command -v ccache >/dev/null; then launcher=(-DCMAKE_CXX_COMPILER_LAUNCHER=ccache); fi
cmake --preset "$preset" "${launcher[@]}" >/dev/null
cmake --build --preset "$preset" -j "$(nproc)"
ctest --preset "$preset"
