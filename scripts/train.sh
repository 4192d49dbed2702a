#!/usr/bin/env bash
# Train CARE Planner on the built-in synthetic data (creates/reuses .venv).
# Extra arguments go to train.py, e.g. `--config configs/care.py:smoke`.
source "$(dirname "$0")/_env.sh"
if [ "$#" -eq 0 ]; then set -- --config configs/care.py; fi
exec python train.py "$@"
