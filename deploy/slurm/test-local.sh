#!/usr/bin/env bash
# deploy/slurm/descrl.sbatch on a real Slurm started on this machine: munge, one
# slurmctld and three slurmd (one node per component of the heterogeneous job:
# learner, teacher, actors), all in a temporary directory. The job trains P-DescRL
# (small settings); at its first checkpoint it gets the preemption warning (SIGUSR1,
# what --signal=B:USR1@120 sends before the time limit), requeues itself, starts
# again, resumes from its newest checkpoint and finishes. Needs root and Debian's
# slurm-wlm and munge (installed if missing).
# Usage: deploy/slurm/test-local.sh [BIN_DIR]   (default: the debug build)
set -euo pipefail
cd "$(dirname "$0")/../.."
bin="$(realpath "${1:-${CARGO_TARGET_DIR:-target}/debug}")"
[[ -x "$bin/descrl-learner" ]] || { echo "test-local.sh: no descrl-learner in $bin (build first)" >&2; exit 2; }
if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  apt-get update -qq && apt-get install -y -qq slurm-wlm munge >/dev/null
fi
dir="$(mktemp -d /tmp/descrl-slurm.XXXXXX)"
mkdir -p "$dir/state" "$dir/spool"
export SLURM_CONF="$dir/slurm.conf"
cat > "$SLURM_CONF" <<CONF
ClusterName=descrl-test
SlurmctldHost=localhost
AuthType=auth/munge
CredType=cred/munge
SlurmUser=root
SlurmdUser=root
SlurmctldPort=16817
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool/%n
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd-%n.pid
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SchedulerType=sched/backfill
SchedulerParameters=bf_interval=1
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SlurmdParameters=config_overrides
ReturnToService=2
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MinJobAge=3600
SlurmctldLogFile=$dir/slurmctld.log
SlurmdLogFile=$dir/slurmd-%n.log
NodeName=learner0 NodeHostname=localhost NodeAddr=127.0.0.1 Port=16901 CPUs=1 RealMemory=4000
NodeName=teacher0 NodeHostname=localhost NodeAddr=127.0.0.1 Port=16902 CPUs=1 RealMemory=4000
NodeName=actors0 NodeHostname=localhost NodeAddr=127.0.0.1 Port=16903 CPUs=2 RealMemory=8000
PartitionName=test Nodes=learner0,teacher0,actors0 Default=YES MaxTime=INFINITE State=UP
CONF
started=()
cleanup() {
  scancel --full "${job:-0}" 2>/dev/null || true
  for p in "${started[@]}"; do kill "$p" 2>/dev/null || true; done
  [[ -f "$dir/slurmctld.pid" ]] && kill "$(cat "$dir/slurmctld.pid")" 2>/dev/null || true
  for n in learner0 teacher0 actors0; do
    [[ -f "$dir/slurmd-$n.pid" ]] && kill "$(cat "$dir/slurmd-$n.pid")" 2>/dev/null || true
  done
}
trap cleanup EXIT
if ! pgrep -x munged >/dev/null; then
  mkdir -p /run/munge && chown munge:munge /run/munge 2>/dev/null || true
  [[ -f /etc/munge/munge.key ]] || mungekey --create >/dev/null 2>&1 || create-munge-key -f >/dev/null
  munged --force
fi
slurmctld
for n in learner0 teacher0 actors0; do slurmd -N "$n"; done
for _ in $(seq 1 60); do
  [[ "$(sinfo -h -o '%T' | sort -u | tr '\n' ' ')" == "idle " ]] && break
  sleep 1
done
sinfo

run="$dir/run"
learner_args="--total-env-steps 4096 --progress-every-s 5"
for s in actor.num_envs=2 actor.segment_steps=16 learner.segments_per_update=2 \
  learner.checkpoint_every=4 ppo.minibatches=1 ppo.epochs=1 eval.every=0 env.num_scenes=4 \
  descrl.label_stride=4 descrl.label_deadline_ms=3000; do
  learner_args+=" --set $s"
done
job="$(DESCRL_CONFIG=configs/pdescrl-tiny.toml DESCRL_RUN_DIR="$run" DESCRL_BIN="$bin" \
  DESCRL_LEARNER_ARGS="$learner_args" DESCRL_PORT=50351 DESCRL_TEACHER_PORT=50361 \
  sbatch --parsable --output="$dir/job.out" deploy/slurm/descrl.sbatch)"
echo "test-local.sh: submitted heterogeneous job $job"
t0=$(date +%s)
wait_for() { # $1 seconds, $2.. condition
  local until=$(( $(date +%s) + $1 )); shift
  while ! "$@"; do
    (( $(date +%s) < until )) || return 1
    sleep 1
  done
}
has_checkpoint() { compgen -G "$run/checkpoints/ckpt-*" >/dev/null; }
wait_for 600 has_checkpoint || { echo "test-local.sh: no checkpoint"; cat "$dir/job.out" "$run/learner.log"; exit 1; }
echo "test-local.sh: first checkpoint after $(( $(date +%s) - t0 )) s: sending the preemption warning (SIGUSR1)"
scancel --signal=USR1 --batch "$job"
restarted() { grep -q "start 1:" "$dir/job.out"; }
wait_for 300 restarted || { echo "test-local.sh: the job did not start again"; cat "$dir/job.out"; scontrol show job "$job"; exit 1; }
echo "test-local.sh: requeued and started again after $(( $(date +%s) - t0 )) s"
done_() { [[ -z "$(squeue -h -j "$job" 2>/dev/null)" ]]; }
wait_for 900 done_ || { echo "test-local.sh: the job did not finish"; cat "$dir/job.out"; exit 1; }
cat "$dir/job.out"
state="$(scontrol show job "$job" -o | grep -o 'JobState=[A-Z]*' | head -1)"
grep -q "resumed from" "$run/learner.log" || { echo "test-local.sh: the second start did not resume"; tail -20 "$run/learner.log"; exit 1; }
grep "resumed from" "$run/learner.log"
steps="$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["env_steps"])' "$run/summary.json")"
(( steps >= 4096 )) || { echo "test-local.sh: finished at $steps env steps"; exit 1; }
rm -rf "$dir"
echo "test-local.sh: OK: job $job ($state) was warned, wrote its checkpoint, requeued, resumed and finished at $steps env steps in $(( $(date +%s) - t0 )) s"
