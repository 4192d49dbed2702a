#!/usr/bin/env bash
# The main job: train CARE Planner on the built-in synthetic data (creates/reuses .venv).
# Extra arguments go to train.py, e.g. `--config configs/care.py:smoke`.
source "$(dirname "$0")/_env.sh"
if [ ! -f train.py ]; then
  echo "train.py has not landed yet; running the risk-module demo instead" >&2
  exec python -m care_jax.demo
fi
if [ "$#" -eq 0 ]; then set -- --config configs/care.py; fi
exec python train.py "$@"
