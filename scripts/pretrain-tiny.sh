#!/usr/bin/env bash
# Step 1 of phase 2 (PT, paper §3.3) for the tiny P-DescRL config: builds the
# pretraining set (oracle episodes in train-split scenes, every 2nd step's past
# window described by the shipped ADGenerator, 20k samples, ~450 MB) and a held-out
# set (val-split scenes, 2k samples), then trains the ADPredictor, the encoders and
# the shared transformer on it and writes the weights shipped in
# models/pdescrl-tiny-pt (model.safetensors; pretrain.json has the held-out CE and
# token accuracy at every evaluation). Step 2 starts from them with
#   --set run.init_from="models/pdescrl-tiny-pt"
# Usage: scripts/pretrain-tiny.sh [out dir (default models/pdescrl-tiny-pt)]
#   DATA=DIR keeps the datasets there (default runs/pretrain-data; an interrupted
#   build resumes); STEPS=N optimiser steps (default 3000); CONFIG=FILE another config.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-models/pdescrl-tiny-pt}"
data="${DATA:-runs/pretrain-data}"
config="${CONFIG:-configs/pdescrl-tiny.toml}"
source scripts/setup.sh
cargo build --release -q -p descrl-learner -p descrl-actor -p descrl-teacher
bin="${CARGO_TARGET_DIR:-target}/release"
"$bin/descrl-teacher" build-dataset --config "$config" --out "$data/train" \
  --samples 20000 --shard-samples 2000
"$bin/descrl-teacher" build-dataset --config "$config" --out "$data/val" --split val \
  --samples 2000 --shard-samples 2000
"$bin/descrl-learner" pretrain --config "$config" --train "$data/train" --val "$data/val" \
  --out "$out" --steps "${STEPS:-3000}" --eval-every 500
