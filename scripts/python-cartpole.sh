#!/usr/bin/env bash
# CartPole-v1 from gymnasium, served from Python (descrl.sim.serve_gymnasium: one
# server of 2 envs per actor), trained by 2 descrl-actors with env.backend = "remote"
# and the learner (configs/cartpole.toml, 500k env steps) — next to the same run on the
# embedded CartPole, per seed, so the steps/s compare on one machine in one go.
# Prints a JSON line per run and a table.
# Usage: scripts/python-cartpole.sh [out dir (default runs/python-cartpole)] [seeds (default 1 2 3)]
#   BIN_DIR=DIR  use the descrl-* binaries there (default: release build)
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-runs/python-cartpole}"; shift || true
seeds=("${@:-1 2 3}")
read -r -a seeds <<< "${seeds[*]}"
bin=()
[[ -n "${BIN_DIR:-}" ]] && bin=(--bin-dir "$BIN_DIR")
venv="$(scripts/setup-python.sh)"
mkdir -p "$out"
results="$out/results.jsonl"
: > "$results"
servers=()
stop_servers() { for p in "${servers[@]}"; do kill "$p" 2>/dev/null || true; wait "$p" 2>/dev/null || true; done; servers=(); }
trap stop_servers EXIT
for seed in "${seeds[@]}"; do
  for backend in python embedded; do
    dir="$out/$backend-seed$seed"
    rm -rf "$dir"; mkdir -p "$dir"
    flags=(--seed "$seed" --progress-every-s 10)
    if [[ "$backend" == python ]]; then
      addrs=()
      for i in 0 1; do
        port=$((50200 + 10 * seed + i))
        "$venv/bin/python" -m descrl.sim --env CartPole-v1 --num-envs 2 --seed $((1000 * seed + 10 * i)) \
          --addr "127.0.0.1:$port" > "$dir/sim$i.log" 2>&1 &
        servers+=($!)
        addrs+=("\"127.0.0.1:$port\"")
      done
      for i in 0 1; do
        for _ in $(seq 100); do grep -q serving "$dir/sim$i.log" && break; sleep 0.1; done
      done
      list="$(IFS=,; echo "${addrs[*]}")"
      flags+=(--set 'env.backend="remote"' --set "env.remote=[$list]")
    fi
    deploy/local.sh "${bin[@]}" --config configs/cartpole.toml --actors 2 \
      --run-dir "$dir" --port $((50150 + seed)) --metrics-port $((9400 + 10 * seed)) -- "${flags[@]}" > /dev/null
    stop_servers
    python3 - "$dir/summary.json" "$backend" "$seed" >> "$results" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(json.dumps({
    "envs": sys.argv[2], "seed": int(sys.argv[3]),
    "env_steps_per_s": round(s["env_steps_per_s"]),
    "reached_475_env_steps": s["reached_target_env_steps"],
    "final_mean_return_20": s["mean_return_20"],
}))
PY
    tail -1 "$results"
  done
done
python3 - "$results" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
print("| envs | seed | env steps/s | return(20) first >= 475 at env steps | final return(20) |")
print("|---|---|---|---|---|")
for r in rows:
    print(f"| {r['envs']} | {r['seed']} | {r['env_steps_per_s']} | {r['reached_475_env_steps']} | {r['final_mean_return_20']:.1f} |")
for b in ("python", "embedded"):
    rs = [r for r in rows if r["envs"] == b]
    if rs:
        ok = sum(1 for r in rs if r["reached_475_env_steps"] is not None)
        print(f"{b}: {ok} of {len(rs)} runs reach return(20) >= 475 within 500k env steps")
PY
