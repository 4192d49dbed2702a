"""Score planners open-loop and closed-loop: `python eval.py --ckpt RUN_DIR [--ckpt ...]` (the
installed command is `care-eval`; both run care_jax.cli.evaluate.main, whose docstring and
`--help` list the options; see docs/eval.md)."""

import sys

from care_jax.cli.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
