#!/usr/bin/env bash
# The Python package's test environment (python/): a venv with pinned grpcio,
# grpcio-tools, protobuf, gymnasium, numpy and pytest, cached outside the work tree
# and keyed by those pins, then `pip install ./python` into it (which generates the
# gRPC stubs from proto/). Prints the venv's directory.
# Usage: scripts/setup-python.sh [--miniworld]
#   --miniworld  a venv of its own that also has the PyPI miniworld (and its pyglet),
#                for scripts/miniworld.sh; it renders headless on Mesa's EGL
set -euo pipefail
repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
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
name=pyenv
if [[ "${1:-}" == --miniworld ]]; then
  name=pyenv-miniworld
  pins+=("miniworld==2.1.0" "pyglet==1.5.31")
fi
venv="$("$repo_root/scripts/cached-venv.sh" "$name" "${pins[@]}")"
# The package itself is reinstalled every time: it is the code under test.
"$venv/bin/pip" install --quiet --disable-pip-version-check --no-build-isolation --no-deps \
  --force-reinstall "$repo_root/python" >&2
echo "$venv"
