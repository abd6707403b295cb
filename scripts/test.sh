#!/usr/bin/env bash
# Sets up one virtual environment per supported transformers version and runs the tests in each.
# torch is installed first as the CPU build 2.13.0 so no multi-GB CUDA wheel is downloaded.
set -euo pipefail
cd "$(dirname "$0")/.."
for tf in 4.40.1 5.27.1; do
  venv=".venv-tf$tf"
  [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
  "$venv/bin/pip" install -q --disable-pip-version-check torch==2.13.0
  "$venv/bin/pip" install -q --disable-pip-version-check -e ".[dev,viz,libero,train]" "transformers==$tf"
  echo "== transformers $tf =="
  "$venv/bin/python" -m ruff check jnd_patch tests examples benchmarks
  MUJOCO_GL=egl "$venv/bin/python" -m pytest -q -p no:cacheprovider tests
done
