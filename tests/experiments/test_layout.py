"""The repository's layout rules, checked by parsing the files (no experiment is run):

- tests/lib imports only jaxacro (and the helpers of tests/support that do): every import in
  its files, module level or inside a function, and every string naming an experiments module;
  and ``pytest --collect-only tests/lib`` succeeds with ``experiments`` unimportable
  (tests/support/no_experiments.py);
- no experiment imports another: experiments/*.py import only experiments.common(.*), and
  experiments/common never imports a command;
- every ``docs/<file>.md §N`` cited in jaxacro/, experiments/, tests/, tools/, README.md and
  docs/ names a numbered heading (``## N.``, ``### N.M``, ``## §N``) of that file.
"""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
COMMANDS = {p.stem for p in (ROOT / "experiments").glob("*.py")} - {"__init__"}


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in the file, at module level or inside a function (the
    tests import absolutely: ``from tests.support import walker_physics``)."""
    out = []
    for n in ast.walk(ast.parse(path.read_text())):
        if isinstance(n, ast.Import):
            out += [(n.lineno, a.name) for a in n.names]
        elif isinstance(n, ast.ImportFrom):
            assert n.level == 0, f"{path}:{n.lineno}: a relative import"
            out += [(n.lineno, n.module)] + [(n.lineno, f"{n.module}.{a.name}") for a in n.names]
    return out


def _strings(path: Path):
    """(line, text) of every string constant that is not a docstring."""
    tree = ast.parse(path.read_text())
    docs = set()
    for n in ast.walk(tree):
        if isinstance(n, ast.Module | ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            if n.body and isinstance(n.body[0], ast.Expr):
                docs.add(id(n.body[0].value))
    for n in ast.walk(tree):
        if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docs:
            yield n.lineno, n.value


def _lib_files() -> list[Path]:
    """tests/conftest.py, tests/lib/*.py and the tests.* modules they import, transitively."""
    todo = [ROOT / "tests" / "conftest.py", *sorted((ROOT / "tests" / "lib").glob("*.py"))]
    seen: dict[Path, None] = {}
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen[p] = None
        for _, mod in _imports(p):
            if mod.startswith("tests."):
                f = ROOT.joinpath(*mod.split(".")).with_suffix(".py")
                if f.is_file():
                    todo.append(f)
    return list(seen)


def test_lib_tests_import_only_jaxacro():
    files = _lib_files()
    assert ROOT / "tests" / "support" / "walker_physics.py" in files  # the scan follows imports
    bad = []
    for p in files:
        rel = p.relative_to(ROOT)
        for line, mod in _imports(p):
            if mod == "experiments" or mod.startswith("experiments."):
                bad.append(f"{rel}:{line}: import {mod}")
            if mod.startswith("tests.experiments"):
                bad.append(f"{rel}:{line}: import {mod} (a test of tests/experiments)")
        for line, s in _strings(p):  # "-m experiments.X", import_module("experiments." + x)
            if re.search(r"(?<![\w/])experiments(\.|$)", s):
                bad.append(f"{rel}:{line}: string {s[:60]!r}")
    assert not bad, "\n".join(bad)


def test_lib_tests_collect_with_experiments_blocked():
    """Every module of tests/lib imports with ``experiments`` unimportable (the plugin is seen to
    block: a probe import fails in the same kind of process)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    probe = subprocess.run(
        [sys.executable, "-c", "import tests.support.no_experiments\nimport experiments"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    assert probe.returncode != 0 and "blocked" in probe.stderr, probe.stderr[-500:]
    cmd = [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider"]
    cmd += ["-p", "tests.support.no_experiments", "tests/lib"]
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-3000:]
    m = re.search(r"^(\d+) tests collected", out, re.M)
    assert m and int(m.group(1)) > 400, out[-1000:]
    assert "error" not in out.lower().split("collected")[-1], out[-1000:]


def test_no_experiment_imports_another():
    """A command imports only experiments.common(.*) of the experiments; the helpers of
    experiments/common import no command (cli, peers, walk_peers live there)."""
    bad = []
    for p in sorted((ROOT / "experiments").rglob("*.py")):
        rel = p.relative_to(ROOT)
        for line, mod in _imports(p):
            parts = mod.split(".")
            if parts[0] != "experiments" or len(parts) == 1:
                continue
            if parts[1] in COMMANDS or parts[1].startswith("_"):
                bad.append(f"{rel}:{line}: imports {mod}")
    assert not bad, "\n".join(bad)
    assert {"cli", "peers", "walk_peers"} <= {
        p.stem for p in (ROOT / "experiments/common").glob("*.py")
    }


_HEADING = re.compile(r"^#{2,4}\s+§?(\d+(?:\.\d+)*)\.?\s", re.M)
_GAP = r"\s*(?:#\s*)?"  # a citation may wrap onto a comment's next line
_NUM = r"§" + _GAP + r"\d+(?:\.\d+)*"
_CITE = re.compile(
    r"(?<![\w/.])(?:docs/)?(\w+)\.md,?"
    + _GAP
    + r"\(?("
    + _NUM
    + r"(?:"
    + _GAP
    + r"(?:,|and|or|–|-|to)"
    + _GAP
    + _NUM
    + r")*)"
)


def _citations():
    """(where, doc, section) of every docs/<file>.md §N (also 'file.md §N', '§N–§M', '§N, §M')."""
    files = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    for d in ("jaxacro", "experiments", "tests", "tools"):
        files += sorted((ROOT / d).rglob("*.py"))
    docs = {p.stem for p in (ROOT / "docs").glob("*.md")}
    for p in files:
        text = p.read_text()
        for m in _CITE.finditer(text):
            if m.group(1) not in docs:  # SPEC.md lives outside the repository
                continue
            line = text.count("\n", 0, m.start()) + 1
            for num in re.findall(r"§" + _GAP + r"(\d+(?:\.\d+)*)", m.group(2)):
                yield f"{p.relative_to(ROOT)}:{line}", m.group(1), num


def test_every_cited_docs_section_exists():
    headings = {p.stem: set(_HEADING.findall(p.read_text())) for p in (ROOT / "docs").glob("*.md")}
    assert {"1", "10"} <= headings["method"] and "2" in headings["distributed"]  # the two styles
    sample = "see docs/method.md §3, §10 and docs/cycle.md\n    # §5–§6; paper §4.3"
    assert [(m.group(1), m.group(2)) for m in _CITE.finditer(sample)] == [
        ("method", "§3, §10"),
        ("cycle", "§5–§6"),
    ]
    cites = list(_citations())
    assert len(cites) > 200  # the scan sees the citations (259 on 2026-12-24)
    bad = [f"{w}: docs/{d}.md §{n}" for w, d, n in cites if n not in headings.get(d, ())]
    assert not bad, "no such heading:\n" + "\n".join(bad)
