#!/usr/bin/env bash
# tools/table2.sh: the paper's Table 2 comparison (issue 4): Chamfer x1e4 of the reconstruction with our
# unsupervised keypoints against the GT-supervised variant (`train-skeleton --supervise-gt`: L_vol replaced by
# the MSE of keypoint k to ground-truth joint k, same weight), on the built-in bodies, from real runs.
# For each body: synthesize one sequence with ground truth, train both variants on it with the same seed and
# steps, run `marionette skeleton` and `marionette eval` on each, and write one markdown table (Chamfer, and
# the SC-score and joint distance of each) + the JSON reports. A long run (minutes per body), not a test.
set -euo pipefail

usage() {
  cat <<'EOF'
usage: tools/table2.sh [options] [-- extra train-skeleton flags]

  --bodies LIST     comma-separated bodies (default: robot,humanoid,hand,quadruped)
  --steps N         training steps of each variant (default: 1200)
  --frames N        frames per synthesized sequence (default: 80)
  --points N        surface points per frame (default: 3000, as every table of docs/QUALITY.md before session 15;
                    the paper's data has 20000, which fills 80-89% of a 64^3 grid's surface voxels, 3000 only 30-53%)
  --out DIR         where runs, outputs and the table go (default: out/table2)
  --bin PATH        the marionette binary (default: build/release/tools/marionette)
  --threads N       OpenMP threads (default: all cores)
  --seed N          seed of synthesis and training (default: 0)
  -h, --help        this text

Everything after -- goes to every `marionette train-skeleton` call of both variants. The unsupervised variant
uses the preset's K; the supervised one K = J (the body's ground-truth joint count) unless -- --keypoints N.
Writes DIR/table2.md (the table) and DIR/<body>/{unsupervised,supervised}/eval.json.
EOF
}

script=table2.sh; steps=1200; out="out/table2"
source "$(dirname "${BASH_SOURCE[0]}")/quality_common.sh"
quality_parse_args "$@"
table="$out/table2.md"

{
  echo "| body | preset | steps | K unsup. / sup. | unsupervised Chamfer x1e4 | GT-supervised Chamfer x1e4 | SC unsup. | SC sup. | joint distance unsup. | joint distance sup. |"
  echo "|---|---|---|---|---|---|---|---|---|---|"
} > "$table.tmp"
IFS=, read -ra list <<< "$bodies"
for body in "${list[@]}"; do
  preset=$(preset_of "$body") || exit 2
  d="$out/$body"
  rm -rf "$d"; mkdir -p "$d"
  "${mk[@]}" synth --body "$body" --frames "$frames" --points "$points" --seed "$seed" --out "$d/data" > "$d/log.txt" 2>&1
  declare -A ch sc fr kk
  for variant in unsupervised supervised; do
    flags=(); [[ "$variant" == supervised ]] && flags=(--supervise-gt)
    v="$d/$variant"
    echo "== $body / $variant: train $steps steps (preset $preset) ${flags[*]:-} ${extra[*]:-}"
    t0=$(date +%s)
    "${mk[@]}" train-skeleton --data "$d/data" --preset "$preset" --steps "$steps" --seed "$seed" --out "$v/run" \
      "${flags[@]}" "${extra[@]}" >> "$d/log.txt" 2>&1
    t1=$(date +%s)
    echo "   trained in $((t1 - t0)) s"
    "${mk[@]}" skeleton --model "$v/run" --input "$d/data" --out "$v/skeleton" | tee -a "$d/log.txt"
    "${mk[@]}" eval --pred "$v/skeleton" --gt "$d/data" --json "$v/eval.json" | tee -a "$d/log.txt"
    ch[$variant]=$(field "$v/eval.json" chamfer_x1e4 | awk '{printf "%.1f", $1}')
    sc[$variant]=$(field "$v/eval.json" sc_score | awk '{printf "%.3f", $1}')
    fr[$variant]=$(field "$v/eval.json" mean_joint_distance_fraction | awk '{printf "%.1f%%", 100 * $1}')
    kk[$variant]=$(grep -o 'skeleton: [0-9]* keypoints' "$d/log.txt" | tail -1 | awk '{print $2}')
  done
  echo "| $body | $preset | $steps | ${kk[unsupervised]} / ${kk[supervised]} | ${ch[unsupervised]} | ${ch[supervised]} |" \
       "${sc[unsupervised]} | ${sc[supervised]} | ${fr[unsupervised]} | ${fr[supervised]} |" >> "$table.tmp"
done
mv "$table.tmp" "$table"
echo "== $table"
cat "$table"
