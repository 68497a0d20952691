"""The layering the README draws, checked on the source: data → models → train, clear alone, eval on top, the eval
library apart from its CLIs and benchmarks, and no import cycle."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("data", "models", "train", "clear", "eval")
MAY_IMPORT = {"data": {"data"}, "models": {"data", "models"}, "train": {"data", "models", "train"},
              "clear": {"clear"}, "eval": set(PACKAGES)}
# eval modules that are commands (a main) or benchmarks: the library never imports them
EVAL_LIBRARY = {"methods", "fusion", "metrics", "protocol", "report", "figures", "runs", "node_admission",
                "node_cache", "node_outputs"}


def project_imports(f: Path, module: str, module_level: bool):
    """(imported project module, line) for every import in f (only those run at load when module_level)."""
    tree = ast.parse(f.read_text())
    nodes = tree.body if module_level else list(ast.walk(tree))
    pkg = module.split(".") if f.name == "__init__.py" else module.split(".")[:-1]
    for node in nodes:
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(pkg[:len(pkg) - node.level + 1] + ([node.module] if node.module else []))
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for n in names:
            path = ROOT / n.replace(".", "/")
            if n.split(".")[0] in PACKAGES and (path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()):
                yield n, node.lineno


def modules():
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).glob("*.py")):
            yield (pkg if f.stem == "__init__" else f"{pkg}.{f.stem}"), f


def test_packages_import_only_what_the_layering_allows():
    bad = [f"{m}:{line} imports {n}" for m, f in modules() for n, line in project_imports(f, m, False)
           if n.split(".")[0] not in MAY_IMPORT[m.split(".")[0]]]
    assert not bad, bad


def test_the_eval_library_imports_no_cli_or_benchmark():
    bad = [f"{m}:{line} imports {n}" for m, f in modules() if m.split(".")[-1] in EVAL_LIBRARY
           for n, line in project_imports(f, m, False) if n.startswith("eval.") and n.split(".")[1] not in EVAL_LIBRARY]
    assert not bad, bad


def test_no_import_cycle_at_load_time():
    # a submodule naming its own package (`from . import dense`) runs nothing new: not an edge
    ancestors = lambda m: {".".join(m.split(".")[:i]) for i in range(1, len(m.split(".")) + 1)}  # noqa: E731
    graph = {m: {n for n, _ in project_imports(f, m, True) if n not in ancestors(m)} for m, f in modules()}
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
