#!/usr/bin/env bash
# The main job on the built-in default data: installs dependencies, builds (Release, native SIMD), and
# runs `marionette demo` (synthesize a body, train the CPU-fast skeleton model, extract, export, evaluate).
# OMP_WAIT_POLICY=passive: idle OpenMP threads sleep instead of spinning, which on a machine shared with
# other jobs removed a 2-7x slowdown of the 2-thread run (docs/DYNAMICS.md); on an idle machine it costs little.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
launcher=()
if command -v ccache >/dev/null; then launcher=(-DCMAKE_CXX_COMPILER_LAUNCHER=ccache); fi
cmake --preset release "${launcher[@]}" >/dev/null
cmake --build --preset release -j "$(nproc)"
export OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-passive}"
OMP_NUM_THREADS="${OMP_NUM_THREADS:-$(nproc)}" build/release/tools/marionette demo --out "${1:-out/demo}"

