"""The closed-loop failure analysis of one checkpoint (care_jax.evaluation.diagnose, whose
docstring says what it writes):

    python -m experiments.diagnose RUN --split test-random --per-type 4 --out diag_out
"""

import sys

from care_jax.evaluation import diagnose

if __name__ == "__main__":
    sys.exit(diagnose.main(command="python -m experiments.diagnose"))
