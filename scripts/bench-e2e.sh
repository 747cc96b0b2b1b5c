#!/usr/bin/env bash
# End-to-end throughput: env steps/s that the learner trains on, and policy lag, for
# the synchronous single-process loop and the distributed run with 1 and 2 actors,
# same config and code, one after the other on this machine.
# Usage: scripts/bench-e2e.sh [--json] [--debug] [--config FILE] [--steps N] [--transport shm|grpc]
set -euo pipefail
cd "$(dirname "$0")/.."
json="" config=configs/cartpole.toml steps=204800 transport=shm profile=release dflag=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --json) json=1; shift ;;
    --debug) profile=debug; dflag=(--debug); shift ;;
    --config) config="$2"; shift 2 ;;
    --steps) steps="$2"; shift 2 ;;
    --transport) transport="$2"; shift 2 ;;
    -h|--help) sed -n '2,6p' "$0"; exit 0 ;;
    *) echo "bench-e2e.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
source scripts/setup.sh
if [[ "$profile" == release ]]; then cargo build --release -q -p descrl-learner -p descrl-actor -p descrl-teacher; else cargo build -q -p descrl-learner -p descrl-actor -p descrl-teacher; fi
out="$(mktemp -d)"
"${CARGO_TARGET_DIR:-target}/$profile/descrl-learner" sync --config "$config" --run-dir "$out/sync" \
  --total-env-steps "$steps" --progress-every-s 1000 > /dev/null 2>&1
grpc=0; [[ "$transport" == grpc ]] && grpc=1
# One actor must produce a whole update's segments per version to keep the batch.
deploy/local.sh "${dflag[@]}" --config "$config" --actors 1 --grpc-actors "$grpc" --run-dir "$out/a1" --port 50211 --metrics-port 9411 \
  -- --total-env-steps "$steps" --progress-every-s 1000 --set actor.max_segments_per_version=2 > /dev/null 2>&1
grpc=0; [[ "$transport" == grpc ]] && grpc=2
deploy/local.sh "${dflag[@]}" --config "$config" --actors 2 --grpc-actors "$grpc" --run-dir "$out/a2" --port 50212 --metrics-port 9421 \
  -- --total-env-steps "$steps" --progress-every-s 1000 > /dev/null 2>&1
python3 - "$out" "$json" "$transport" "$profile" <<'PY'
import json, sys
out, as_json, transport, profile = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4]
rows = {}
for name in ["sync", "a1", "a2"]:
    s = json.load(open(f"{out}/{name}/summary.json"))
    rows[name] = {
        "mode": {"sync": "synchronous", "a1": "1 actor", "a2": "2 actors"}[name],
        "env_steps": s["env_steps"], "wall_s": round(s["wall_s"], 2),
        "env_steps_per_s": round(s["env_steps_per_s"]),
        "policy_lag_median": s["policy_lag_median"], "policy_lag_max": s["policy_lag_max"],
        "mean_return_20": s["mean_return_20"],
        "learner_max_rss_mib": (s["extra"].get("max_rss_bytes") or 0) // (1 << 20) or None,
    }
base = rows["sync"]["env_steps_per_s"]
for r in rows.values():
    r["speedup_vs_sync"] = round(r["env_steps_per_s"] / base, 2)
result = {"transport": transport, "profile": profile, "runs": list(rows.values())}
if as_json:
    print(json.dumps(result, indent=2))
else:
    for r in rows.values():
        print(f"{r['mode']:>12}: {r['env_steps_per_s']:>7} env steps/s  x{r['speedup_vs_sync']}  lag median {r['policy_lag_median']} max {r['policy_lag_max']}")
PY
rm -rf "$out"
