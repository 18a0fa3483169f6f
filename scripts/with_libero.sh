#!/usr/bin/env bash
# Run a command in the LIBERO profile: the folder from scripts/install_libero.sh first on PYTHONPATH.
#
#   scripts/with_libero.sh .venv/bin/python -m pytest tests/libero -q
#   TORCHRL_SKILLS_LIBERO_PATH=/elsewhere scripts/with_libero.sh <command>
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
dir="${TORCHRL_SKILLS_LIBERO_PATH:-$repo/.libero}"
if [ ! -d "$dir/libero" ]; then
  echo "with_libero.sh: no LIBERO install in $dir; run scripts/install_libero.sh $dir first" >&2
  exit 1
fi
export TORCHRL_SKILLS_LIBERO_PATH="$dir"
export PYTHONPATH="$dir${PYTHONPATH:+:$PYTHONPATH}"
exec "$@"
