"""The command-line programs (console commands of pyproject.toml; the repository's train.py and
eval.py call the same functions):

    care-train       care_jax.cli.train.main      (= python train.py)
    care-eval        care_jax.cli.evaluate.main   (= python eval.py)
    care-build-data  care_jax.data.build.main     (= python -m care_jax.data.build)
"""

import os
import tempfile

# chex (through absl.testing) asks tempfile for its directory at import time, and tempfile finds
# one by writing a probe file: on a full or read-only disk the import would die with a traceback
# before the program can say what is wrong. Name the directory without probing; the first real
# write then fails with the program's own one-line error (e.g. "workdir ... is not writable").
if tempfile.tempdir is None:
    tempfile.tempdir = os.environ.get("TMPDIR") or "/tmp"
