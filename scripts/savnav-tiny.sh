#!/usr/bin/env bash
# SAVNav on the tiny config, on CPU: the AV-Nav GRU baseline and the SAVi baseline
# (SMT encoder, memory 1 = SAVi's stage 1), each a distributed run (learner + 2
# iceoryx2 actors, release builds) of at most MINUTES of wall time; then both final
# checkpoints and the Random baseline scored on the same val episodes, a table, and
# the learning curve (PNG). The resident memory of every process is sampled each
# minute (rss.tsv in each run directory).
# Usage: scripts/savnav-tiny.sh [out dir (default runs/savnav-tiny)] [MINUTES (default 28)] [final eval episodes (default 500)]
# SKIP_RUNS=1 scores and plots the runs already in the out dir again.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-runs/savnav-tiny}"
minutes="${2:-28}"
episodes="${3:-500}"
mkdir -p "$out"
source scripts/setup.sh
cargo build --release -q -p descrl-learner -p descrl-actor -p descrl-teacher
bin="${CARGO_TARGET_DIR:-target}/release"

# Samples VmRSS (KiB) of every process that talks to the learner on $1 into $2.
rss_trace() {
  local port="$1" file="$2" t0
  t0=$(date +%s)
  printf 'elapsed_s\tpid\tprocess\trss_kib\n' > "$file"
  while sleep 60; do
    for pid in $(pgrep -f "127.0.0.1:$port" || true); do
      local comm rss
      comm=$(cat "/proc/$pid/comm" 2>/dev/null) || continue
      [[ "$comm" == descrl-* ]] || continue
      rss=$(awk '/^VmRSS/ {print $2}' "/proc/$pid/status" 2>/dev/null) || continue
      printf '%s\t%s\t%s\t%s\n' "$(($(date +%s) - t0))" "$pid" "$comm" "$rss" >> "$file"
    done
  done
}

run() {
  local name="$1" port="$2"; shift 2
  local dir="$out/$name"
  rm -rf "$dir"
  mkdir -p "$dir"
  rss_trace "$port" "$dir/rss.tsv" &
  local tracer=$!
  deploy/local.sh --config configs/savnav-tiny.toml --actors 2 --run-dir "$dir" \
    --port "$port" --metrics-port $((port - 50200 + 9400)) \
    -- --max-wall-min "$minutes" --total-env-steps 100000000 --progress-every-s 30 "$@" > /dev/null
  kill "$tracer" 2>/dev/null || true
}

if [[ -z "${SKIP_RUNS:-}" ]]; then
  run avnav-gru 50201
  run savi-smt1 50211 \
    --set 'model.preset_overrides.memory.kind="smt"' --set model.preset_overrides.memory.memory_size=1
fi

# The same val episodes for all three.
evals="$out/final-eval.jsonl"
: > "$evals"
mkdir -p "$out/random" "$out/avnav-gru/final" "$out/savi-smt1/final"
"$bin/descrl-learner" eval --config configs/savnav-tiny.toml --random --out "$out/random" \
  --set "eval.episodes=$episodes" | tee "$out/random/eval.jsonl" >> "$evals"
for name in avnav-gru savi-smt1; do
  "$bin/descrl-learner" eval --checkpoint "$out/$name" --out "$out/$name/final" \
    --set "eval.episodes=$episodes" | tee "$out/$name/final/eval.jsonl" >> "$evals"
done

"$bin/descrl-learner" plot --out "$out/curve.png" \
  --title "SAVNav tiny: ${minutes} min per run on a 2-core CPU (50 val episodes per point)" \
  --run "AV-Nav (GRU)=$out/avnav-gru" --run "SAVi (SMT, memory 1)=$out/savi-smt1" \
  --baseline "Random=$out/random/eval.jsonl"

python3 - "$out" "$evals" <<'PY'
import json, sys, csv
out, evals = sys.argv[1], sys.argv[2]
names = ["random", "avnav-gru", "savi-smt1"]
rows = [json.loads(l) for l in open(evals)]
print("| policy | env steps | updates | val SR | val SPL | val SNA | DTG (m) | SWS | episodes |")
print("|---|---|---|---|---|---|---|---|---|")
for name, r in zip(names, rows):
    steps = "-"
    if name != "random":
        steps = json.load(open(f"{out}/{name}/summary.json"))["env_steps"]
    print(f"| {name} | {steps} | {r['updates']} | {r['sr']:.3f} | {r['spl']:.3f} | {r['sna']:.3f} | {r['dtg']:.2f} | {r['sws']:.3f} | {r['episodes']} |")
print()
for name in names[1:]:
    s = json.load(open(f"{out}/{name}/summary.json"))
    trace = list(csv.DictReader(open(f"{out}/{name}/rss.tsv"), delimiter="\t"))
    by = {}
    for t in trace:
        by.setdefault((t["process"], t["pid"]), []).append((int(t["elapsed_s"]), int(t["rss_kib"])))
    rss = "; ".join(f"{p} {v[0][1] // 1024}→{v[-1][1] // 1024} MiB ({v[0][0] // 60}→{v[-1][0] // 60} min)"
                    for (p, _), v in sorted(by.items()))
    print(f"{name}: {s['env_steps']} env steps in {s['wall_s']:.0f} s = {s['env_steps_per_s']:.0f} steps/s, "
          f"policy lag median/max {s['policy_lag_median']}/{s['policy_lag_max']}; RSS {rss}")
PY
