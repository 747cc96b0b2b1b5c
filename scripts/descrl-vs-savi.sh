#!/usr/bin/env bash
# P-DescRL against the SAVi baseline on SAVNav tiny, on CPU: for each seed, one
# distributed run of each arm (learner + 2 iceoryx2 actors; the P-DescRL arm also a
# teacher serving the shipped ADGenerator), all of the same length in env steps; then
# each final checkpoint scored on 500 val episodes and a table of mean and spread.
#
# - savi:    SMT encoder, memory 1 (SAVi's stage 1), configs/savnav-tiny.toml.
# - pdescrl: the same network plus the ADPredictor, trained with PPO + λ·CE on the
#            ADGenerator's descriptions of the past k+1 frames (configs/pdescrl-tiny.toml).
# - pdescrl_pt: pdescrl from the step-1 (PT) weights in $PT_DIR (default
#            models/pdescrl-tiny-pt, made by scripts/pretrain-tiny.sh).
# - savi_stage2: SAVi's stage 2 from the same seed's savi run (run it first): SMT
#            memory $MEMORY (default 32) with the encoders frozen, actors shipping the
#            cached memory entries; $STAGE2_STEPS more env steps (default: the same).
# - pdescrl_stage2: the same stage 2 for P-DescRL (where the paper applies DescRL),
#            from the same seed's pdescrl_pt run (run it first; STAGE1_ARM=pdescrl
#            starts from the run without PT); the ADPredictor and λ·CE stay on.
#
# Usage: scripts/descrl-vs-savi.sh [out dir (default runs/descrl-vs-savi)] [env steps (default 250000)]
# ARMS="savi pdescrl" and SEEDS="1 2 3" pick what runs; PORT=P the first learner port; BIN_DIR=DIR uses prebuilt
# binaries; SKIP_RUNS=1 only scores, plots (curve.png) and tabulates what is in the out dir.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-runs/descrl-vs-savi}"
steps="${2:-250000}"
episodes="${EPISODES:-500}"
arms="${ARMS:-savi pdescrl}"
seeds="${SEEDS:-1 2 3}"
mkdir -p "$out"
source scripts/setup.sh
source scripts/release-bins.sh

smt=(--set 'model.preset_overrides.memory.kind="smt"' --set model.preset_overrides.memory.memory_size=1)

one() {
  local arm="$1" seed="$2" port="$3"
  local dir="$out/$arm-s$seed"
  rm -rf "$dir"
  mkdir -p "$dir"
  local extra=()
  local run_steps="$steps"
  local args=(--actors 2 --run-dir "$dir" --port "$port" --metrics-port $((port - 50300 + 9500)) "${bin_flag[@]}")
  case "$arm" in
    savi) args+=(--config configs/savnav-tiny.toml) ;;
    pdescrl) args+=(--config configs/pdescrl-tiny.toml --teacher adgen --teacher-port $((port + 1))) ;;
    pdescrl_pt)
      args+=(--config configs/pdescrl-tiny.toml --teacher adgen --teacher-port $((port + 1)))
      extra+=(--set "run.init_from=\"$(cd "${PT_DIR:-models/pdescrl-tiny-pt}" && pwd)\"")
      ;;
    savi_stage2 | pdescrl_stage2)
      local from=savi
      if [[ "$arm" == pdescrl_stage2 ]]; then
        from="${STAGE1_ARM:-pdescrl_pt}"
        args+=(--config configs/pdescrl-tiny.toml --teacher adgen --teacher-port $((port + 1)))
      else
        args+=(--config configs/savnav-tiny.toml)
      fi
      local stage1="$out/$from-s$seed"
      [[ -f "$stage1/summary.json" ]] || { echo "descrl-vs-savi.sh: $arm needs $stage1 (ARMS=\"$from $arm\")" >&2; exit 2; }
      run_steps="${STAGE2_STEPS:-$steps}"
      extra+=(--set "model.preset_overrides.memory.memory_size=${MEMORY:-32}"
        --set model.preset_overrides.freeze_encoders=true
        --set "run.init_from=\"$(cd "$stage1" && pwd)\"")
      ;;
    *) echo "descrl-vs-savi.sh: unknown arm $arm (allowed: savi, pdescrl, pdescrl_pt, savi_stage2, pdescrl_stage2)" >&2; exit 2 ;;
  esac
  deploy/local.sh "${args[@]}" -- --total-env-steps "$run_steps" --progress-every-s 30 \
    --set "run.seed=$seed" "${smt[@]}" "${extra[@]}" > /dev/null
}

