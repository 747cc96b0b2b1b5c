# Sourced by the experiment scripts (scripts/seeds.sh, scripts/descrl-vs-savi.sh) after
# scripts/setup.sh: sets `bin`, the directory of the descrl-* release binaries, and
# `bin_flag`, what to hand deploy/local.sh for them. BIN_DIR=DIR uses prebuilt binaries
# as they are; otherwise the learner, actor and teacher are built (release) first.
if [[ -n "${BIN_DIR:-}" ]]; then
  bin="$BIN_DIR"
  bin_flag=(--bin-dir "$BIN_DIR")
else
  cargo build --release -q -p descrl-learner -p descrl-actor -p descrl-teacher
  bin="${CARGO_TARGET_DIR:-target}/release"
  bin_flag=()
fi
