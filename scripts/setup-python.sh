#!/usr/bin/env bash
# The Python package's test environment (python/): a venv with pinned grpcio,
# grpcio-tools, protobuf, gymnasium, numpy and pytest, cached outside the work tree
# and keyed by those pins, then `pip install ./python` into it (which generates the
# gRPC stubs from proto/). Prints the venv's directory.
# Usage: scripts/setup-python.sh
set -euo pipefail
repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cache="${DESCRL_CACHE:-$HOME/.cache/descrl}"
python="${PYTHON:-python3}"
pins=(
  "grpcio==1.76.0"
  "grpcio-tools==1.76.0"
  "protobuf==6.33.6"
  "gymnasium==1.4.0"
  "numpy==2.4.6"
  "pytest==9.2.0"
  "setuptools==80.9.0"
  "wheel==0.45.1"
)
key="$(printf '%s\n' "${pins[@]}" | sha256sum | cut -c1-12)"
venv="$cache/pyenv-$key"
if [[ ! -f "$venv/.complete" ]]; then
  rm -rf "$venv"
  mkdir -p "$cache"
  "$python" -m venv "$venv" >&2
  "$venv/bin/pip" install --quiet --disable-pip-version-check "${pins[@]}" >&2
  touch "$venv/.complete"
fi
# The package itself is reinstalled every time: it is the code under test.
"$venv/bin/pip" install --quiet --disable-pip-version-check --no-build-isolation --no-deps \
  --force-reinstall "$repo_root/python" >&2
echo "$venv"
