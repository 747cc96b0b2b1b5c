# Sourced by scripts/run and scripts/test: everything a fresh machine needs.
# - the Rust toolchain (must be installed: https://rustup.rs);
# - PyTorch 2.15.0 for tch (descrl-model), installed once into a cache outside the work
#   tree (${DESCRL_CACHE:-$HOME/.cache/descrl}/torch-2.15.0-cpu, ~0.55 GB download,
#   ~1.3 GB on disk, about a minute) by scripts/setup-torch.sh, then found again by
#   scripts/torch-env.sh. Set DESCRL_TORCH_MODE=full for the full CUDA install (the
#   PyTorch benchmark twin and the `cuda` feature need it).
if ! command -v cargo >/dev/null 2>&1; then
  if [ -f "$HOME/.cargo/env" ]; then
    # shellcheck disable=SC1091
    source "$HOME/.cargo/env"
  else
    echo "error: cargo not found; install Rust (https://rustup.rs) first" >&2
    exit 1
  fi
fi
export DESCRL_TORCH_MODE="${DESCRL_TORCH_MODE:-cpu}"
scripts/setup-torch.sh "$DESCRL_TORCH_MODE"
# shellcheck disable=SC1091
source scripts/torch-env.sh
# oneDNN's AVX-512 kernel for 1x1 convolutions' weight gradient corrupted the heap in
# libtorch 2.15 (see descrl_model::device::cap_onednn_isa); the binaries cap it
# themselves, and this caps the test processes that train in-process too.
export ONEDNN_MAX_CPU_ISA="${ONEDNN_MAX_CPU_ISA:-AVX2}"
