#!/usr/bin/env bash
# One DescRL run as a Slurm heterogeneous job: component 0 the learner, 1 the
# teacher, 2 the actors (one task each; --ntasks of component 2 is the run's N).
# TLS and a token on every service (a self-signed set made once in the run
# directory, for the nodes' addresses). Preemption-safe as habitat-lab's DD-PPO jobs:
# Slurm sends SIGUSR1 120 s before the time limit (or `scancel -s USR1 -b JOB` does,
# for a preemption); the learner then writes its final checkpoint, the job requeues
# itself, and the next start resumes from the newest good checkpoint (--resume,
# always: a fresh run directory starts fresh).
#
#   DESCRL_CONFIG=configs/pdescrl-tiny.toml DESCRL_RUN_DIR=/shared/runs/r1 \
#     DESCRL_BIN=/opt/descrl/bin sbatch deploy/slurm/descrl.sbatch
#
# DESCRL_TEACHER=none runs no teacher (a config without descriptions);
# DESCRL_TEACHER_ARGS goes to `descrl-teacher serve` (default: the ADGenerator of
# models/adgen-tiny), DESCRL_LEARNER_ARGS to `descrl-learner train` (e.g.
# "--total-env-steps 400000"). The run directory must be on storage every node sees.
#SBATCH --job-name=descrl
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --signal=B:USR1@120
#SBATCH --ntasks=1 --cpus-per-task=1 --mem=2G
#SBATCH hetjob
#SBATCH --ntasks=1 --cpus-per-task=1 --mem=2G
#SBATCH hetjob
#SBATCH --ntasks=2 --cpus-per-task=1 --mem=2G
set -euo pipefail
: "${DESCRL_CONFIG:?set DESCRL_CONFIG to the run config}"
: "${DESCRL_RUN_DIR:?set DESCRL_RUN_DIR to the run directory (shared storage)}"
bin="${DESCRL_BIN:-$(dirname "$(command -v descrl-learner)")}"
port="${DESCRL_PORT:-50051}"
tport="${DESCRL_TEACHER_PORT:-50061}"
teacher="${DESCRL_TEACHER:-adgen}"
restart="${SLURM_RESTART_COUNT:-0}"

addr_of() { scontrol show node "$1" -o | sed -n 's/.*NodeAddr=\([^ ]*\).*/\1/p'; }
lnode="$(scontrol show hostnames "$SLURM_JOB_NODELIST_HET_GROUP_0" | head -1)"
tnode="$(scontrol show hostnames "$SLURM_JOB_NODELIST_HET_GROUP_1" | head -1)"
laddr="$(addr_of "$lnode")"
taddr="$(addr_of "$tnode")"
mkdir -p "$DESCRL_RUN_DIR"
certs="$DESCRL_RUN_DIR/certs"
[[ -f "$certs/token" ]] || "$bin/descrl-learner" certs --out "$certs" --host "$laddr,$taddr,$lnode,$tnode" >/dev/null
tls=(--tls-cert "$certs/server.pem" --tls-key "$certs/server.key" --token-file "$certs/token")
export DESCRL_TLS_CA="$certs/ca.pem" DESCRL_TOKEN_FILE="$certs/token"
echo "descrl.sbatch: job $SLURM_JOB_ID start $restart: learner on $lnode ($laddr:$port), teacher on $tnode ($taddr:$tport), ${SLURM_NTASKS_HET_GROUP_2:-?} actors"

# shellcheck disable=SC2086
srun --het-group=0 "$bin/descrl-learner" train --config "$DESCRL_CONFIG" --run-dir "$DESCRL_RUN_DIR" \
  --resume --grpc-addr "0.0.0.0:$port" --no-shm "${tls[@]}" ${DESCRL_LEARNER_ARGS:-} \
  >> "$DESCRL_RUN_DIR/learner.out" 2>> "$DESCRL_RUN_DIR/learner.log" &
learner=$!
others=()
actor_flags=()
if [[ "$teacher" != none ]]; then
  # shellcheck disable=SC2086
  srun --het-group=1 "$bin/descrl-teacher" serve --addr "0.0.0.0:$tport" "${tls[@]}" \
    ${DESCRL_TEACHER_ARGS:---backend adgen --checkpoint models/adgen-tiny} \
    >> "$DESCRL_RUN_DIR/teacher.log" 2>&1 &
  others+=($!)
  actor_flags=(--teacher "https://$taddr:$tport")
fi
# Each actor's index is its task id in component 2 (it seeds the actor's envs).
srun --het-group=2 bash -c 'exec "$@" --name "actor$SLURM_PROCID" --index "$SLURM_PROCID" \
    >> "'"$DESCRL_RUN_DIR"'/actor$SLURM_PROCID.log" 2>&1' actor \
  "$bin/descrl-actor" --learner "https://$laddr:$port" --transport grpc --give-up-after-s 600 "${actor_flags[@]}" &
others+=($!)

stop_others() { for p in "${others[@]}"; do kill -TERM "$p" 2>/dev/null || true; done; wait "${others[@]}" 2>/dev/null || true; }
requeue() {
  echo "descrl.sbatch: SIGUSR1 (time limit or preemption near): final checkpoint, then requeue"
  kill -TERM "$learner" 2>/dev/null || true
  wait "$learner" || true
  stop_others
  scontrol requeue "$SLURM_JOB_ID"
  exit 0
}
trap requeue USR1
status=0
wait "$learner" || status=$?
echo "descrl.sbatch: the learner ended with status $status"
stop_others
exit "$status"
