#!/usr/bin/env bash
# The main job on the built-in default data: installs dependencies, builds (Release, native SIMD), and
# runs `marionette demo` (synthesize a body, train the CPU-fast skeleton model, extract, export, evaluate).
# Until the command-line tool lands, it runs the tiny end-to-end training example instead.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
launcher=()
if command -v ccache >/dev/null; then launcher=(-DCMAKE_CXX_COMPILER_LAUNCHER=ccache); fi
cmake --preset release "${launcher[@]}" >/dev/null
cmake --build --preset release -j "$(nproc)"
if [ -x build/release/tools/marionette ]; then
  OMP_NUM_THREADS="${OMP_NUM_THREADS:-$(nproc)}" build/release/tools/marionette demo --out "${1:-out/demo}"
else
  OMP_NUM_THREADS="${OMP_NUM_THREADS:-$(nproc)}" build/release/examples/example_06_tiny_model
fi
