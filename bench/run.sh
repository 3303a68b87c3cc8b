#!/usr/bin/env bash
# bench/run.sh: build marionette_bench, time PyTorch on the same cases, then print marionette's table
# with PyTorch's numbers beside it. One command; see bench/README.md for how to read the output.
set -euo pipefail

usage() {
  cat <<'EOF'
usage: bench/run.sh [options]

Builds marionette_bench (Release, -march=native), runs bench/pytorch_baseline.py on the cases of
bench/cases.json with PyTorch at its best (torch.set_num_threads, jemalloc and OpenBLAS preloaded,
jemalloc told to keep freed memory),
plus bench/pytorch_vrnn.py and bench/pytorch_stage1.py (the whole stage-2 and stage-1 steps),
then runs marionette_bench on the same cases and prints one table with the speed ratios
(xTorch > 1 means marionette is faster). Both run in the same invocation, back to back, because
this machine is shared and noisy: compare ratios from one run, not numbers across runs.

options:
  --build-dir DIR   CMake build directory (default: build-bench at the project root)
  --threads N       threads for both engines: OMP_NUM_THREADS and torch.set_num_threads (default: 2)
  --only SUBSTR     only the cases whose name contains SUBSTR
  --out FILE        marionette_bench's JSON results (default: DIR/bench_results.json)
  --torch-json FILE where PyTorch's numbers go (default: DIR/torch_baseline.json)
  --reuse-torch     do not rerun PyTorch; use the existing --torch-json file
  --no-torch        skip the PyTorch comparison
  --no-build        use the marionette_bench already built in DIR
  --jobs N          build parallelism (default: 1; the machine is shared)
  -h, --help        this text

environment: PYTHON (default /usr/bin/python3, the interpreter that has Debian's python3-torch);
             MALLOC_CONF for PyTorch's jemalloc (default dirty_decay_ms:-1,muzzy_decay_ms:-1)
EOF
}

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
build="$root/build-bench"
threads=2
only=""
out=""
torch_json=""
run_torch=1
reuse_torch=0
do_build=1
jobs=1
python="${PYTHON:-/usr/bin/python3}"

while [[ $# -gt 0 ]]; do
  case "$1" in
    --build-dir) build="$2"; shift 2 ;;
    --threads) threads="$2"; shift 2 ;;
    --only) only="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --torch-json) torch_json="$2"; shift 2 ;;
    --reuse-torch) reuse_torch=1; shift ;;
    --no-torch) run_torch=0; shift ;;
    --no-build) do_build=0; shift ;;
    --jobs) jobs="$2"; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "run.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
