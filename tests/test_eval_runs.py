"""The experiment's task runner: dependencies honoured, results in task order, the same in-process or side by side."""
import time

import pytest

from eval.tasks import Task, run_tasks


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


@pytest.mark.parametrize("workers", [1, 2])
def test_tasks_wait_for_what_they_come_after(tmp_path, workers):
    finished = []
    out = run_tasks(_tasks(tmp_path / "log", finished), workers, progress=lambda s: None)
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


def test_a_task_listed_first_goes_first_once_ready(tmp_path):
    """b is ready only when a finishes, but it is listed before d and e: it must start before e although d and e
    were ready from the start (a pool given every ready task at once would queue them ahead of b)."""
    log = tmp_path / "log"
    tasks = [Task("a", _mark, (log, "a", [])), Task("b", _mark, (log, "b", ["a"]), after=(0,)),
             Task("c", _mark_after, (log, "c", "a")), Task("d", _mark, (log, "d", [])), Task("e", _mark, (log, "e", []))]
    assert run_tasks(tasks, 2, progress=lambda s: None) == [True] * 5
    order = log.read_text().split()
    assert order.index("b") < order.index("e"), order


@pytest.mark.parametrize("workers", [1, 2])
def test_each_task_reports_how_long_it_took(tmp_path, workers):
    """The log line of a task gives its own duration (the README's protocol breakdown is read from it)."""
    lines = []
    run_tasks([Task("slow", _mark, (tmp_path / "l", "slow", [], 0.3)), Task("quick", _mark, (tmp_path / "l", "quick", []))],
              workers, progress=lines.append)
    took = {ln.split(" done in ")[0]: float(ln.split(" done in ")[1].split(" s ")[0]) for ln in lines}
    assert set(took) == {"slow", "quick"} and took["slow"] >= 0.3 and all(ln.endswith("/2)") for ln in lines)
