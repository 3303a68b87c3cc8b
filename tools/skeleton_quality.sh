#!/usr/bin/env bash
# tools/skeleton_quality.sh: the skeleton module's quality on the built-in bodies (issue 4), from real runs.
# For each body: synthesize a sequence with ground truth, train stage 1 on it, extract the skeleton, evaluate
# (SC-score, joint-to-keypoint distance as a fraction of body size, Chamfer x1e4 of the reconstruction), and
# write one markdown table + the JSON reports. A long run (minutes per body), not a test.
set -euo pipefail

usage() {
  cat <<'EOF'
usage: tools/skeleton_quality.sh [options] [-- extra train-skeleton flags]

  --bodies LIST     comma-separated bodies (default: robot,humanoid,hand,quadruped)
  --steps N         training steps per body (default: 1200)
  --frames N        frames per synthesized sequence (default: 80)
  --out DIR         where runs, outputs and the table go (default: out/quality)
  --bin PATH        the marionette binary (default: build/release/tools/marionette)
  --threads N       OpenMP threads (default: all cores)
  --seed N          seed of synthesis and training (default: 0)
  -h, --help        this text

Everything after -- goes to every `marionette train-skeleton` call (e.g. -- --config paper --encoder sparse).
Writes DIR/quality.md (the table) and DIR/<body>/eval.json.
EOF
}

script=skeleton_quality.sh; steps=1200; out="out/quality"
source "$(dirname "${BASH_SOURCE[0]}")/quality_common.sh"
quality_parse_args "$@"
table="$out/quality.md"
{
  echo "| body | preset | steps | SC-score | target | joint distance / body size | Chamfer x1e4 | train s |"
  echo "|---|---|---|---|---|---|---|---|"
} > "$table.tmp"
IFS=, read -ra list <<< "$bodies"
for body in "${list[@]}"; do
  preset=$(preset_of "$body") || exit 2
  case "$body" in  # issue 4's SC-score targets
    robot) target=0.95 ;;
    hand) target=0.90 ;;
    *) target=0.85 ;;
  esac
  d="$out/$body"
  rm -rf "$d"; mkdir -p "$d"
  echo "== $body: synth ($frames frames), train $steps steps (preset $preset) ${extra[*]:-}"
  "${mk[@]}" synth --body "$body" --frames "$frames" --points 3000 --seed "$seed" --out "$d/data" > "$d/log.txt" 2>&1
  t0=$(date +%s)
  "${mk[@]}" train-skeleton --data "$d/data" --preset "$preset" --steps "$steps" --seed "$seed" --out "$d/run" \
    "${extra[@]}" >> "$d/log.txt" 2>&1
  t1=$(date +%s)
  "${mk[@]}" skeleton --model "$d/run" --input "$d/data" --out "$d/skeleton" >> "$d/log.txt" 2>&1
  "${mk[@]}" eval --pred "$d/skeleton" --gt "$d/data" --json "$d/eval.json" | tee -a "$d/log.txt"
  sc=$(field "$d/eval.json" sc_score | awk '{printf "%.3f", $1}')
  fr=$(field "$d/eval.json" mean_joint_distance_fraction | awk '{printf "%.1f%%", 100 * $1}')
  ch=$(field "$d/eval.json" chamfer_x1e4 | awk '{printf "%.1f", $1}')
  echo "| $body | $preset | $steps | $sc | $target | $fr | $ch | $((t1 - t0)) |" >> "$table.tmp"
done
mv "$table.tmp" "$table"
echo "== $table"
cat "$table"
