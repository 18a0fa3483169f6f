#!/usr/bin/env bash
# Install the LIBERO profile into a folder of its own (default: .libero/ in the repository, git-ignored).
#
#   scripts/install_libero.sh [DIR]
#
# The project's venv stays as it is: the folder is put first on PYTHONPATH when LIBERO is needed
# (scripts/with_libero.sh <command>, or TORCHRL_SKILLS_LIBERO_PATH=DIR for torchrl_skills.envs.libero),
# so its robosuite 1.4.0 shadows the venv's 1.5.2 in that process only. About 800 MB, mostly assets.
# PYTHON picks the interpreter whose pip runs (default: the repository's .venv).
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
dir="${1:-$repo/.libero}"
python="${PYTHON:-$repo/.venv/bin/python}"
mkdir -p "$dir"
"$python" -m pip install --target "$dir" --no-deps --upgrade -r "$repo/requirements-libero.txt"
echo "LIBERO profile installed in $dir; run commands with: scripts/with_libero.sh <command>"
