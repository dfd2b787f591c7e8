"""Run a set of independent tasks (GP runs, samplings, recordings, diagnoses) on Dask distributed.

The one place where gprobot spreads work over processes or machines.  A *task* is a JSON-able
dict of inputs and a *task function* maps it to a result; the task function must depend on its
inputs only (any seed is one of the inputs), so the results are the same whatever runs them:
one worker, many, a cluster, or a rerun.

Where the tasks run (:func:`connect`):

* default: an embedded ``LocalCluster`` on this machine, one worker *process* per core, one
  thread each; nothing to set up;
* ``scheduler="tcp://HOST:PORT"`` or the environment variable ``GPROBOT_SCHEDULER``: an
  existing cluster (``docs/cluster.md`` says how to start one);
* ``scheduler="inline"``: one after another in this process, without Dask (debugging).

What :func:`run_tasks` guarantees:

* finished tasks are cached one file each (JSON or npz), written by the client, so workers
  need no shared file system; a rerun skips them and starts no cluster when all are cached;
* a task that raises is reported with its inputs (:class:`TasksFailed`) after all the others
  have finished and been cached;
* a worker process that dies has its task run again elsewhere (Dask's scheduler does this, up
  to ``distributed.scheduler.allowed-failures`` times);
* numba runs ``threads`` threads per task (default 1 on a cluster), so N workers use N cores;
* a tqdm bar counts over all tasks, and the dashboard address is printed.

Nothing here imports Dask or numba at module import (the CLI's ``--help`` stays fast).
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import traceback
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from .errors import GprobotError, UsageError

#: environment variable naming the scheduler of an existing cluster
SCHEDULER_ENV = "GPROBOT_SCHEDULER"
#: the scheduler value that runs tasks in this process, without Dask
INLINE = "inline"
#: seconds to wait for a scheduler to answer before giving up with a clear message
CONNECT_TIMEOUT_S = 5.0

Task = dict


# --------------------------------------------------------------------------- result stores
class JsonStore:
    """One JSON file per finished task."""

    suffix = ".json"

    def save(self, path: Path, result: Any) -> None:
        _atomic_write(path, json.dumps(result, default=json_default).encode())

    def load(self, path: Path) -> Any:
        return json.loads(path.read_text())


class NpzStore:
    """One compressed ``.npz`` per finished task (a dict of arrays)."""

    suffix = ".npz"

    def save(self, path: Path, result: dict) -> None:
        import io
        import numpy as np
        buf = io.BytesIO()
        np.savez_compressed(buf, **result)
        _atomic_write(path, buf.getvalue())

    def load(self, path: Path) -> dict:
        import numpy as np
        with np.load(path, allow_pickle=False) as z:
            return dict(z)


JSON = JsonStore()
NPZ = NpzStore()


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def json_default(o):
    """``json.dumps(default=...)`` for the numpy scalars and arrays and the paths in tasks and results."""
    import numpy as np
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, (np.ndarray, np.bool_)):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-able: {type(o).__name__}")


def task_key(task: Task) -> str:
    """A name for a task made from its inputs only: sha256 (16 hex) of its canonical JSON."""
    text = json.dumps(task, sort_keys=True, separators=(",", ":"), default=json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# --------------------------------------------------------------------------- failures
@dataclass(frozen=True)
class TaskFailure:
    """A task that raised: its inputs, the error in one line, and the worker's traceback."""

    key: str
    task: Task
    error: str
    traceback: str = ""

    def line(self) -> str:
        return f"{self.key} {json.dumps(self.task, sort_keys=True, default=json_default)}: {self.error}"


class TasksFailed(GprobotError):
    """Some tasks raised; the others finished (and are cached).  ``failures`` lists them."""

    def __init__(self, failures: Sequence[TaskFailure], total: int):
        self.failures = tuple(failures)
        shown = "; ".join(f.line() for f in self.failures[:5])
        more = f"; and {len(self.failures) - 5} more" if len(self.failures) > 5 else ""
        super().__init__(f"{len(self.failures)} of {total} tasks run failed: {shown}{more}",
                         hint="the other tasks finished and are cached; a rerun runs only the failed ones")


