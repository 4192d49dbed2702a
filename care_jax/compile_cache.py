"""The persistent JAX compilation cache of the command-line programs (care-train, care-eval,
care-build-data): a second run of the same config loads its compiled programs from disk instead of
compiling them again. Enabled by those entry points only, never on `import care_jax`.

    CARE_JAX_COMPILE_CACHE=0          off (also: --no-compile-cache)
    CARE_JAX_COMPILE_CACHE=/some/dir  this directory
    unset                             ~/.cache/care_jax/jax
A JAX_COMPILATION_CACHE_DIR set by the user is left as it is.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

ENV = "CARE_JAX_COMPILE_CACHE"
DEFAULT_DIR = "~/.cache/care_jax/jax"
OFF = ("0", "off", "false", "no")
# Programs that compile faster than this are not written (JAX's default is 1 s; most of a run's
# start-up is many programs of 0.1-1 s each on a small CPU).
MIN_COMPILE_SECS = 0.1


def cache_dir(enabled: bool = True) -> Path | None:
    """The cache directory these settings ask for, or None when off."""
    value = os.environ.get(ENV, "").strip()
    if not enabled or value.lower() in OFF:
        return None
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    return Path(value if value and value.lower() not in ("1", "on", "true", "yes") else DEFAULT_DIR).expanduser()


def enable(enabled: bool = True) -> Path | None:
    """Turn the cache on (before the first compilation of this process) and return its directory.
    Also exported in the environment, so worker processes spawned later use it too."""
    path = cache_dir(enabled)
    if path is None:
        return None
    path.mkdir(parents=True, exist_ok=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(path)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", str(MIN_COMPILE_SECS))
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
    return path
