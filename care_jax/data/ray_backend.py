"""Ray backend for the dataset build: run independent tasks on a Ray cluster (or a local one).

    run_tasks_ray(fn, tasks, address=None) -> [fn(task) for task in tasks]   (same order)

`fn` must be picklable (a module-level function or a functools.partial of one); each task is passed
as the single argument. `address` (or $RAY_ADDRESS) names an existing cluster ("auto", "ray://host:
10001", "host:6379"); without one a local Ray instance is started with `num_cpus` CPUs (default:
all) and shut down again afterwards. Locally started workers get this checkout on their PYTHONPATH
so they import the same care_jax; on a remote cluster care_jax must be installed there.

A task that raises re-raises its own exception here (the first failure Ray reports), after the
remaining tasks were cancelled. `max_in_flight` bounds the submitted-but-unfinished tasks
(default 2 x the cluster's CPUs) so that a long task list does not flood the object store.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Iterable

_REPO = str(Path(__file__).resolve().parents[2])


def _import_ray():
    try:
        import ray  # noqa: F401
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("the Ray backend needs the 'ray' package: pip install 'ray>=2.9'") from e
    return ray


def run_tasks_ray(fn: Callable[[Any], Any], tasks: Iterable[Any], address: str | None = None,
                  num_cpus: int | None = None, max_in_flight: int | None = None,
                  num_cpus_per_task: float = 1.0) -> list:
    """Results of fn(task) for every task, in task order, computed by Ray workers."""
    ray = _import_ray()
    tasks = list(tasks)
    if not tasks:
        return []
    address = address or os.environ.get("RAY_ADDRESS") or None
    started = False
    if not ray.is_initialized():
        pypath = os.pathsep.join(p for p in [_REPO, os.environ.get("PYTHONPATH", "")] if p)
        kwargs: dict = {"include_dashboard": False, "log_to_driver": True, "configure_logging": False}
        if address:
            kwargs["address"] = address
        else:
            kwargs["num_cpus"] = num_cpus
            kwargs["runtime_env"] = {"env_vars": {"PYTHONPATH": pypath}}
        ray.init(**kwargs)
        started = True
    try:
        remote = ray.remote(num_cpus=num_cpus_per_task, max_retries=0)(_call)
        fn_ref = ray.put(fn)
        limit = max_in_flight or max(1, int(2 * ray.cluster_resources().get("CPU", 1)))
        refs: list = [None] * len(tasks)
        pending: dict = {}
        results: list = [None] * len(tasks)
        nxt = 0
        while nxt < len(tasks) or pending:
            while nxt < len(tasks) and len(pending) < limit:
                refs[nxt] = remote.remote(fn_ref, tasks[nxt])
                pending[refs[nxt]] = nxt
                nxt += 1
            ready, _ = ray.wait(list(pending), num_returns=1)
            for r in ready:
                i = pending.pop(r)
                try:
                    results[i] = ray.get(r)
                except ray.exceptions.RayTaskError as e:
                    for other in pending:
                        ray.cancel(other, force=True)
                    cause = e.as_instanceof_cause()
                    raise cause from None
        return results
    finally:
        if started:
            ray.shutdown()


def _call(fn, task):
    return fn(task)
