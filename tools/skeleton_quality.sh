#!/usr/bin/env bash
# tools/skeleton_quality.sh: the skeleton module's quality on the built-in bodies (issue 4), or on a rigged
# character file, from real runs.
# For each body: synthesize (or import) a sequence with ground truth, train stage 1 on it, extract the skeleton, evaluate
# (SC-score, joint-to-keypoint distance as a fraction of body size, Chamfer x1e4 of the reconstruction, the share
# of the exported bones that follow the ground truth's tree), and
# write one markdown table + the JSON reports. A long run (minutes per body), not a test.
set -euo pipefail

usage() {
  cat <<'EOF'
usage: tools/skeleton_quality.sh [options] [-- extra train-skeleton flags]

  --bodies LIST     comma-separated bodies (default: robot,humanoid,hand,quadruped)
  --steps N         training steps per body (default: 1200)
  --frames N        frames per synthesized sequence (default: 80)
  --points N        surface points per frame (default: 3000, as every table of docs/QUALITY.md before session 15;
                    the paper's data has 20000, which fills 80-89% of a 64^3 grid's surface voxels, 3000 only 30-53%)
  --out DIR         where runs, outputs and the table go (default: out/quality)
  --bin PATH        the marionette binary (default: build/release/tools/marionette)
  --threads N       OpenMP threads (default: all cores)
  --seed N          seed of synthesis and training (default: 0)
  --motion NAME     the motion to synthesize (default: each body's first; e.g. --bodies humanoid --motion
                    mocap_01_01 for CMU motion capture, `marionette synth --help` lists them)
  --train-seeds L   comma-separated training seeds, each trained on the same sequence (synthesized with
                    --seed); the table gets a row per seed and a mean row per body (default: --seed alone).
                    SC moves by ~0.05-0.1 with the training seed at a few thousand steps (docs/QUALITY.md),
                    so compare changes over several.
  --track           extract with `marionette skeleton --track` (identity tracking across frames, not in the
                    paper; docs/QUALITY.md, "Identity switches")
  --scene FILE      a rigged, animated character instead of the built-in bodies (`marionette import`: FBX, glTF,
                    Collada, .x, ...; its bones' pivots are the ground truth; --points and --seed apply, --frames
                    0 (the default here: the whole animation) or a count); the table's body is the file's name
  --animation N     the --scene file's animation (default 0; `marionette import --scene FILE --list`)
  --preset NAME     the --scene file's preset (default aist; the built-in bodies use their own)
  -h, --help        this text

Everything after -- goes to every `marionette train-skeleton` call (e.g. -- --config paper --encoder sparse).
Writes DIR/quality.md (the table) and DIR/<body>/eval.json (DIR/<body>/seed<N>/eval.json with several seeds).
EOF
}

script=skeleton_quality.sh; steps=1200; out="out/quality"; train_seeds=""; motion=(); track=()
scene=""; animation=0; scene_preset=aist
script_option() {
  case "$1" in
    --track) track=(--track); return 3 ;;
    --scene) scene="$2" ;;
    --animation) animation="$2" ;;
    --preset) scene_preset="$2" ;;
    --train-seeds) train_seeds="$2" ;;
    --motion) motion=(--motion "$2") ;;
    *) return 1 ;;
  esac
}
source "$(dirname "${BASH_SOURCE[0]}")/quality_common.sh"
quality_parse_args "$@"
[[ -n "$train_seeds" ]] || train_seeds="$seed"
IFS=, read -ra seeds <<< "$train_seeds"
for s in "${seeds[@]}"; do
  [[ "$s" =~ ^[0-9]+$ ]] || { echo "$script: --train-seeds: '$s' is not a seed (comma-separated integers)" >&2; exit 2; }
done
table="$out/quality.md"
{
  echo "| body | preset | steps | train seed | SC-score | target | distinct keypoints / joints | joint distance / body size | Chamfer x1e4 | bones on the GT tree | train s |"
  echo "|---|---|---|---|---|---|---|---|---|---|---|"
} > "$table.tmp"
if [[ -n "$scene" ]]; then
  [[ -f "$scene" ]] || { echo "$script: --scene $scene: no such file" >&2; exit 2; }
  name=$(basename "$scene"); bodies="${name%.*}"
  [[ "$frames_given" == 1 ]] || frames=0
