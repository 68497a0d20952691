"""The layering the README draws, checked on the source: data → models → train, clear alone, eval on top, the eval
library apart from its CLIs and benchmarks, and no import cycle."""
from eval.runs import PACKAGES, ROOT, imported_modules

MAY_IMPORT = {"data": {"data"}, "models": {"data", "models"}, "train": {"data", "models", "train"},
              "clear": {"clear"}, "eval": set(PACKAGES)}
# eval modules that are commands (a main) or benchmarks: the library never imports them
EVAL_LIBRARY = {"ami", "methods", "fusion", "interleave", "metrics", "protocol", "report", "figures", "runs", "node_admission",
                "node_cache", "node_outputs"}


def modules() -> list[str]:
    return [pkg if f.stem == "__init__" else f"{pkg}.{f.stem}" for pkg in PACKAGES
            for f in sorted((ROOT / pkg).glob("*.py"))]


def test_packages_import_only_what_the_layering_allows():
    bad = [f"{m} imports {n}" for m in modules() for n in sorted(imported_modules(m, at_load=False))
           if n.split(".")[0] not in MAY_IMPORT[m.split(".")[0]]]
    assert not bad, bad


def test_the_eval_library_imports_no_cli_or_benchmark():
    bad = [f"{m} imports {n}" for m in modules() if m.split(".")[-1] in EVAL_LIBRARY
           for n in sorted(imported_modules(m, at_load=False))
           if n.startswith("eval.") and n.split(".")[1] not in EVAL_LIBRARY]
    assert not bad, bad


def test_no_import_cycle_at_load_time():
    # a submodule naming its own package (`from . import dense`) runs nothing new: not an edge
    ancestors = lambda m: {".".join(m.split(".")[:i]) for i in range(1, len(m.split(".")) + 1)}  # noqa: E731
    graph = {m: imported_modules(m) - ancestors(m) for m in modules()}
    state: dict = {}

    def visit(m, path):
        if state.get(m) == "done":
            return
        assert state.get(m) != "open", "import cycle: " + " → ".join(path[path.index(m):] + [m])
        state[m] = "open"
        for n in sorted(graph.get(m, ())):
            if n in graph:
                visit(n, path + [m])
        state[m] = "done"

    for m in graph:
        visit(m, [])
