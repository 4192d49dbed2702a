"""The job runner of the experiments: child processes that a signal stops cleanly, one logged and
timed command (`run_logged`), the wall-time record, done markers, the pool that runs jobs on
pinned cores, and what the study and the scaling curve share (train.py commands, their relative
cost, the shared dataset build). experiments/run_study.py and experiments/scaling.py define what their jobs are;
everything about running them is here.

A job is a function `fn(core) -> message` that runs its commands with `run_logged` on the core
`run_pool` lends it. SIGTERM / SIGINT (`stop_on_signals`) pass SIGTERM on to the
running commands (train.py saves a checkpoint and exits 0, eval.py stops) and start nothing new; the
jobs then fail, their wall time is recorded, and re-running the same command resumes them.
"""

from __future__ import annotations

import ast
import concurrent.futures as cf
import contextlib
import dataclasses
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from care_jax.data.build import default_dataset

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
LOST_KEY = "lost_s"  # wall.json: seconds of stopped or failed attempts of commands that start over

RUNNING: set = set()  # the running child processes
_LOCK = threading.Lock()
STOPPING = threading.Event()


def subprocess_env() -> dict:
    """The environment of every command: the shared compilation cache, quiet TensorFlow logs, and the
    repository first on the import path (the commands import care_jax from this checkout)."""
    env = dict(os.environ)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path("~/.cache/care_jax/jax_cache").expanduser()))
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    env.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def run_child(cmd: list[str], log, env: dict) -> int:
    """Run one command with its output into the open file `log`; the exit status (143 without
    starting it once a stop was asked for)."""
    with _LOCK:
        if STOPPING.is_set():
            return 143
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        RUNNING.add(proc)
    try:
        return proc.wait()
    finally:
        with _LOCK:
            RUNNING.discard(proc)


def stop_children(signum, frame) -> None:
    """The signal handler: pass SIGTERM on to every running command, start nothing new."""
    STOPPING.set()
    with _LOCK:
        for proc in RUNNING:
            proc.send_signal(signal.SIGTERM)


@contextlib.contextmanager
def stop_on_signals(active: bool = True):
    """`stop_children` handles SIGTERM and SIGINT inside the block (not when `active` is False, e.g.
    for a dry run); the old handlers come back after it."""
    if not active:
        yield
        return
    old = [signal.signal(s, stop_children) for s in (signal.SIGTERM, signal.SIGINT)]
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old[0])
        signal.signal(signal.SIGINT, old[1])


def add_wall(path: Path, key: str, seconds: float) -> None:
    """Sum `seconds` into wall.json[key] (written atomically), with the number of attempts."""
    data = json.loads(path.read_text()) if path.exists() else {}
    data[key] = data.get(key, 0.0) + seconds
    data[f"{key}_attempts"] = data.get(f"{key}_attempts", 0) + 1
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)


def run_logged(cmd: list[str], log: Path, env: dict, core: int | None, dry: bool, wall: Path | None = None,
               key: str = "", starts_over: bool = False) -> None:
    """Run `cmd` (pinned to `core` where taskset exists) with its output appended to `log`, and add
    its seconds to wall.json[key]. A command that `starts_over` (eval.py: a stopped attempt keeps
    nothing) adds a stopped or failed attempt's seconds to wall.json[LOST_KEY] instead, so that
    `key` holds the attempt that finished. A dry run prints the command. Raises on a failure."""
    if core is not None and shutil.which("taskset"):
        cmd = ["taskset", "-c", str(core)] + cmd
    if dry:
        sys.stdout.write(" ".join(cmd) + "\n")
        return
    if STOPPING.is_set():
        raise RuntimeError("stopped before it started")
    log.parent.mkdir(parents=True, exist_ok=True)
    t0, rc = time.time(), None
    try:
        with open(log, "a") as f:
            f.write(f"\n$ {' '.join(cmd)}\n")
            f.flush()
            rc = run_child(cmd, f, env)
    finally:
        if wall is not None:
            add_wall(wall, LOST_KEY if starts_over and rc != 0 else key, time.time() - t0)
    if rc != 0:
        raise RuntimeError(f"command failed (exit {rc}); see {log}:\n  {' '.join(cmd)}")


def run_training(cmd: list[str], folder: Path, marker: str, want: int, reached, log: Path, env: dict,
                 core: int | None, dry: bool) -> None:
    """Run a train.py command and mark its run directory done (`folder/marker`) once `reached()`, the
    step it got to, is `want`: train.py exits 0 also when a SIGTERM stopped it early."""
    t0 = time.time()
    run_logged(cmd, log, env, core, dry, folder / "wall.json", "train_s")
    if dry:
        return
    got = reached()
    if got < want:
        raise RuntimeError(f"train.py stopped at step {got} of {want}; re-run the same command to resume")
    (folder / marker).write_text(f"{time.time() - t0:.0f} s\n")


