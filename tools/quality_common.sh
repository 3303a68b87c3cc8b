# tools/quality_common.sh: what tools/skeleton_quality.sh and tools/table2.sh share. Sourced, not run.
# The caller defines usage() and sets `script` (its name for messages), `steps` and `out` (its defaults)
# before sourcing, and may define script_option NAME VALUE for options of its own (return 0 when it took NAME
# and VALUE, 3 when NAME alone (a flag), 1 for a name it does not know); then quality_parse_args "$@" sets
# bodies, steps, frames, points, out, bin, threads, seed, extra (the arguments after --, for every
# train-skeleton call) and mk (the marionette command line), and creates out.
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bodies="robot,humanoid,hand,quadruped"; frames=80; frames_given=0; points=3000; seed=0
bin="$root/build/release/tools/marionette"; threads=""
extra=()

quality_parse_args() {
  while [[ $# -gt 0 ]]; do
    case "$1" in
      --bodies) bodies="$2"; shift 2 ;;
      --steps) steps="$2"; shift 2 ;;
      --frames) frames="$2"; frames_given=1; shift 2 ;;
      --points) points="$2"; shift 2 ;;
      --out) out="$2"; shift 2 ;;
      --bin) bin="$2"; shift 2 ;;
      --threads) threads="$2"; shift 2 ;;
      --seed) seed="$2"; shift 2 ;;
      -h|--help) usage; exit 0 ;;
      --) shift; extra=("$@"); break ;;
      *)  # the caller's own options: script_option NAME VALUE returns 0 if it took both, 3 if only NAME (a flag)
        rc=1
        if declare -F script_option > /dev/null; then script_option "$1" "${2-}" && rc=0 || rc=$?; fi
        if [[ $rc -eq 0 ]]; then
          [[ $# -ge 2 ]] || { echo "$script: $1 needs a value (see --help)" >&2; exit 2; }
          shift 2; continue
        fi
        if [[ $rc -eq 3 ]]; then shift; continue; fi
        echo "$script: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
  done
  [[ -x "$bin" ]] || { echo "$script: $bin not found: build first (bash scripts/test.sh) or pass --bin" >&2; exit 1; }
  mk=("$bin"); [[ -n "$threads" ]] && mk+=(--threads "$threads")
  mkdir -p "$out"
}

# preset_of BODY: the built-in body's preset (its dataset in the paper); fails on an unknown body.
preset_of() {
  case "$1" in
    robot) echo panda ;;
    humanoid) echo aist ;;
    hand) echo hanco ;;
    quadruped) echo animals ;;
    *) echo "$script: unknown body '$1'" >&2; return 2 ;;
  esac
}

# field FILE NAME: a number of an eval.json.
field() {
  grep -o "\"$2\": *[0-9.eE+-]*" "$1" | head -1 | awk -F: '{print $2}' | tr -d ' '
}
