#!/usr/bin/env bash
# A Python venv with exactly the given pinned packages, cached outside the work tree
# under DESCRL_CACHE (default ~/.cache/descrl) and keyed by NAME and the pins: made
# once, reused while the pins stay the same. Prints the venv's directory.
# Usage: scripts/cached-venv.sh NAME PIN...
set -euo pipefail
name="$1"; shift
cache="${DESCRL_CACHE:-$HOME/.cache/descrl}"
key="$(printf '%s\n' "$@" | sha256sum | cut -c1-12)"
venv="$cache/$name-$key"
if [[ ! -f "$venv/.complete" ]]; then
  rm -rf "$venv"
  mkdir -p "$cache"
  "${PYTHON:-python3}" -m venv "$venv" >&2
  "$venv/bin/pip" install --quiet --disable-pip-version-check "$@" >&2
  touch "$venv/.complete"
fi
echo "$venv"