def apply_overrides(cfg, overrides) -> None:
    """"section.field=value" strings into a ConfigDict, values read as Python literals (else text),
    as train.py's --config.section.field=value reads them."""
    for o in overrides:
        key, _, text = o.partition("=")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        *path, field = key.split(".")
        node = cfg
        for part in path:
            node = node[part]
        node[field] = value


def run_pool(named: list, jobs: int, dry: bool) -> list[str]:
    """Run every (name, fn) of `named`, fn(core) -> message, on `jobs` worker slots (each pinned to
    a core where taskset exists: a job takes a core from the pool and puts it back), in the given
    start order; print each result as it ends; the names of the failed ones."""
    cores: queue.Queue = queue.Queue()
    ncpu = os.cpu_count() or 1
    for i in range(max(1, jobs)):
        cores.put(i % ncpu if jobs <= ncpu else None)

    def on_core(fn):
        core = cores.get()
        try:
            return fn(core)
        finally:
            cores.put(core)

    failed, t0, todo = [], time.time(), list(named)
    with cf.ThreadPoolExecutor(1 if dry else max(1, jobs)) as ex:  # dry run: in order
        futs = {ex.submit(on_core, fn): name for name, fn in todo}
        for i, f in enumerate(cf.as_completed(futs), 1):
            try:
                msg = f.result()
            except Exception as e:  # reported; the other jobs go on
                msg = f"{futs[f]}: FAILED: {e}"
                failed.append(futs[f])
            print(f"[{i}/{len(todo)} {time.time() - t0:6.0f} s] {msg}", flush=True)
    return failed


def train_cost(steps: int, width: int) -> float:
    """Relative cost of a training run: steps x (width / 32)^1.25 (width 64 measured ~2.4x width 32
    per step on the scaling curve)."""
    return steps * (width / 32) ** 1.25


def train_cmd(config_spec: str, workdir: Path, seed: int, overrides) -> list[str]:
    """The train.py command of one run: the config, its seed (model and data order), the overrides."""
    return [PY, "train.py", f"--config={config_spec}", f"--workdir={workdir}", "--noprogress", f"--config.seed={seed}",
            f"--config.data.shuffle_seed={seed}"] + [f"--config.{o}" for o in overrides]


def build_dataset(cfg) -> None:
    """The shared dataset of `cfg`, once, with every core (parallel training runs would race to build it)."""
    cfg.data.workers = max(1, os.cpu_count() or 1)
    print(f"dataset: {default_dataset(cfg)}", flush=True)


def int_list(text: str) -> tuple:
    """"0,1, 2" -> (0, 1, 2) (the comma lists of the command lines)."""
    return tuple(int(x) for x in text.split(",") if x.strip())


def check_overrides(overrides, where: str, scene_sections, cfg=None) -> None:
    """Each override is section.field=value outside the sections that shape the scored scenes (which
    must stay those of every other planner) and, given the default config `cfg`, names one of its
    fields. `where` starts the error ("run_study: --set")."""
    for o in overrides:
        key = o.partition("=")[0]
        if "=" not in o or "." not in key:
            raise SystemExit(f"{where} {o!r}: expected section.field=value")
        section, _, field = key.partition(".")
        if section in scene_sections:
            raise SystemExit(f"{where} {o!r}: the {'/'.join(scene_sections)} sections shape the scored scenes, "
                             "which must stay those of every other planner")
        if cfg is not None and (section not in cfg or field.split(".")[0] not in cfg[section]):
            raise SystemExit(f"{where} {o!r}: no config field {key}")


def merge_recorded(path: Path, record, grow: tuple, prog: str, what: str):
    """The record (a frozen dataclass) to keep in `path` (JSON): a folder holds one recipe, so every
    field but those in `grow` must match what the file already holds; the `grow` fields (tuples)
    accumulate, so that a later call with more seeds or budgets extends the same folder."""
    if not path.exists():
        return record
    old, new = json.loads(path.read_text()), dataclasses.asdict(record)
    norm = lambda v: list(v) if isinstance(v, tuple) else v  # noqa: E731
    diff = [
        f"{k}: {old.get(k)!r} there, {norm(v)!r} now" for k, v in new.items() if k not in grow and norm(v) != old.get(k)
    ]
    if diff:
        raise SystemExit(f"{prog}: {path.parent} holds another {what} ({'; '.join(diff)}); use another --runs-dir")
    return dataclasses.replace(record, **{k: tuple(sorted(set(old.get(k, ())) | set(new[k]))) for k in grow})