done
[[ "$build" = /* ]] || build="$PWD/$build"
out="${out:-$build/bench_results.json}"
torch_json="${torch_json:-$build/torch_baseline.json}"

# ---- 1. build ------------------------------------------------------------------------------------
if [[ $do_build -eq 1 ]]; then
  launcher=()
  command -v ccache >/dev/null 2>&1 && launcher=(-DCMAKE_CXX_COMPILER_LAUNCHER=ccache)
  generator=()
  [[ -f "$build/CMakeCache.txt" ]] || { command -v ninja >/dev/null 2>&1 && generator=(-G Ninja); }
  echo "== building marionette_bench in $build (Release, MARIONETTE_SIMD=native, -j$jobs)"
  cmake -S "$root" -B "$build" "${generator[@]}" "${launcher[@]}" -DCMAKE_BUILD_TYPE=Release \
    -DMARIONETTE_SIMD=native -DMARIONETTE_BUILD_BENCH=ON >/dev/null
  cmake --build "$build" --target marionette_bench -j"$jobs"
fi
bench_bin="$build/bench/marionette_bench"
[[ -x "$bench_bin" ]] || { echo "run.sh: $bench_bin not found (drop --no-build?)" >&2; exit 1; }

export OMP_NUM_THREADS="$threads"
# The machine is shared: with other jobs running, OpenMP threads wait for a core and 2-thread numbers
# can be several times too slow (worst in reductions, e.g. conv weight gradients). Say so up front.
if [[ -r /proc/loadavg ]]; then
  load="$(cut -d' ' -f1 /proc/loadavg)"
  cpus="$(nproc 2>/dev/null || echo 1)"
  if awk -v l="$load" -v c="$cpus" 'BEGIN { exit !(l > 0.5 * c) }'; then
    echo "== warning: load average $load on $cpus CPUs: other jobs are running, timings will be noisy (see bench/README.md)"
  fi
fi
only_args=()
[[ -n "$only" ]] && only_args=(--only "$only")

# ---- 2. PyTorch at its best (shared/PERF.md section 2) -------------------------------------------
torch_args=()
if [[ $run_torch -eq 1 ]]; then
  if [[ $reuse_torch -eq 1 ]]; then
    [[ -f "$torch_json" ]] || { echo "run.sh: --reuse-torch but $torch_json does not exist" >&2; exit 1; }
    echo "== reusing PyTorch's numbers from $torch_json"
    torch_args=(--torch "$torch_json")
  elif "$python" -c "import torch" >/dev/null 2>&1; then
    preload=()
    jemalloc=/usr/lib/x86_64-linux-gnu/libjemalloc.so.2
    openblas=/usr/lib/x86_64-linux-gnu/openblas-openmp/libblas.so.3
    if [[ -f "$jemalloc" ]]; then preload+=("$jemalloc"); else
      echo "run.sh: warning: $jemalloc missing (apt-get install libjemalloc2): PyTorch will pay page faults" >&2; fi
    if [[ -f "$openblas" ]]; then preload+=("$openblas"); else
      echo "run.sh: warning: $openblas missing (apt-get install libopenblas0-openmp): GRU will be slow" >&2; fi
    # Debian's jemalloc purges frees of >= 8 MiB at once (page faults again on the next allocation);
    # never decaying keeps them, as PyTorch's own caching would. A MALLOC_CONF from the caller wins.
    malloc_conf="${MALLOC_CONF:-dirty_decay_ms:-1,muzzy_decay_ms:-1}"
    echo "== PyTorch baseline ($python, $threads threads, LD_PRELOAD=${preload[*]:-none}, MALLOC_CONF=$malloc_conf)"
    MALLOC_CONF="$malloc_conf" LD_PRELOAD="${preload[*]:-}" "$python" "$root/bench/pytorch_baseline.py" --threads "$threads" \
      --out "$torch_json" "${only_args[@]}"
    # The stage-2 replica (bench/pytorch_vrnn.py, the vrnn_* cases) writes its own file; merge it in.
    if [[ -z "$only" || "vrnn" == *"$only"* || "$only" == *vrnn* ]]; then
      echo "== PyTorch stage-2 replica (bench/pytorch_vrnn.py)"
      "$python" "$root/bench/pytorch_vrnn.py" --threads "$threads" --mode select --out "$torch_json.vrnn" "${only_args[@]}"
      "$python" - "$torch_json" "$torch_json.vrnn" <<'PY'
import json, sys
a = json.load(open(sys.argv[1])); a.update(json.load(open(sys.argv[2])))
json.dump(a, open(sys.argv[1], "w"), indent=1)
PY
    fi
    # The stage-1 replica (bench/pytorch_stage1.py, the stage1_step cases: step time, peak RSS, parameter
    # count) likewise; it filters the cases with --only itself and writes an empty file when none match.
    if [[ -z "$only" ]] || grep -qF -- "$only" <<<"$(grep -o '"stage1_step [^"]*"' "$root/bench/cases.json")"; then
      echo "== PyTorch stage-1 replica (bench/pytorch_stage1.py)"
      "$python" "$root/bench/pytorch_stage1.py" --threads "$threads" --out "$torch_json.stage1" "${only_args[@]}"
      "$python" - "$torch_json" "$torch_json.stage1" <<'PY'
import json, sys
a = json.load(open(sys.argv[1])); a.update(json.load(open(sys.argv[2])))
json.dump(a, open(sys.argv[1], "w"), indent=1)
PY
    fi
    torch_args=(--torch "$torch_json")
  else
    echo "== $python cannot import torch: skipping the PyTorch comparison (apt-get install python3-torch)"
  fi
else
  echo "== --no-torch: skipping the PyTorch comparison"
fi

# ---- 3. marionette -------------------------------------------------------------------------------
echo "== marionette_bench ($threads threads)"
"$bench_bin" --cases "$root/bench/cases.json" "${torch_args[@]}" --json "$out" "${only_args[@]}"
echo "== results: $out${torch_args:+ (PyTorch: $torch_json)}"
