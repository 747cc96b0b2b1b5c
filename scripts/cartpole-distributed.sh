#!/usr/bin/env bash
# CartPole-v1 through the whole distributed path: learner + 2 actors, over iceoryx2
# and over gRPC, for seeds 1 2 3, 500k env steps each. Prints one JSON line per run
# (env steps/s, wall time and env steps until the mean return of the last 20
# episodes first reached 475, final return) and a table at the end.
# Usage: scripts/cartpole-distributed.sh [--debug] [out dir (default runs/cartpole-check)] [seeds...]
#   --debug: debug builds (quicker to build; env steps/s are then not release figures)
set -euo pipefail
cd "$(dirname "$0")/.."
profile=()
if [[ "${1:-}" == --debug ]]; then profile=(--debug); shift; fi
out="${1:-runs/cartpole-check}"; shift || true
seeds=("${@:-1 2 3}")
read -r -a seeds <<< "${seeds[*]}"
mkdir -p "$out"
results="$out/results.jsonl"
: > "$results"
for transport in shm grpc; do
  grpc=0; [[ "$transport" == grpc ]] && grpc=2
  for seed in "${seeds[@]}"; do
    dir="$out/$transport-seed$seed"
    rm -rf "$dir"
    deploy/local.sh "${profile[@]}" --config configs/cartpole.toml --actors 2 --grpc-actors "$grpc" \
      --run-dir "$dir" --port $((50100 + seed)) --metrics-port $((9300 + 10 * seed)) \
      -- --seed "$seed" --progress-every-s 10 > /dev/null
    python3 - "$dir/summary.json" "$transport" "$seed" >> "$results" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(json.dumps({
    "transport": sys.argv[2], "seed": int(sys.argv[3]),
    "env_steps": s["env_steps"], "wall_s": round(s["wall_s"], 1),
    "env_steps_per_s": round(s["env_steps_per_s"]),
    "reached_475_wall_s": s["reached_target_wall_s"] and round(s["reached_target_wall_s"], 1),
    "reached_475_env_steps": s["reached_target_env_steps"],
    "final_mean_return_20": s["mean_return_20"],
    "policy_lag_median": s["policy_lag_median"], "policy_lag_max": s["policy_lag_max"],
    "dropped_stale": s["extra"]["segments_dropped_stale_in_queue"] + s["extra"]["segments_rejected_stale"],
}))
PY
    tail -1 "$results"
  done
done
python3 - "$results" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
print("| transport | seed | env steps/s | reached 475 at (s) | at env steps | final return(20) | lag median/max |")
print("|---|---|---|---|---|---|---|")
for r in rows:
    print(f"| {r['transport']} | {r['seed']} | {r['env_steps_per_s']} | {r['reached_475_wall_s']} | {r['reached_475_env_steps']} | {r['final_mean_return_20']:.1f} | {r['policy_lag_median']}/{r['policy_lag_max']} |")
reached = sum(1 for r in rows if r["reached_475_env_steps"] is not None)
ok = sum(1 for r in rows if r["final_mean_return_20"] >= 475)
print(f"\n{reached} of {len(rows)} runs reach mean return(20) >= 475 within the run; {ok} end there")
PY
