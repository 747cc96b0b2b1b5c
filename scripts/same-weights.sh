#!/usr/bin/env bash
# Behaviour check for a reshaping: two learner binaries (before and after a change)
# train the same seed synchronously (`descrl-learner sync`) and must end with the same
# weights, bit for bit: 20 CartPole updates (the MLP, minibatches of single steps), 5
# SAVNav-tiny updates of configs/savnav-tiny.toml's GRU (minibatches of env sequences),
# and 5 of the SMT over 16 steps with SAVi's goal descriptor and two auxiliary heads
# (their losses, the cached memory as start state), and 5 updates of VLN's Seq2Seq by
# DAgger (configs/vln-tiny.toml, β from 1 to 0.5 over the 5: the oracle mix in the
# rollouts, L_IL in the update). Prints one line per check and exits
# non-zero on any difference. The λ·CE path needs a teacher, which `sync` does not run.
#
#   scripts/same-weights.sh OLD_LEARNER NEW_LEARNER
#
# e.g. OLD_LEARNER built from the commit before the change (`git worktree add` + a
# release build), NEW_LEARNER from the work tree. Both use the same libtorch, one
# intra-op thread (so the sums run in one order) and a scratch directory that is
# removed afterwards. A run takes about a minute per binary on a 2-core machine.
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ $# -ne 2 ]]; then
  echo "usage: scripts/same-weights.sh OLD_LEARNER NEW_LEARNER" >&2
  exit 2
fi
old="$1" new="$2"
for b in "$old" "$new"; do
  [[ -x "$b" ]] || { echo "scripts/same-weights.sh: $b is not an executable" >&2; exit 2; }
done
source scripts/setup.sh >/dev/null
scratch="$(mktemp -d)"
trap 'rm -rf "$scratch"' EXIT
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

# config, updates, env steps per update, overrides
smt=(--set 'model.preset_overrides.memory.kind="smt"' --set model.preset_overrides.memory.memory_size=16
  --set model.preset_overrides.goal_descriptor.enabled=true
  --set 'model.preset_overrides.aux.tasks=["next_action","progress"]')
dagger=(--set il.beta=1.0 --set il.beta_final=0.5)
checks=(
  "configs/cartpole.toml 20 512 plain"
  "configs/savnav-tiny.toml 5 1024 plain"
  "configs/savnav-tiny.toml 5 1024 smt"
  "configs/vln-tiny.toml 5 1024 dagger"
)
status=0
for c in "${checks[@]}"; do
  read -r config updates per extra <<<"$c"
  steps=$((updates * per))
  sets=()
  [[ "$extra" == smt ]] && sets=("${smt[@]}")
  [[ "$extra" == dagger ]] && sets=("${dagger[@]}")
  hashes=()
  for b in "$old" "$new"; do
    dir="$scratch/$(basename "$config" .toml)-$extra-$([[ "$b" == "$old" ]] && echo old || echo new)"
    "$b" sync --config "$config" --run-dir "$dir" --seed 7 --total-env-steps "$steps" \
      --set eval.every=0 --set eval.episodes=1 --progress-every-s 3600 "${sets[@]}" \
      > "$dir.log" 2>&1 || { echo "$b on $config failed:"; tail -5 "$dir.log"; exit 1; }
    last="$(ls -d "$dir"/checkpoints/ckpt-* | sort | tail -1)"
    hashes+=("$(sha256sum "$last/model.safetensors" | cut -c1-16) $(basename "$last")")
  done
  if [[ "${hashes[0]}" == "${hashes[1]}" ]]; then
    echo "same    $config ($extra): $updates updates, weights ${hashes[0]}"
  else
    echo "DIFFER  $config ($extra): old ${hashes[0]}, new ${hashes[1]}"
    status=1
  fi
done
exit "$status"
