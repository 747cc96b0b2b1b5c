#!/usr/bin/env bash
# A seed sweep: N seeds of one config, each a distributed run (learner + 2 iceoryx2
# actors, and the teacher serving the shipped ADGenerator when the config asks for
# descriptions), then every final checkpoint and the Random baseline scored on the
# same val episodes, and a table: each seed, the mean, the standard deviation, a 95%
# interval (Student t) and how many seeds collapsed (val SR below Random's on the
# same episodes, or a mean episode shorter than 3 steps: an agent that stops at once).
#
# Usage: scripts/seeds.sh CONFIG N STEPS [-- descrl-learner train flags]
#   e.g. scripts/seeds.sh configs/savnav-tiny.toml 5 400000 \
#          -- --set 'model.preset_overrides.memory.kind="smt"' --set model.preset_overrides.memory.memory_size=1
# OUT=DIR (default runs/seeds/<config name>), EPISODES=N (default 500), SEEDS="1 2 3"
# (default 1..N), PORT=P (first learner port, default 50401), BIN_DIR=DIR (prebuilt
# binaries), SKIP_RUNS=1 (only score and tabulate what is in OUT). The table is also
# written to OUT/seeds.md and, as JSON, OUT/seeds.json.
# One block, read whole before it runs (a sweep takes hours; bash reads a script as it
# goes, so an edit of this file would otherwise break the sweep that is running).
{
set -euo pipefail
cd "$(dirname "$0")/.."
usage() { sed -n '2,15p' "$0" >&2; exit 2; }
[[ $# -ge 3 ]] || usage
config="$1" n="$2" steps="$3"
shift 3
[[ "${1:-}" == "--" ]] && shift
[[ -f "$config" ]] || { echo "seeds.sh: no config file $config" >&2; exit 2; }
[[ "$n" =~ ^[0-9]+$ && "$n" -ge 1 ]] || { echo "seeds.sh: N must be a whole number >= 1, got $n" >&2; exit 2; }
[[ "$steps" =~ ^[0-9]+$ && "$steps" -ge 1 ]] || { echo "seeds.sh: STEPS must be a whole number >= 1, got $steps" >&2; exit 2; }
name="$(basename "$config" .toml)"
out="${OUT:-runs/seeds/$name}"
episodes="${EPISODES:-500}"
seeds="${SEEDS:-$(seq -s ' ' 1 "$n")}"
mkdir -p "$out"
source scripts/setup.sh
source scripts/release-bins.sh

# The teacher runs when the config (with the overrides) trains on descriptions.
sets=()
prev=""
for a in "$@"; do
  [[ "$prev" == --set ]] && sets+=(--set "$a")
  prev="$a"
done
variant="$("$bin/descrl-learner" check-config --config "$config" "${sets[@]}" \
  | python3 -c 'import sys, tomllib; c = tomllib.loads(sys.stdin.read()); print(c["descrl"]["variant"] if c["ppo"]["ce_coef"] > 0 else "none")')"
teacher=()
[[ "$variant" != none ]] && teacher=(--teacher adgen)

if [[ -z "${SKIP_RUNS:-}" ]]; then
  port="${PORT:-50401}"
  for seed in $seeds; do
    dir="$out/s$seed"
    rm -rf "$dir"
    mkdir -p "$dir"
    echo "seeds.sh: $name seed $seed, $steps env steps -> $dir" >&2
    deploy/local.sh --config "$config" --actors 2 --run-dir "$dir" --port "$port" \
      --metrics-port $((port - 50400 + 9600)) --teacher-port $((port + 1)) "${teacher[@]}" "${bin_flag[@]}" \
      -- --total-env-steps "$steps" --progress-every-s 60 --seed "$seed" "$@" > /dev/null
    port=$((port + 10))
  done
fi

# The same val episodes for every seed and for Random: the episode set is drawn from
# run.seed, so every evaluation uses seed EVAL_SEED (default 1).
eval_seed="${EVAL_SEED:-1}"
mkdir -p "$out/random"
[[ -s "$out/random/eval.jsonl" ]] || "$bin/descrl-learner" eval --config "$config" "${sets[@]}" --random \
  --out "$out/random" --set "eval.episodes=$episodes" --set "run.seed=$eval_seed" > "$out/random/eval.jsonl"
for dir in "$out"/s*/; do
  dir="${dir%/}"
  [[ -f "$dir/summary.json" ]] || continue
  mkdir -p "$dir/final"
  [[ -s "$dir/final/eval.jsonl" ]] && continue
  "$bin/descrl-learner" eval --checkpoint "$dir" --out "$dir/final" \
    --set "eval.episodes=$episodes" --set "run.seed=$eval_seed" > "$dir/final/eval.jsonl"
done

python3 scripts/seed_table.py "$out" "$name" | tee "$out/seeds.md"
exit
}