if [[ -z "${SKIP_RUNS:-}" ]]; then
  port="${PORT:-50301}"
  for seed in $seeds; do
    for arm in $arms; do
      one "$arm" "$seed" "$port"
      port=$((port + 10))
    done
  done
fi

for dir in "$out"/*-s*/; do
  dir="${dir%/}"
  [[ -f "$dir/summary.json" ]] || continue
  mkdir -p "$dir/final"
  [[ -s "$dir/final/eval.jsonl" ]] && continue
  "$bin/descrl-learner" eval --checkpoint "$dir" --out "$dir/final" \
    --set "eval.episodes=$episodes" > "$dir/final/eval.jsonl"
done

plot_args=()
for dir in "$out"/*-s*/; do
  dir="${dir%/}"
  [[ -f "$dir/summary.json" ]] && plot_args+=(--run "$(basename "$dir")=$dir")
done
[[ ${#plot_args[@]} -gt 0 ]] && "$bin/descrl-learner" plot --out "$out/curve.png" \
  --title "SAVNav tiny: P-DescRL and the SAVi baseline, $steps env steps per run (50 val episodes per point)" \
  "${plot_args[@]}"

python3 - "$out" <<'PY'
import json, sys, glob, os, statistics as st
out = sys.argv[1]
arms = {}
for d in sorted(glob.glob(f"{out}/*-s*")):
    ev = f"{d}/final/eval.jsonl"
    if not os.path.exists(ev) or os.path.getsize(ev) == 0:
        continue
    arm, seed = os.path.basename(d).rsplit("-s", 1)
    e = json.loads(open(ev).read().splitlines()[-1])
    s = json.load(open(f"{d}/summary.json"))
    arms.setdefault(arm, []).append((int(seed), e, s))
print("| arm | seed | env steps | wall (s) | val SR | val SPL | L_CE first → last 10 updates |")
print("|---|---|---|---|---|---|---|")
for arm, rows in arms.items():
    for seed, e, s in sorted(rows, key=lambda r: r[0]):
        ces = [json.loads(l)["stats"].get("ce_loss") for l in open(f"{out}/{arm}-s{seed}/metrics.jsonl") if '"stats"' in l]
        ces = [c for c in ces if c is not None]
        ce = f"{sum(ces[:10]) / len(ces[:10]):.2f} → {sum(ces[-10:]) / len(ces[-10:]):.2f}" if ces else "-"
        print(f"| {arm} | {seed} | {s['env_steps']} | {s['wall_s']:.0f} | {e['sr']:.3f} | {e['spl']:.3f} | {ce} |")
print()
print("| arm | seeds | val SR mean ± sd (min–max) | val SPL mean ± sd (min–max) |")
print("|---|---|---|---|")
for arm, rows in arms.items():
    sr = [e["sr"] for _, e, _ in rows]
    spl = [e["spl"] for _, e, _ in rows]
    sd = lambda v: st.stdev(v) if len(v) > 1 else 0.0
    print(f"| {arm} | {len(rows)} | {st.mean(sr):.3f} ± {sd(sr):.3f} ({min(sr):.3f}–{max(sr):.3f}) "
          f"| {st.mean(spl):.3f} ± {sd(spl):.3f} ({min(spl):.3f}–{max(spl):.3f}) |")
PY
