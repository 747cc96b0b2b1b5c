#!/usr/bin/env bash
# Starts a DescRL run on this machine: the learner, N actors and (for the description
# variants) the teacher, each with its own log and Prometheus port. Ctrl-C (or SIGTERM) stops everything; the learner writes a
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
#   --bin-dir DIR      use the descrl-* binaries in DIR as they are (no build)
#   --teacher adgen|vlm  also start the teacher service and point the actors at it:
#                      adgen serves the ADGenerator (--teacher-checkpoint, default
#                      models/adgen-tiny); vlm an OpenAI-compatible endpoint
#                      (--vlm-url URL --vlm-model NAME [--vlm-api-key-env VAR]
#                      [--vlm-input scene-text|images])
#   --teacher-arg ARG  one more argument for `descrl-teacher serve` (repeat it: e.g.
#                      --teacher-arg --vlm-concurrency --teacher-arg 1 for a slow VLM)
#   --teacher-port P   the teacher's gRPC port (default: learner port + 10); its
#                      metrics are on metrics port + 90
#   --teacher-transport grpc|shm  how the actors reach the teacher (default grpc;
#                      shm: iceoryx2 shared memory, the teacher also serving
#                      --shm-prefix descrl-teacher/<pid>)
#   --secure           TLS and a token on every gRPC service: makes a self-signed set
#                      in RUN_DIR/certs (descrl-learner certs) once, serves the
#                      learner and teacher with it and gives the actors the CA and
#                      the token through DESCRL_TLS_CA / DESCRL_TOKEN_FILE
# Everything after `--` goes to `descrl-learner train` (e.g. --set ppo.lr=3e-4).
# One block, read whole before it runs: a run takes hours, and bash reads a script as it
# goes, so an edit of this file would otherwise break the runs it is launching.
{
set -euo pipefail
cd "$(dirname "$0")/.."

secure="" config="" actors=2 grpc_actors=0 run_dir="" port=50051 mport=9100 resume="" profile=release bin_dir=""
teacher="" ttransport=grpc tport="" tckpt="models/adgen-tiny" vlm_url="" vlm_model="" vlm_key_env="" vlm_input="scene-text"
teacher_extra=()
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
    --secure) secure=1; shift ;;
    --debug) profile=debug; shift ;;
    --bin-dir) bin_dir="$2"; shift 2 ;;
    --teacher) teacher="$2"; shift 2 ;;
    --teacher-port) tport="$2"; shift 2 ;;
    --teacher-arg) teacher_extra+=("$2"); shift 2 ;;
    --teacher-transport) ttransport="$2"; shift 2 ;;
    --teacher-checkpoint) tckpt="$2"; shift 2 ;;
    --vlm-url) vlm_url="$2"; shift 2 ;;
    --vlm-model) vlm_model="$2"; shift 2 ;;
    --vlm-api-key-env) vlm_key_env="$2"; shift 2 ;;
    --vlm-input) vlm_input="$2"; shift 2 ;;
    --) shift; extra=("$@"); break ;;
    -h|--help) sed -n '2,33p' "$0"; exit 0 ;;
    *) echo "deploy/local.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done
[[ -n "$config" ]] || { echo "deploy/local.sh: --config FILE is required (see --help)" >&2; exit 2; }
[[ -f "$config" ]] || { echo "deploy/local.sh: no config file $config" >&2; exit 2; }
[[ "$actors" =~ ^[0-9]+$ && "$actors" -ge 1 ]] || { echo "deploy/local.sh: --actors must be >= 1, got $actors" >&2; exit 2; }
[[ "$grpc_actors" =~ ^[0-9]+$ && "$grpc_actors" -le "$actors" ]] || { echo "deploy/local.sh: --grpc-actors must lie in 0..=$actors, got $grpc_actors" >&2; exit 2; }
case "$ttransport" in
  grpc|shm) ;;
  *) echo "deploy/local.sh: --teacher-transport must be grpc or shm, got $ttransport" >&2; exit 2 ;;
esac
case "$teacher" in
  ""|adgen) ;;
  vlm) [[ -n "$vlm_url" && -n "$vlm_model" ]] || { echo "deploy/local.sh: --teacher vlm needs --vlm-url URL and --vlm-model NAME" >&2; exit 2; } ;;
  *) echo "deploy/local.sh: --teacher must be adgen or vlm, got $teacher" >&2; exit 2 ;;
esac
tport="${tport:-$((port + 10))}"
name="$(basename "$config" .toml)"
run_dir="${run_dir:-runs/$name-$(date +%Y%m%d-%H%M%S)}"
mkdir -p "$run_dir"

source scripts/setup.sh
if [[ -n "$bin_dir" ]]; then
  [[ -x "$bin_dir/descrl-learner" && -x "$bin_dir/descrl-actor" ]] \
    || { echo "deploy/local.sh: --bin-dir $bin_dir holds no descrl-learner and descrl-actor" >&2; exit 2; }
  [[ -z "$teacher" || -x "$bin_dir/descrl-teacher" ]] \
    || { echo "deploy/local.sh: --bin-dir $bin_dir holds no descrl-teacher" >&2; exit 2; }
  bin="$bin_dir"
else
  flags=()
  [[ "$profile" == release ]] && flags=(--release)
  # The three services in one build, always, as every script builds them: built
  # apart, the teacher's dependencies unify into another feature set (syn, tower,
  # hyper-util, ...) and most of the tree is compiled a second time.
  cargo build "${flags[@]}" -q -p descrl-learner -p descrl-actor -p descrl-teacher
  bin="${CARGO_TARGET_DIR:-target}/$profile"
