"""Which code made a cached result: a hash of the project modules an entry point imports, followed through the project."""
from __future__ import annotations

import ast
import hashlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


PACKAGES = ("data", "models", "train", "clear", "eval")


ROBOT_CODE = ("train.online", "train.vocab", "data.dataset")   # what a robot run's result depends on


TRIAL_CODE = ("eval.protocol",)                                 # what a trial's AMI depends on


def _module_file(name: str) -> Path | None:
    """The source file of a project module ('clear' → clear/__init__.py), None if there is none."""
    base = ROOT.joinpath(*name.split("."))
    for f in (base.with_suffix(".py"), base / "__init__.py"):
        if f.is_file():
            return f
    return None


def _module_level_imports(tree: ast.Module):
    """Import statements run when the module loads (top level, inside top-level if/try); imports inside
    functions are the optional paths of CLIs (the fleet, exports) and are not followed."""
    todo = list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, (ast.If, ast.Try)):
            todo.extend(node.body + node.orelse + getattr(node, "finalbody", []) +
                        [s for h in getattr(node, "handlers", []) for s in h.body])


def imported_modules(name: str, at_load: bool = True) -> set[str]:
    """Project modules that module `name` imports when it loads (at_load) or anywhere in its file."""
    f = _module_file(name)
    if f is None:
        return set()
    pkg = name.split(".") if f.name == "__init__.py" else name.split(".")[:-1]
    tree = ast.parse(f.read_text())
    nodes = _module_level_imports(tree) if at_load else (n for n in ast.walk(tree) if isinstance(n, (ast.Import,
                                                                                                  ast.ImportFrom)))
    out = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
            continue
        base = node.module or ""
        if node.level:  # relative: from .steps import x, from . import dense
            base = ".".join(pkg[:len(pkg) - node.level + 1] + ([node.module] if node.module else []))
        out.add(base)
        out.update(f"{base}.{a.name}" for a in node.names)  # `from pkg import module`
    return {m for m in out if m.split(".")[0] in PACKAGES and _module_file(m) is not None}


def code_version(entries: tuple[str, ...] = ROBOT_CODE) -> str:
    """Hash of the project code that the `entries` modules run (their imports, followed through the project), so
    a cached result never outlives the code that made it and an edit elsewhere (the fleet, a benchmark) keeps it."""
    seen, todo = set(), list(entries)
    while todo:
        m = todo.pop()
        if m not in seen and _module_file(m) is not None:
            seen.add(m)
            todo.extend(imported_modules(m))
    h = hashlib.sha256()
    for f in sorted({_module_file(m) for m in seen}):
        h.update(str(f.relative_to(ROOT)).encode() + f.read_bytes())
    return h.hexdigest()[:12]
