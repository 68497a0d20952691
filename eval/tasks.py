"""The experiment's task graph: tasks with dependencies, run side by side on one thread each."""
from __future__ import annotations

import multiprocessing
import os
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Callable

import torch
from threadpoolctl import threadpool_limits


def worker_count(workers: int) -> int:
    return max(1, workers or os.cpu_count() or 1)


@dataclass(frozen=True)
class Task:
    """One unit of an experiment's work: fn(*args) once the tasks at the indices `after` have finished. `args` may
    be a callable returning them, called when the task starts (inputs that earlier tasks write to disk); `done`
    gets the result in the calling process (e.g. to save it)."""
    name: str
    fn: Callable
    args: tuple | Callable[[], tuple] = ()
    after: tuple[int, ...] = ()
    done: Callable[[object], None] | None = None


def one_thread(fn: Callable, *args):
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


def run_tasks(tasks: list[Task], workers: int, progress: Callable[[str], None] = print) -> list:
    """Every task once those it comes after have finished, `workers` spawned processes at a time (in this process,
    in list order, when 1); ready tasks start in list order. Results in task order."""
    for i, t in enumerate(tasks):
        if any(not 0 <= j < i for j in t.after):
            raise ValueError(f"task {t.name!r} must come after tasks listed before it, got {t.after}")
    out: list = [None] * len(tasks)
    finished: set[int] = set()
    began: dict[int, float] = {}   # wall clock at hand-over: with at most `workers` in flight, when it starts

    def finish(i: int, result) -> None:
        out[i] = result
        finished.add(i)
        if tasks[i].done is not None:
            tasks[i].done(result)
        progress(f"{tasks[i].name} done in {time.perf_counter() - began[i]:.1f} s ({len(finished)}/{len(tasks)})")

    def call(t: Task) -> tuple:
        return (t.fn, *(t.args() if callable(t.args) else t.args))
    if workers <= 1 or len(tasks) <= 1:
        for i, t in enumerate(tasks):
            began[i] = time.perf_counter()
            finish(i, one_thread(*call(t)))
        return out
    waiting, running = list(range(len(tasks))), {}
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        while waiting or running:
            # at most `workers` in flight: the pool runs what it is given first come first served, so a task
            # handed over early (the next dataset's robots) would go ahead of one listed before it that is
            # ready later (this dataset's LDA fits)
            for i in [i for i in waiting if finished.issuperset(tasks[i].after)][:workers - len(running)]:
                waiting.remove(i)
                began[i] = time.perf_counter()
                running[pool.submit(one_thread, *call(tasks[i]))] = i
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for f in done:
                finish(running.pop(f), f.result())
    return out


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)
