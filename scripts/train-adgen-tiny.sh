#!/usr/bin/env bash
# Phase 1 for the tiny config: trains the ADGenerator on the simulator's speaker
# dataset (tiny houses, train-split scenes; held out: val-split scenes) and writes the
# checkpoint shipped in models/adgen-tiny (weights, config with the final held-out
# report, vocabulary). The report's JSON goes to models/adgen-tiny/report.json.
# Usage: scripts/train-adgen-tiny.sh [out dir (default models/adgen-tiny)] [extra train-generator flags]
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-models/adgen-tiny}"; shift || true
source scripts/setup.sh
cargo build --release -q -p descrl-learner -p descrl-actor -p descrl-teacher
"${CARGO_TARGET_DIR:-target}/release/descrl-teacher" train-generator --out "$out" --json "$@" > "$out.report.tmp"
mv "$out.report.tmp" "$out/report.json"
