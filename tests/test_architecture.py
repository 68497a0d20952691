"""The layering docs/architecture.md draws, checked on the source: data → models → train, clear alone, eval on top;
eval's root is the library (commands in eval/tools, eval/node, eval/bench); no command imports another; no cycle."""
import ast

from eval.codehash import PACKAGES, ROOT, imported_modules

MAY_IMPORT = {"data": {"data"}, "models": {"data", "models"}, "train": {"data", "models", "train"},
              "clear": {"clear"}, "eval": set(PACKAGES)}


def modules() -> list[str]:
    out = []
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = f.relative_to(ROOT).with_suffix("").parts
            out.append(".".join(parts[:-1] if f.stem == "__init__" else parts))
    return out


def source(m: str) -> ast.Module:
    base = ROOT.joinpath(*m.split("."))
    f = base.with_suffix(".py") if base.with_suffix(".py").is_file() else base / "__init__.py"
    return ast.parse(f.read_text())


def is_command(m: str) -> bool:
    """A module with a top-level main(): a CLI or a benchmark."""
    return any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in source(m).body)


def test_packages_import_only_what_the_layering_allows():
    bad = [f"{m} imports {n}" for m in modules() for n in sorted(imported_modules(m, at_load=False))
           if n.split(".")[0] not in MAY_IMPORT[m.split(".")[0]]]
    assert not bad, bad


def test_the_eval_root_is_library_only():
    root = [m for m in modules() if m.count(".") == 1 and m.startswith("eval.")]
    assert root and not [m for m in root if is_command(m)]
    bad = [f"{m} imports {n}" for m in root for n in sorted(imported_modules(m, at_load=False))
           if n.split(".")[:2] in (["eval", "node"], ["eval", "bench"], ["eval", "tools"])]
    assert not bad, bad


def test_no_command_imports_another_command():
    # data/ and train/ commands are library modules with a main (the design's `python train/online.py`); eval's
    # commands live in eval/tools, eval/node and eval/bench and nothing imports them
    commands = {m for m in modules() if is_command(m)}
    ours = {m for m in commands if m.startswith("eval.")}
    assert {"eval.tools.experiment", "eval.node.serve", "eval.bench.bench_clear"} <= ours
    bad = [f"{m} imports {n}" for m in sorted(commands) for n in sorted(imported_modules(m, at_load=False))
           if n in ours and n != m]
    assert not bad, bad


def test_every_package_declares_its_public_names():
    """Each package's __all__ names every public module in it (a new module is declared, or made _private)."""
    bad = []
    for p in [m for m in modules() if (ROOT.joinpath(*m.split(".")) / "__init__.py").is_file()]:
        decl = [n.value for n in source(p).body if isinstance(n, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "__all__" for t in n.targets)]
        here = ROOT.joinpath(*p.split("."))
        public = {f.stem for f in here.glob("[!_]*.py")} | {d.parent.name for d in here.glob("[!_]*/__init__.py")}
        if p == "clear":   # a library for any project: it declares functions, not modules
            public = set()
        names = set(ast.literal_eval(decl[0])) if decl else None
        if names is None or not public <= names:
            bad.append((p, sorted(public - (names or set()))))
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