fi
IFS=, read -ra list <<< "$bodies"
for body in "${list[@]}"; do
  data="$out/$body/data"
  rm -rf "$out/$body"; mkdir -p "$out/$body"
  if [[ -n "$scene" ]]; then
    preset="$scene_preset"; target="-"  # issue 4 sets targets for the built-in bodies only
    made=("${mk[@]}" import --scene "$scene" --animation "$animation" --frames "$frames" --points "$points" --seed "$seed" --out "$data")
  else
    preset=$(preset_of "$body") || exit 2
    case "$body" in  # issue 4's SC-score targets
      robot) target=0.95 ;;
      hand) target=0.90 ;;
      *) target=0.85 ;;
    esac
    made=("${mk[@]}" synth --body "$body" "${motion[@]}" --frames "$frames" --points "$points" --seed "$seed" --out "$data")
  fi
  "${made[@]}" > "$out/$body/synth_log.txt" 2>&1 ||
    { echo "$script: ${made[*]} failed:" >&2; tail -n 3 "$out/$body/synth_log.txt" >&2; exit 1; }
  sums="0 0 0 0"
  for ts in "${seeds[@]}"; do
    d="$out/$body"; [[ ${#seeds[@]} -gt 1 ]] && d="$out/$body/seed$ts"
    mkdir -p "$d"
    echo "== $body${motion[1]:+ (${motion[1]})}: $(grep -o '[0-9]* frames' "$out/$body/synth_log.txt" | head -1) (synth seed $seed), train $steps steps with seed $ts (preset $preset) ${extra[*]:-}${track:+ (skeleton --track)}"
    t0=$(date +%s)
    "${mk[@]}" train-skeleton --data "$data" --preset "$preset" --steps "$steps" --seed "$ts" --out "$d/run" \
      "${extra[@]}" > "$d/log.txt" 2>&1
    t1=$(date +%s)
    "${mk[@]}" skeleton --model "$d/run" --input "$data" --out "$d/skeleton" "${track[@]}" >> "$d/log.txt" 2>&1
    "${mk[@]}" eval --pred "$d/skeleton" --gt "$data" --json "$d/eval.json" | tee -a "$d/log.txt"
    sc=$(field "$d/eval.json" sc_score); fr=$(field "$d/eval.json" mean_joint_distance_fraction)
    ch=$(field "$d/eval.json" chamfer_x1e4); dk=$(field "$d/eval.json" distinct_keypoints); nj=$(field "$d/eval.json" joints)
    tr=$(field "$d/eval.json" tree_agreement)  # the exported bones that follow the GT tree (session 36)
    sums=$(echo "$sums $sc $fr $ch $tr" | awk '{print $1 + $5, $2 + $6, $3 + $7, $4 + $8}')
    echo "$body $preset $steps $ts $sc $target $fr $ch $((t1 - t0)) $dk $nj $tr" |
      awk '{printf "| %s | %s | %s | %s | %.3f | %s | %s / %s | %.1f%% | %.1f | %.3f | %s |\n", $1, $2, $3, $4, $5, $6, $10, $11, 100 * $7, $8, $12, $9}' >> "$table.tmp"
  done
  if [[ ${#seeds[@]} -gt 1 ]]; then
    echo "$sums ${#seeds[@]}" | awk -v b="$body" -v p="$preset" -v st="$steps" -v t="$target" \
      '{printf "| %s | %s | %s | mean of %d | %.3f | %s | | %.1f%% | %.1f | %.3f | |\n", b, p, st, $5, $1 / $5, t, 100 * $2 / $5, $3 / $5, $4 / $5}' >> "$table.tmp"
  fi
done
[[ ${#track[@]} -eq 0 ]] || echo "(keypoints extracted with \`marionette skeleton --track\`)" >> "$table.tmp"
mv "$table.tmp" "$table"
echo "== $table"
cat "$table"
