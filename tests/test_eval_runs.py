"""The experiment's task runner: dependencies honoured, results in task order, the same in-process or on a Dask
cluster (a 2-worker LocalCluster, as a machine of 2 cores gets by default)."""
import json
import time
from pathlib import Path

import pytest

from eval.tasks import Task, TaskFailed, local_cluster, run_tasks


@pytest.fixture(scope="module")
def scheduler():
    """One 2-worker LocalCluster for the module's tests (its address, as --scheduler gives it)."""
    with local_cluster(2) as cluster:
        yield cluster.scheduler_address


@pytest.fixture(params=["in-process", "dask"])
def where(request):
    """(workers, scheduler) of run_tasks: in this process, or on the module's cluster."""
    return (1, None) if request.param == "in-process" else (2, request.getfixturevalue("scheduler"))


def _mark(log, name, needs, pause=0.0):
    """Append `name` to the log; True when every task it needs had already logged itself."""
    seen = log.read_text().split() if log.exists() else []
    time.sleep(pause)
    with open(log, "a") as f:
        f.write(name + "\n")
    return all(n in seen for n in needs)


def _tasks(log, finished):
    spec = [("a", (), 0.3), ("b", (), 0.0), ("c", (0, 1), 0.0), ("d", (2,), 0.0), ("e", (), 0.0)]
    names = [s[0] for s in spec]
    return [Task(n, _mark, (log, n, [names[j] for j in after], pause) if n != "d" else
                 (lambda: (log, "d", ["c"])), after, done=finished.append) for n, after, pause in spec]


def test_tasks_wait_for_what_they_come_after(tmp_path, where):
    finished = []
    out = run_tasks(_tasks(tmp_path / "log", finished), *where[:1], progress=lambda s: None, scheduler=where[1])
    assert out == [True] * 5 and sorted(finished) == [True] * 5
    order = (tmp_path / "log").read_text().split()
    assert sorted(order) == list("abcde") and order.index("c") > max(order.index("a"), order.index("b"))
    assert order.index("d") > order.index("c")


def test_a_task_after_a_later_one_is_refused(tmp_path):
    with pytest.raises(ValueError, match="after tasks listed before it"):
        run_tasks([Task("x", _mark, (tmp_path / "l", "x", []), after=(1,)), Task("y", _mark, (tmp_path / "l", "y", []))],
                  1, progress=lambda s: None)


def _mark_after(log, name, other):
    """_mark once `other` has logged itself (polling, at most a minute): orders tasks by events, not by how fast
    the workers started."""
    for _ in range(600):
        if log.exists() and other in log.read_text().split():
            break
        time.sleep(0.1)
    return _mark(log, name, [other])


def test_a_task_listed_first_goes_first_once_ready(tmp_path, scheduler):
    """b is ready only when a finishes, but it is listed before d and e: it must start before e although d and e
    were ready from the start (a cluster given every ready task at once would queue them ahead of b)."""
    log = tmp_path / "log"
    tasks = [Task("a", _mark, (log, "a", [])), Task("b", _mark, (log, "b", ["a"]), after=(0,)),
             Task("c", _mark_after, (log, "c", "a")), Task("d", _mark, (log, "d", [])), Task("e", _mark, (log, "e", []))]
    assert run_tasks(tasks, 2, progress=lambda s: None, scheduler=scheduler) == [True] * 5
    order = log.read_text().split()
    assert order.index("b") < order.index("e"), order


def test_each_task_reports_how_long_it_took(tmp_path, where):
    """The log line of a task gives its own duration (the README's protocol breakdown is read from it)."""
    lines = []
    run_tasks([Task("slow", _mark, (tmp_path / "l", "slow", [], 0.3)), Task("quick", _mark, (tmp_path / "l", "quick", []))],
              where[0], progress=lines.append, scheduler=where[1])
    took = {ln.split(" done in ")[0]: float(ln.split(" done in ")[1].split(" s ")[0]) for ln in lines}
    assert set(took) == {"slow", "quick"} and took["slow"] >= 0.3 and all(ln.endswith("/2)") for ln in lines)