# --------------------------------------------------------------------------- clusters
def default_workers() -> int:
    """Worker processes of a local cluster: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:      # not Linux
        return max(1, os.cpu_count() or 1)


def scheduler_address(scheduler: str | None) -> str | None:
    """The scheduler asked for: the argument, else ``$GPROBOT_SCHEDULER``, else None (local)."""
    s = scheduler if scheduler else os.environ.get(SCHEDULER_ENV, "")
    s = s.strip()
    return s or None


def _say(msg: str, quiet: bool) -> None:
    if not quiet:
        print(f"dask: {msg}", file=sys.stderr, flush=True)


def _dashboard(client) -> str:
    import importlib.util
    if importlib.util.find_spec("bokeh") is None:
        return "no dashboard (install bokeh for it: pip install 'gprobot[dashboard]')"
    return f"dashboard {client.dashboard_link}"


@contextmanager
def connect(scheduler: str | None = None, workers: int | None = None, threads: int | None = None,
            quiet: bool = False, timeout_s: float = CONNECT_TIMEOUT_S) -> Iterator[Any]:
    """A ``distributed.Client`` for the cluster asked for (None for ``inline``); closed on exit.

    ``scheduler``: an address (``tcp://HOST:PORT``), ``"inline"``, or None: ``$GPROBOT_SCHEDULER``
    if set, else a new local cluster of ``workers`` processes (default: one per core), one
    thread each.  ``threads`` (default 1) is only reported here: :func:`run_tasks` sets numba's
    threads in each task.
    """
    address = scheduler_address(scheduler)
    if address == INLINE:
        _say("running tasks inline in this process (no cluster)", quiet)
        yield None
        return
    import logging
    from distributed import Client
    if address is not None:
        try:
            client = Client(address, timeout=f"{timeout_s}s", set_as_default=False)
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            raise UsageError(f"no Dask scheduler answers at {address!r} within {timeout_s:g} s "
                             f"({' '.join(str(exc).split()) or type(exc).__name__})",
                             hint=f"start one with 'dask scheduler', or unset --scheduler/${SCHEDULER_ENV} "
                                  "for a local cluster") from None
        n = len(client.scheduler_info().get("workers", {}))
        _say(f"cluster at {address}, {n} worker(s) now; {_dashboard(client)}", quiet)
        try:
            yield client
        finally:
            client.close()
        return
    from distributed import LocalCluster
    n = default_workers() if workers is None else int(workers)
    if n < 1:
        raise UsageError(f"workers must be at least 1, got {n}")
    t = 1 if threads is None else int(threads)
    # numba's thread count is set per task (numba.set_num_threads in _call), not through
    # NUMBA_NUM_THREADS: the nanny sets its env only after the worker process has started, when
    # a script's imports may already have loaded numba, and numba refuses a changed value then
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)
    try:
        client = Client(cluster, set_as_default=False)
        try:
            _say(f"local cluster, {n} worker process(es) x 1 thread, numba {t} thread(s) per task; "
                 f"{_dashboard(client)}", quiet)
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


# --------------------------------------------------------------------------- running
def _set_numba_threads(threads: int | None) -> None:
    if threads is None:
        return
    import numba
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))


def _call(fn: Callable[[Task], Any], task: Task, threads: int | None) -> Any:
    """What a worker runs: ``fn(task)`` with numba limited to ``threads`` in this thread."""
    _set_numba_threads(threads)
    return fn(task)


def _ship_by_value(fn: Callable) -> None:
    """Send a task function defined outside the installed package (a script, a test) by value,
    with the modules beside its file (a script's ``_common``), so that workers on other
    machines need only the ``gprobot`` package, not the scripts' folder on their path."""
    name = getattr(fn, "__module__", None) or "__main__"
    if name.split(".")[0] == "gprobot":
        return
    import cloudpickle
    mod = sys.modules.get(name)
    where = getattr(mod, "__file__", None)
    if where is None:
        return
    folder = Path(where).resolve().parent
    if {"site-packages", "dist-packages"} & set(folder.parts):
        return                                   # an installed module: the workers have it too
    for other in list(sys.modules.values()):
        f = getattr(other, "__file__", None)
        if (other is not None and f and other.__name__ not in ("__main__", "__mp_main__")
                and other.__name__.split(".")[0] != "gprobot" and Path(f).resolve().parent == folder):
            cloudpickle.register_pickle_by_value(other)


def _path_for(cache, store, key: str, task: Task) -> Path | None:
    if cache is None:
        return None
    if callable(cache):
        return Path(cache(task))
    return Path(cache) / f"{key}{store.suffix}"


def load_cached(tasks: Sequence[Task], cache, key: Callable[[Task], str] | None = None,
                store=JSON) -> list:
    """The cached results of ``tasks`` (None where a task has not finished), in task order."""
    key = key or task_key
    out = []
    for t in tasks:
        path = _path_for(cache, store, key(t), t)
        out.append(store.load(path) if path is not None and path.exists() else None)
    return out


def run_tasks(fn: Callable[[Task], Any], tasks: Sequence[Task], *, cache=None,
              key: Callable[[Task], str] | None = None, store=JSON, desc: str = "tasks",
              unit: str = "task", weight: Callable[[Task], int] | None = None,
              scheduler: str | None = None, workers: int | None = None, threads: int | None = None,
              client=None, progress: bool = True, quiet: bool = False,
              raise_on_failure: bool = True) -> list:
    """Run ``fn`` on every task and return the results in task order.

    ``cache``: a folder (one file ``key(task) + store.suffix`` per task), a function task ->
    path, or None (nothing cached).  ``key`` names a task (default :func:`task_key`); two
    tasks with the same key are run once.  ``store``: :data:`JSON` or :data:`NPZ`.
    ``weight(task)`` is what the bar counts per task (default 1).  ``client``: an open
    ``distributed.Client`` to use; otherwise :func:`connect` (``scheduler``, ``workers``,
    ``threads``) opens one only if some task is not cached, and runs a single remaining task
    inline unless a scheduler was asked for.  ``threads`` (numba threads per task; None = 1
    on a cluster, numba's default inline) never changes results.

    Tasks that raise: the others still finish and are cached; then :class:`TasksFailed` is
    raised (``raise_on_failure``), or their slots hold a :class:`TaskFailure`.
    """
    from tqdm import tqdm
    key = key or task_key
    tasks = list(tasks)
    for t in tasks:
        if not isinstance(t, dict):
            raise TypeError(f"a task must be a dict of its inputs, got {type(t).__name__}")
    w = weight or (lambda t: 1)
    results: list = [None] * len(tasks)
    todo: dict[str, list[int]] = {}
    paths: dict[str, Path | None] = {}
    for i, t in enumerate(tasks):
        k = key(t)
        path = _path_for(cache, store, k, t)
        if path is not None and path.exists():
            results[i] = store.load(path)
        else:
            todo.setdefault(k, []).append(i)
            paths[k] = path
    total = sum(w(t) for t in tasks)
    left = sum(w(tasks[i]) for idx in todo.values() for i in idx)
    failures: list[TaskFailure] = []
    bar = tqdm(total=total, initial=total - left, desc=desc, unit=unit, file=sys.stderr,
               dynamic_ncols=True, disable=not progress)

    def finished(k: str, result: Any = None, failure: TaskFailure | None = None) -> None:
        if failure is None and paths[k] is not None:
            store.save(paths[k], result)
        for i in todo[k]:
            results[i] = failure if failure is not None else result
            bar.update(w(tasks[i]))
        if failure is not None:
            failures.append(failure)
            bar.write(f"task failed: {failure.line()}", file=sys.stderr)

    try:
        if todo:
            inline_one = client is None and len(todo) == 1 and scheduler_address(scheduler) is None
            if client is not None:
                _run_on(client, fn, tasks, todo, 1 if threads is None else threads, finished)
            elif inline_one or scheduler_address(scheduler) == INLINE:
                if scheduler_address(scheduler) == INLINE:
                    _say("running tasks inline in this process (no cluster)", quiet)
                _run_inline(fn, tasks, todo, threads, finished)
            else:
                with connect(scheduler, workers, threads, quiet=quiet) as c:
                    _run_on(c, fn, tasks, todo, 1 if threads is None else threads, finished)
    finally:
        bar.close()
    if failures and raise_on_failure:
        raise TasksFailed(failures, len(todo))
    return results


def _failure(k: str, task: Task, exc: BaseException, tb) -> TaskFailure:
    text = "".join(traceback.format_exception(type(exc), exc, tb)) if tb is not None else ""
    return TaskFailure(k, task, f"{type(exc).__name__}: {' '.join(str(exc).split())}", text)


def _run_inline(fn, tasks, todo, threads, finished) -> None:
    for k, idx in todo.items():
        try:
            r = _call(fn, tasks[idx[0]], threads)
        except Exception as exc:  # noqa: BLE001 - reported with the task's inputs
            finished(k, failure=_failure(k, tasks[idx[0]], exc, exc.__traceback__))
        else:
            finished(k, r)


def _run_on(client, fn, tasks, todo, threads, finished) -> None:
    from distributed import as_completed
    _ship_by_value(fn)
    import uuid
    # Dask keys are for display only (the dashboard); the nonce keeps two calls apart
    prefix = f"{getattr(fn, '__qualname__', 'task')}-{uuid.uuid4().hex[:8]}"
    futures = {}
    for k, idx in todo.items():
        f = client.submit(_call, fn, tasks[idx[0]], threads, key=f"{prefix}-{k}", pure=False)
        futures[f.key] = (k, f)
    try:
        for f in as_completed([f for _, f in futures.values()], loop=client.loop):
            k, _ = futures[f.key]
            if f.status == "finished":
                finished(k, f.result())
            else:                           # an error, or KilledWorker after repeated deaths
                try:
                    exc, tb = f.exception(), f.traceback()
                except BaseException as e:  # noqa: BLE001 - cancelled: no exception to fetch
                    exc, tb = e, None
                finished(k, failure=_failure(k, tasks[todo[k][0]], exc, tb))
            f.release()
    except BaseException:
        client.cancel([f for _, f in futures.values()])
        raise
