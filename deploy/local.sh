#!/usr/bin/env bash
# Starts a DescRL run on this machine: the learner and N actors, each with its own
# log and Prometheus port. Ctrl-C (or SIGTERM) stops everything; the learner writes a
# final checkpoint first. At the end it says where the run directory is.
#
# Usage: deploy/local.sh --config configs/cartpole.toml [options] [-- learner flags]
#   --config FILE      run config (required)
#   --actors N         number of actors (default 2)
#   --grpc-actors K    of those, the last K move data over gRPC; the others over
#                      iceoryx2 shared memory (default 0; --grpc-actors N: all gRPC)
#   --run-dir DIR      run directory (default runs/<config name>-<date>)
#   --port P           learner gRPC port (default 50051)
#   --metrics-port P   learner metrics port; actor i uses P+1+i (default 9100)
#   --resume           continue from the run directory's newest good checkpoint
#   --debug            use debug builds (faster to build, slower to run)
# Everything after `--` goes to `descrl-learner train` (e.g. --set ppo.lr=3e-4).
set -euo pipefail
cd "$(dirname "$0")/.."

config="" actors=2 grpc_actors=0 run_dir="" port=50051 mport=9100 resume="" profile=release
extra=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --config) config="$2"; shift 2 ;;
    --actors) actors="$2"; shift 2 ;;
    --grpc-actors) grpc_actors="$2"; shift 2 ;;
    --run-dir) run_dir="$2"; shift 2 ;;
    --port) port="$2"; shift 2 ;;
    --metrics-port) mport="$2"; shift 2 ;;
    --resume) resume="--resume"; shift ;;
    --debug) profile=debug; shift ;;
    --) shift; extra=("$@"); break ;;
    -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
    *) echo "deploy/local.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done
[[ -n "$config" ]] || { echo "deploy/local.sh: --config FILE is required (see --help)" >&2; exit 2; }
[[ -f "$config" ]] || { echo "deploy/local.sh: no config file $config" >&2; exit 2; }
[[ "$actors" =~ ^[0-9]+$ && "$actors" -ge 1 ]] || { echo "deploy/local.sh: --actors must be >= 1, got $actors" >&2; exit 2; }
[[ "$grpc_actors" =~ ^[0-9]+$ && "$grpc_actors" -le "$actors" ]] || { echo "deploy/local.sh: --grpc-actors must lie in 0..=$actors, got $grpc_actors" >&2; exit 2; }
name="$(basename "$config" .toml)"
run_dir="${run_dir:-runs/$name-$(date +%Y%m%d-%H%M%S)}"
mkdir -p "$run_dir"

source scripts/setup.sh
if [[ "$profile" == release ]]; then
  cargo build --release -q -p descrl-learner -p descrl-actor
else
  cargo build -q -p descrl-learner -p descrl-actor
fi
bin="${CARGO_TARGET_DIR:-target}/$profile"

pids=()
stop_all() {
  trap - INT TERM
  echo "deploy/local.sh: stopping (the learner writes a final checkpoint)" >&2
  [[ -n "${learner:-}" ]] && kill -TERM "$learner" 2>/dev/null || true
  [[ -n "${learner:-}" ]] && wait "$learner" 2>/dev/null || true
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
  echo "deploy/local.sh: run directory $run_dir" >&2
  exit 130
}
trap stop_all INT TERM

"$bin/descrl-learner" train --config "$config" --run-dir "$run_dir" \
  --grpc-addr "127.0.0.1:$port" --metrics-addr "127.0.0.1:$mport" \
  --shm-prefix "descrl/$name-$$" $resume "${extra[@]}" \
  > "$run_dir/learner.out" 2> >(tee "$run_dir/learner.log" >&2) &
learner=$!

# Wait for the learner's port.
for _ in $(seq 1 600); do
  if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then break; fi
  kill -0 "$learner" 2>/dev/null || { echo "deploy/local.sh: the learner exited; see $run_dir/learner.log" >&2; exit 1; }
  sleep 0.1
done

for ((i = 0; i < actors; i++)); do
  transport=shm
  (( i >= actors - grpc_actors )) && transport=grpc
  "$bin/descrl-actor" --learner "http://127.0.0.1:$port" --transport "$transport" \
    --name "actor$i" --index "$i" --metrics-addr "127.0.0.1:$((mport + 1 + i))" \
    > "$run_dir/actor$i.log" 2>&1 &
  pids+=($!)
  echo "deploy/local.sh: actor$i over $transport (metrics :$((mport + 1 + i)))" >&2
done
echo "deploy/local.sh: learner metrics at http://127.0.0.1:$mport/metrics" >&2

status=0
wait "$learner" || status=$?
for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
cat "$run_dir/learner.out"
echo "deploy/local.sh: run directory $run_dir" >&2
exit "$status"