fi

# --secure: the servers' flags, the clients' environment, and https:// addresses.
scheme=http server_tls=()
if [[ -n "$secure" ]]; then
  certs="$run_dir/certs"
  [[ -f "$certs/token" ]] || "$bin/descrl-learner" certs --out "$certs" >/dev/null
  server_tls=(--tls-cert "$certs/server.pem" --tls-key "$certs/server.key" --token-file "$certs/token")
  export DESCRL_TLS_CA="$certs/ca.pem" DESCRL_TOKEN_FILE="$certs/token"
  scheme=https
  echo "deploy/local.sh: TLS and a token on every service (certificates in $certs)" >&2
fi

pids=()
stop_all() {
  trap - INT TERM
  echo "deploy/local.sh: stopping (the learner writes a final checkpoint)" >&2
  [[ -n "${learner:-}" ]] && kill -TERM "$learner" 2>/dev/null || true
  [[ -n "${learner:-}" ]] && wait "$learner" 2>/dev/null || true
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
  [[ -n "${teacher_pid:-}" ]] && kill -TERM "$teacher_pid" 2>/dev/null || true
  echo "deploy/local.sh: run directory $run_dir" >&2
  exit 130
}
trap stop_all INT TERM

# Waits (up to 60 s) until something listens on port $1; exits if process $2 (named
# $3, logging to $4) dies first.
wait_listening() {
  for _ in $(seq 1 600); do
    if (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; then return 0; fi
    kill -0 "$2" 2>/dev/null || { echo "deploy/local.sh: the $3 exited; see $4" >&2; exit 1; }
    sleep 0.1
  done
}

actor_flags=()
if [[ -n "$teacher" ]]; then
  targs=(serve --addr "127.0.0.1:$tport" --metrics-addr "127.0.0.1:$((mport + 90))" "${server_tls[@]}")
  if [[ "$teacher" == adgen ]]; then
    targs+=(--backend adgen --checkpoint "$tckpt")
  else
    targs+=(--backend vlm --vlm-url "$vlm_url" --vlm-model "$vlm_model" --vlm-input "$vlm_input")
    [[ -n "$vlm_key_env" ]] && targs+=(--vlm-api-key-env "$vlm_key_env")
  fi
  tshm="descrl-teacher/$$"
  [[ "$ttransport" == shm ]] && targs+=(--shm-prefix "$tshm")
  targs+=("${teacher_extra[@]}")
  "$bin/descrl-teacher" "${targs[@]}" > "$run_dir/teacher.log" 2>&1 &
  teacher_pid=$!
  wait_listening "$tport" "$teacher_pid" teacher "$run_dir/teacher.log"
  if [[ "$ttransport" == shm ]]; then
    actor_flags=(--teacher "shm://$tshm")
  else
    actor_flags=(--teacher "$scheme://127.0.0.1:$tport")
  fi
  echo "deploy/local.sh: teacher ($teacher) on :$tport, actors over $ttransport (metrics :$((mport + 90)))" >&2
fi

"$bin/descrl-learner" train --config "$config" --run-dir "$run_dir" \
  --grpc-addr "127.0.0.1:$port" --metrics-addr "127.0.0.1:$mport" \
  --shm-prefix "descrl/$name-$$" $resume "${server_tls[@]}" "${extra[@]}" \
  > "$run_dir/learner.out" 2> >(tee "$run_dir/learner.log" >&2) &
learner=$!

wait_listening "$port" "$learner" learner "$run_dir/learner.log"

for ((i = 0; i < actors; i++)); do
  transport=shm
  (( i >= actors - grpc_actors )) && transport=grpc
  "$bin/descrl-actor" --learner "$scheme://127.0.0.1:$port" --transport "$transport" \
    --name "actor$i" --index "$i" --metrics-addr "127.0.0.1:$((mport + 1 + i))" \
    "${actor_flags[@]}" > "$run_dir/actor$i.log" 2>&1 &
  pids+=($!)
  echo "deploy/local.sh: actor$i over $transport (metrics :$((mport + 1 + i)))" >&2
done
echo "deploy/local.sh: learner metrics at http://127.0.0.1:$mport/metrics" >&2

# Once the learner has stopped: the actors, then the teacher, each waited for.
stop_actors_and_teacher() {
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
  [[ -n "${teacher_pid:-}" ]] && { kill -TERM "$teacher_pid" 2>/dev/null || true; wait "$teacher_pid" 2>/dev/null || true; }
  return 0
}

# An actor that fails (a port taken, a bad flag, a crash) ends the run: the learner
# would otherwise wait for its segments forever.
status=0
while kill -0 "$learner" 2>/dev/null; do
  for i in "${!pids[@]}"; do
    kill -0 "${pids[$i]}" 2>/dev/null && continue
    rc=0
    wait "${pids[$i]}" || rc=$?
    unset 'pids[i]'
    (( rc == 0 )) && continue
    echo "deploy/local.sh: actor$i exited with status $rc while the learner ran: $(tail -n 1 "$run_dir/actor$i.log")" >&2
    echo "deploy/local.sh: stopping the run (the learner writes a final checkpoint); see $run_dir/actor$i.log" >&2
    kill -TERM "$learner" 2>/dev/null || true
    wait "$learner" 2>/dev/null || true
    stop_actors_and_teacher
    exit 1
  done
  sleep 1
done
wait "$learner" || status=$?
stop_actors_and_teacher
cat "$run_dir/learner.out"
echo "deploy/local.sh: run directory $run_dir" >&2
exit "$status"
}