def _fail(x):
    raise ZeroDivisionError(f"no {x}")


def test_an_error_names_its_task_and_stops_the_run(tmp_path, where):
    finished = []
    tasks = [Task("fine", _mark, (tmp_path / "l", "fine", []), done=finished.append),
             Task("broken", _fail, ("luck",), after=(0,)),
             Task("never", _mark, (tmp_path / "l", "never", []), after=(1,), done=finished.append)]
    with pytest.raises(TaskFailed, match="task 'broken' failed: ZeroDivisionError: no luck") as e:
        run_tasks(tasks, where[0], progress=lambda s: None, scheduler=where[1])
    assert isinstance(e.value.__cause__, ZeroDivisionError) and finished == [True]
    assert (tmp_path / "l").read_text().split() == ["fine"]


def test_an_error_reading_a_tasks_inputs_names_it(tmp_path, where):
    """Inputs read in the calling process (a callable `args`): its error names the task too."""
    with pytest.raises(TaskFailed, match="task 'reads' failed: ZeroDivisionError: no input") as e:
        run_tasks([Task("fine", _mark, (tmp_path / "l", "fine", [])), Task("reads", _mark, lambda: _fail("input"))],
                  where[0], progress=lambda s: None, scheduler=where[1])
    assert isinstance(e.value.__cause__, ZeroDivisionError)


def test_workers_run_in_the_clients_directory(tmp_path, monkeypatch, scheduler):
    """The caches are relative paths (runs/, cache/): a task reads and writes them where the client does."""
    monkeypatch.chdir(tmp_path)
    run_tasks([Task(str(i), _mark, (Path("rel"), str(i), [])) for i in range(2)], 2, progress=lambda s: None,
              scheduler=scheduler)
    assert sorted((tmp_path / "rel").read_text().split()) == ["0", "1"]


@pytest.mark.slow
def test_a_small_experiment_on_a_local_cluster_matches_one_in_process(tmp_path):
    """The whole protocol on a tiny world, once in this process and once on a 2-worker LocalCluster of its own
    (the default path), each from no cached run: the same results.json but for the wall time."""
    from data.make_world import make_dataset
    from data.world import WorldConfig
    from eval.tools import experiment
    ds = tmp_path / "env2-tiny"
    make_dataset(WorldConfig(env=2, preset="small", seed=7), ds, n_robots=4, frames=12, quiet=True)
    results = {}
    for workers in (2, 1):   # the cluster first: its workers compute the words, the second run reads them cached
        out = tmp_path / f"report-{workers}"
        # every kind of task: robot runs, ground truth, LDA fits (the lda row), trials (the flow-back row's
        # documents too), the summary
        argv = ["--dataset", str(ds), "--trials", "2", "--out", str(out), "--runs", str(tmp_path / f"runs-{workers}"),
                "--methods", "clear-corr-0.65", "flowback", "lda", "--set", "runs.lda.max_iter=5",
                "--set", f"runs.workers={workers}"]
        assert experiment.main(argv) == 0
        results[workers] = json.loads((out / "results.json").read_text())
        assert results[workers].pop("seconds") > 0
        assert f"runs.workers={workers}" in results[workers].pop("provenance")["command"]   # how it was run
    assert results[1] == results[2]
    # the run cache is content-addressed: where the tasks ran is not part of a run folder's name
    from eval.runcache import RunConfig, run_folder
    assert [p.name for p in (tmp_path / "runs-1").iterdir()] == [p.name for p in (tmp_path / "runs-2").iterdir()]
    assert run_folder(ds, RunConfig(), "v") == run_folder(ds, RunConfig(scheduler="tcp://127.0.0.1:8786"), "v")
