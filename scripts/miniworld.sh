#!/usr/bin/env bash
# MiniWorld (the PyPI `miniworld`), served from Python over the Simulator service with
# RGB-D observations (descrl.miniworld: 2 servers of 4 envs, one per actor), trained by
# 2 descrl-actors and the PPO learner on configs/miniworld.toml (env.task =
# "external"). Per seed: the run, its final return(20) and success(20), and its final
# checkpoint played in numpy (descrl.policy) on EPISODES fresh episodes; then the
# uniform random policy on the same episodes, what a step costs over the service
# against in process (one go on this machine), and the learning curves as a PNG.
# Usage: scripts/miniworld.sh [out dir (default runs/miniworld)] [seeds (default 1 2 3)]
#   ENV=ID       the MiniWorld env (default MiniWorld-OneRoom-v0)
#   STEPS=N      env steps per run (default: the config's, 300k)
#   EPISODES=N   evaluation episodes, drawn from seed 777 (default 100)
#   BIN_DIR=DIR  use the descrl-* binaries there (default: release build)
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-runs/miniworld}"; shift || true
seeds=("${@:-1 2 3}")
read -r -a seeds <<< "${seeds[*]}"
env_id="${ENV:-MiniWorld-OneRoom-v0}"
bin=()
[[ -n "${BIN_DIR:-}" ]] && bin=(--bin-dir "$BIN_DIR")
# MiniWorld renders with OpenGL: headless, that is Mesa's EGL (Debian's packages).
if ! ldconfig -p | grep -q 'libEGL.so.1' || ! ldconfig -p | grep -q 'libGL.so.1'; then
  echo "miniworld: installing Mesa (libegl1, libgl1, libgl1-mesa-dri) for headless rendering" >&2
  apt-get update -qq >&2 && apt-get install -y -qq libegl1 libgl1 libgl1-mesa-dri >&2
fi
venv="$(scripts/setup-python.sh --miniworld)"
py="$venv/bin/python"
mkdir -p "$out"
results="$out/results.jsonl"
evals="$out/eval.jsonl"
episodes="${EPISODES:-100}"
: > "$results"
: > "$evals"
servers=()
stop_servers() { for p in "${servers[@]}"; do kill "$p" 2>/dev/null || true; wait "$p" 2>/dev/null || true; done; servers=(); }
trap stop_servers EXIT
curves=()
for seed in "${seeds[@]}"; do
  dir="$out/seed$seed"
  rm -rf "$dir"; mkdir -p "$dir"
  addrs=()
  for i in 0 1; do
    port=$((50300 + 10 * seed + i))
    "$py" -m descrl.miniworld --env "$env_id" --num-envs 4 --seed $((1000 * seed + 10 * i)) \
      --addr "127.0.0.1:$port" > "$dir/sim$i.log" 2>&1 &
    servers+=($!)
    addrs+=("\"127.0.0.1:$port\"")
  done
  for i in 0 1; do
    for _ in $(seq 300); do grep -q serving "$dir/sim$i.log" && break; sleep 0.1; done
    grep -q serving "$dir/sim$i.log" || { echo "miniworld: server $i did not start:" >&2; cat "$dir/sim$i.log" >&2; exit 1; }
  done
  list="$(IFS=,; echo "${addrs[*]}")"
  flags=(--seed "$seed" --progress-every-s 20 --set "env.remote=[$list]")
  [[ -n "${STEPS:-}" ]] && flags+=(--set "run.total_env_steps=$STEPS")
  deploy/local.sh "${bin[@]}" --config configs/miniworld.toml --actors 2 \
    --run-dir "$dir" --port $((50250 + seed)) --metrics-port $((9500 + 10 * seed)) -- "${flags[@]}" > /dev/null
  stop_servers
  "$py" - "$dir" "$seed" >> "$results" <<'PY'
import json, sys
d, seed = sys.argv[1], int(sys.argv[2])
s = json.load(open(f"{d}/summary.json"))
lines = [json.loads(l) for l in open(f"{d}/metrics.jsonl")]
last = [l for l in lines if l.get("episode_length") is not None][-1]
print(json.dumps({
    "policy": "PPO", "seed": seed, "env_steps": s["env_steps"],
    "env_steps_per_s": round(s["env_steps_per_s"]), "wall_s": round(s["wall_s"]),
    "final_mean_return_20": s["mean_return_20"], "final_success_20": s["success_20"],
    "final_episode_length": last["episode_length"],
}))
PY
  tail -1 "$results"
  "$py" -m descrl.miniworld --env "$env_id" --eval "$dir" --episodes "$episodes" --seed 777 >> "$evals"
  tail -1 "$evals"
  curves+=(--run "seed $seed=$dir")
done
"$py" -m descrl.miniworld --env "$env_id" --random "$episodes" --seed 777 > "$out/random.jsonl"
cat "$out/random.jsonl"
"$py" -m descrl.miniworld --env "$env_id" --num-envs 4 --bench 300 --addr 127.0.0.1:50399 > "$out/bench.json"
cat "$out/bench.json"
learner="${BIN_DIR:-target/release}/descrl-learner"
"$learner" plot "${curves[@]}" --baseline "Random=$out/random.jsonl" --split train --metrics return \
  --title "PPO on $env_id (RGB-D, served)" --out "$out/curve.png"
"$py" - "$results" "$evals" "$out/random.jsonl" "$out/bench.json" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
evals = [json.loads(l) for l in open(sys.argv[2])]
rnd = json.loads(open(sys.argv[3]).read())
bench = json.loads(open(sys.argv[4]).read())
n = rnd["episodes"]
print(f"| policy | seed | env steps | env steps/s | training return(20) | return, {n} episodes | success, {n} episodes | episode length |")
print("|---|---|---|---|---|---|---|---|")
for r, e in zip(rows, evals):
    print(f"| PPO | {r['seed']} | {r['env_steps']} | {r['env_steps_per_s']} | {r['final_mean_return_20']:.3f} | {e['return']:.3f} | {e['success']:.2f} | {e['mean_length']:.1f} |")
print(f"| Random | - | - | - | - | {rnd['return']:.3f} | {rnd['success']:.2f} | {rnd['mean_length']:.1f} |")
if len(evals) > 1:
    rets = [e["return"] for e in evals]
    print(f"PPO return on the {n} episodes: mean {statistics.mean(rets):.3f}, sd {statistics.stdev(rets):.3f} over {len(evals)} seeds; Random {rnd['return']:.3f}")
print(f"a step of {bench['num_envs']} envs: {bench['in_process_env_steps_per_s']} env steps/s in process, "
      f"{bench['served_env_steps_per_s']} over the service ({bench['served_over_in_process']:.2f}x)")
PY
