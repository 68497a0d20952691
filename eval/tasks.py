"""The experiment's task graph: tasks with dependencies, run on a Dask cluster (a LocalCluster of this machine's
cores by default, or an existing one), each on one thread."""
from __future__ import annotations

import logging
import os
import re
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Iterator

import torch
from threadpoolctl import threadpool_limits

if TYPE_CHECKING:
    from distributed import Client, LocalCluster


def worker_count(workers: int) -> int:
    return max(1, workers or os.cpu_count() or 1)


@dataclass(frozen=True)
class Task:
    """One unit of an experiment's work: fn(*args) once the tasks at the indices `after` have finished. `args` may
    be a callable returning them, called (in the calling process) when the task starts: inputs that earlier tasks
    write to disk; `done` gets the result in the calling process (e.g. to save it)."""
    name: str
    fn: Callable
    args: tuple | Callable[[], tuple] = ()
    after: tuple[int, ...] = ()
    done: Callable[[object], None] | None = None


class TaskFailed(RuntimeError):
    """A task raised: the message names it, the error it raised is the cause."""


def _one_thread(fn: Callable, *args):
    """fn(*args) on one torch and one BLAS thread. Tasks run side by side, one per core: two processes with a
    2-thread BLAS pool each spin against each other on 2 cores (an LDA fit took ~90 s beside another, 15 s alone).
    Every task runs so, in a worker or not, so a result never depends on how many ran at once (BLAS and eigh sum
    in an order set by their thread count)."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(1):
            return fn(*args)
    finally:
        torch.set_num_threads(prev)


def _on_worker(cwd: str, fn: Callable, *args):
    """A task on a Dask worker: in the client's working directory (the run and word caches may be relative
    paths: runs/, cache/), on one thread. The worker must see the client's files at the same paths."""
    if os.getcwd() != cwd:
        os.chdir(cwd)
    return _one_thread(fn, *args)


@contextmanager
def local_cluster(workers: int) -> Iterator["LocalCluster"]:
    """A Dask LocalCluster on this machine of `workers` worker processes of one thread each (loopback only, no
    dashboard, no logs: a failed task's error reaches the caller as TaskFailed), closed on exit, its processes
    ended (on an error or Ctrl-C too)."""
    import dask
    import distributed   # here: an in-process run (a test, a small rerun) never starts it
    environ = dict(os.environ)   # the nannies set their workers' variables in this process too: put back after
    quiet = logging.getLogger("distributed")   # its scheduler logs here at INFO, whatever the CLI's own level
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)
    try:
        # the nannies' MALLOC_TRIM_THRESHOLD_ (glibc then maps and unmaps every large array afresh) made an LDA
        # fit 2-3x slower in a worker than in this process; the thread counts they set (1) are ours anyway
        with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}), \
                distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                         dashboard_address=None, silence_logs=logging.CRITICAL, memory_limit=0,
                                         # its HTTP server (health, metrics) on a free port: two clusters at once
                                         scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}) as cluster:
            yield cluster
    finally:
        quiet.setLevel(level)
        os.environ.clear()
        os.environ.update(environ)


@contextmanager
def _dask_client(workers: int, scheduler: str | None = None) -> Iterator["Client"]:
    """A Dask client, closed on exit: of the cluster whose scheduler is at `scheduler` (tcp://HOST:PORT), or of a
    local_cluster(workers) of its own. An existing cluster's workers are best started without Dask's
    MALLOC_TRIM_THRESHOLD_ (`distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_: null` in their Dask
    config; see local_cluster)."""
    from distributed import Client
    if scheduler:
        with Client(scheduler, set_as_default=False) as client:
            yield client
        return
    with local_cluster(workers) as cluster, Client(cluster, set_as_default=False) as client:
        yield client


def run_tasks(tasks: list[Task], workers: int, progress: Callable[[str], None] = print,
              scheduler: str | None = None) -> list:
    """Every task once those it comes after have finished; results in task order. On a Dask cluster: the one at
    `scheduler`, else a LocalCluster of `workers` single-threaded processes; in this process, in list order, when
    `workers` <= 1 or there is one task (and no `scheduler`). Ready tasks start in list order."""
    for i, t in enumerate(tasks):
        if any(not 0 <= j < i for j in t.after):
            raise ValueError(f"task {t.name!r} must come after tasks listed before it, got {t.after}")
    out: list = [None] * len(tasks)
    finished: set[int] = set()
    began: dict[int, float] = {}   # wall clock at hand-over: with a task per worker thread, when it starts

    def finish(i: int, result) -> None:
        out[i] = result
        finished.add(i)
        if tasks[i].done is not None:
            tasks[i].done(result)
        progress(f"{tasks[i].name} done in {time.perf_counter() - began[i]:.1f} s ({len(finished)}/{len(tasks)})")

    def failed(t: Task, e: Exception) -> TaskFailed:
        return TaskFailed(f"task {t.name!r} failed: {type(e).__name__}: {e}")

    def call(t: Task) -> tuple:
        try:
            return (t.fn, *(t.args() if callable(t.args) else t.args))
        except Exception as e:   # its inputs, read in this process
            raise failed(t, e) from e
    if not tasks:
        return out
    if scheduler is None and (workers <= 1 or len(tasks) <= 1):
        for i, t in enumerate(tasks):
            began[i] = time.perf_counter()
            job = call(t)
            try:
                result = _one_thread(*job)
            except Exception as e:
                raise failed(t, e) from e
            finish(i, result)
        return out
    from distributed import as_completed
    with _dask_client(min(workers, len(tasks)), scheduler) as client:
        cwd, running, arrived = os.getcwd(), {}, as_completed(loop=client.loop)
        waiting = list(range(len(tasks)))
        try:
            while waiting or running:
                # a task per worker thread in flight: a worker starts what it holds as soon as it is free, so a task
                # handed over early (the next dataset's robots) would go ahead of one listed before it that is
                # ready later (this dataset's LDA fits)
                slots = max(1, sum(client.nthreads().values())) - len(running)
                for i in [i for i in waiting if finished.issuperset(tasks[i].after)][:slots]:
                    waiting.remove(i)
                    began[i] = time.perf_counter()
                    key = f"{re.sub(r'[^A-Za-z0-9_.]+', '_', tasks[i].name)}-{uuid.uuid4().hex}"
                    f = client.submit(_on_worker, cwd, *call(tasks[i]), key=key, pure=False,
                                      priority=len(tasks) - i)
                    running[f] = i
                    arrived.add(f)
                f = next(arrived)
                i = running.pop(f)
                try:
                    result = f.result()
                except Exception as e:
                    raise failed(tasks[i], e) from e
                finish(i, result)
        finally:
            for f in running:
                f.cancel()
    return out


def add_scheduler_argument(ap) -> None:
    """--scheduler, the same on every CLI that runs a task graph."""
    ap.add_argument("--scheduler", metavar="ADDRESS", default=None,
                    help="run the tasks on the Dask cluster whose scheduler is at ADDRESS (tcp://HOST:PORT; its "
                         "workers must see these paths) instead of a LocalCluster of this machine's cores")


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)
