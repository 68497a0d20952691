"""The docs are true to the code: every command shown exists and answers --help, every linked file exists."""
import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
OTHER_TOOLS = {"make", "pip", "git", "source", "rerun", "cd", "time", "export", "ls"}   # not ours to check here


def code_lines() -> list[tuple[Path, str]]:
    out = []
    for page in PAGES:
        for block in re.findall(r"```[a-z]*\n(.*?)```", page.read_text(), flags=re.S):
            out += [(page, line.strip()) for line in block.splitlines() if line.strip()]
    return out


def commands() -> list[tuple[Path, str]]:
    """(page, first word) of each shell line in a code block: shoal-*, python <file>, make <target>."""
    return [(p, line) for p, line in code_lines()
            if re.match(r"(shoal-[a-z-]+|python3? \S+\.py|make [a-z-]+)\b", line)]


def test_every_linked_file_and_image_exists():
    bad = []
    for page in PAGES:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"[a-z]+://|#|mailto:", target):
                continue
            if not (page.parent / target.split("#")[0]).exists():
                bad.append(f"{page.relative_to(ROOT)} → {target}")
    assert not bad, bad


def test_every_command_shown_exists():
    makefile = (ROOT / "Makefile").read_text()
    bad = []
    for page, line in commands():
        word = line.split()[0]
        if word.startswith("shoal-") and word not in SCRIPTS:
            bad.append(f"{page.name}: {word} is no console script")
        elif word.startswith("python") and not (ROOT / line.split()[1]).is_file():
            bad.append(f"{page.name}: {line.split()[1]} does not exist")
        elif word == "make" and not re.search(rf"^{re.escape(line.split()[1])}:", makefile, flags=re.M):
            bad.append(f"{page.name}: no make target {line.split()[1]}")
    assert commands() and not bad, bad


def test_every_command_shown_answers_help():
    """One interpreter imports each shown command's main and asks for --help (argparse exits 0)."""
    mains = sorted({SCRIPTS[line.split()[0]] for _, line in commands() if line.split()[0] in SCRIPTS}
                   | {line.split()[1][:-3].replace("/", ".") + ":main" for _, line in commands()
                      if line.startswith("python")})
    probe = ("import importlib, sys, contextlib, io\nbad = []\nfor spec in sys.argv[1:]:\n"
             "    mod, fn = spec.split(':')\n    try:\n"
             "        with contextlib.redirect_stdout(io.StringIO()):\n"
             "            getattr(importlib.import_module(mod), fn)(['--help'])\n        bad.append(spec + ': no exit')\n"
             "    except SystemExit as e:\n        bad.append(spec + f': exit {e.code}') if e.code else None\n"
             "print('\\n'.join(bad))\n")
    r = subprocess.run([sys.executable, "-c", probe, *mains], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and not r.stdout.strip(), (r.stdout, r.stderr[-2000:])
