"""Train a planner.

    python train.py --config configs/care.py                 # paper sizes, default dataset
    python train.py --config configs/care.py:smoke           # tiny run (< 3 min on 2 CPU cores)
    python train.py --config configs/car.py --config.train.batch_size=64 --workdir runs/car-bs64

The run directory (default runs/<variant>[-smoke]) holds config.json, checkpoints/, best/,
metrics.jsonl and tb/. Re-running the same command resumes from the latest checkpoint; a
workdir holding a different config is refused. SIGTERM saves a checkpoint and exits.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from absl import app, flags
from ml_collections import config_flags

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", "configs/care.py", "config file (path[:preset])", lock_config=True)
flags.DEFINE_string("workdir", None, "run directory (default runs/<variant>[-smoke])")
flags.DEFINE_bool("resume", False, "require an existing checkpoint in --workdir (resume is automatic anyway)")
flags.DEFINE_bool("progress", True, "show a tqdm progress bar")


def main(argv):
    del argv
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.WARNING)  # orbax logs every save at INFO
    logging.getLogger("care_jax").setLevel(logging.INFO)
    import jax

    from care_jax.training import checkpoint as ckpt
    from care_jax.training.loop import maybe_initialize_distributed, train_and_evaluate

    from care_jax.training.config_check import ConfigError, check_config

    config = FLAGS.config
    try:
        check_config(config)
    except ConfigError as e:
        raise SystemExit(f"error: {e}") from None
    maybe_initialize_distributed()
    name = config_flags.get_config_filename(FLAGS["config"])
    smoke = ":smoke" in str(name) or any(a.startswith("--config") and ":smoke" in a for a in sys.argv)
    workdir = FLAGS.workdir or f"runs/{config.variant}{'-smoke' if smoke else ''}"
    if FLAGS.resume:
        if ckpt.latest_complete_step(ckpt.manager(Path(workdir) / ckpt.PERIODIC, config.train.keep)) is None:
            raise SystemExit(f"--resume: no checkpoint found in {workdir}/{ckpt.PERIODIC}")
    if jax.process_index() == 0:
        try:  # before any data or compilation: a refused or unwritable workdir fails in a second
            ckpt.write_or_check_config(Path(workdir), config)
        except (ValueError, OSError) as e:
            raise SystemExit(f"error: {e}") from None
    logging.getLogger("care_jax.train").info("devices: %s (process %d of %d); workdir %s", jax.devices(), jax.process_index(),
                 jax.process_count(), workdir)
    out = train_and_evaluate(config, workdir, progress=FLAGS.progress)
    logging.getLogger("care_jax.train").info("%s at step %d; best validation %s = %.4f; last validation %s", out["status"], out["step"],
                 config.train.get("best_metric", "task"), out["best_val"],
                 {k: round(v, 4) for k, v in out["val"].items()})
    # A preempted run (SIGTERM) has saved its checkpoint and exits 0, as a finished one does; the
    # log line above says which ("preempted at step N"), and rerunning the command resumes.


def _parse_flags(argv):
    """absl flag parsing; a bad --config override (unknown field, wrong type) exits with one line."""
    try:
        return FLAGS(argv)
    except flags.Error as e:
        raise SystemExit(f"error: {e}") from None
    except (AttributeError, KeyError, TypeError, ValueError) as e:  # raised by config_flags overrides
        msg = str(e).replace("\\'", "").replace("\\n", " ").replace("\n", " ").strip("'\" ")
        raise SystemExit(f"error: bad --config override ({type(e).__name__}: {msg})") from None


if __name__ == "__main__":
    app.run(main, flags_parser=_parse_flags)
