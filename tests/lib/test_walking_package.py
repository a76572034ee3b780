"""The walking subpackage's structure: the old module paths name the moved modules (for a
release), the package re-exports its public names, records of five or more fields are built by
keyword in its modules, and jaxacro's import graph, function-level imports and the package
initialisations included, has no cycle (read with ast)."""

import ast
import graphlib
import importlib
from pathlib import Path

import pytest

import jaxacro
from jaxacro import walking

PKG = Path(jaxacro.__file__).resolve().parent
OLD_PATHS = {
    "walker": "walker",
    "impact": "impact",
    "gait": "gait",
    "poincare": "poincare",
    "sampled": "sampled",
    "disturbances": "disturbances",
    "cycle": "cycle",
    "evidence": "evidence",
    "hybrid": "kernel",  # the DOP853 kernel; walking.hybrid is the old walking.py
}


@pytest.mark.parametrize("old, new", sorted(OLD_PATHS.items()))
def test_old_module_paths_name_the_moved_modules(old, new):
    moved = importlib.import_module(f"jaxacro.walking.{new}")
    assert importlib.import_module(f"jaxacro.{old}") is moved
    assert getattr(jaxacro, old) is moved
    private = next(n for n in vars(moved) if n.startswith("_") and not n.startswith("__"))
    assert getattr(importlib.import_module(f"jaxacro.{old}"), private) is getattr(moved, private)


def test_the_package_reexports_its_public_names():
    for name in walking.__all__:
        assert getattr(walking, name) is not None, name
    assert walking.walk is walking.hybrid.walk and walking.walks is walking.sweep.walks
    assert walking.Gait is walking.gait.Gait and walking.walk_check is walking.certify.walk_check
    assert isinstance(walking.impact, type(walking))  # the submodule, not impact.impact


def _records(tree):
    out = {}
    for n in tree.body:
        if isinstance(n, ast.ClassDef) and (
            any(ast.unparse(b).endswith("NamedTuple") for b in n.bases)
            or any("dataclass" in ast.unparse(d) for d in n.decorator_list)
        ):
            out[n.name] = [s.target.id for s in n.body if isinstance(s, ast.AnnAssign)]
    return out


def test_walking_records_of_five_or_more_fields_are_built_by_keyword():
    trees = {p.stem: ast.parse(p.read_text()) for p in sorted((PKG / "walking").glob("*.py"))}
    trees.update({p.stem: ast.parse(p.read_text()) for p in sorted(PKG.glob("*.py"))})
    records = {name: f for t in trees.values() for name, f in _records(t).items()}
    bad = []
    for p in sorted((PKG / "walking").glob("*.py")):
        for n in ast.walk(ast.parse(p.read_text())):
            if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.args:
                starred = any(isinstance(a, ast.Starred) for a in n.args)
                if len(records.get(n.func.id, [])) >= 5 and not starred:
                    bad.append(f"walking/{p.name}:{n.lineno} {n.func.id}")
    assert bad == []


def _module_name(p: Path) -> str:
    parts = list(p.relative_to(PKG.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_import_graph_is_acyclic_with_function_level_imports_and_package_inits():
    mods = {_module_name(p): p for p in PKG.rglob("*.py")}
    graph = {}
    for m, p in mods.items():
        is_pkg = p.name == "__init__.py"
        deps = set()
        for n in ast.walk(ast.parse(p.read_text())):
            if not (isinstance(n, ast.ImportFrom) and n.level):
                continue
            base = m.split(".") if is_pkg else m.split(".")[:-1]
            base = base[: len(base) - n.level + 1]
            mod = ".".join(base + ([n.module] if n.module else []))
            for a in n.names:
                t = f"{mod}.{a.name}" if f"{mod}.{a.name}" in mods else mod
                parts = t.split(".")
                for i in range(2, len(parts) + 1):  # t and the packages it initialises
                    dep = ".".join(parts[:i])
                    if dep in mods and dep != m and not m.startswith(dep + "."):
                        deps.add(dep)
        graph[m] = deps
    graph["jaxacro"] = set()  # the root imports every module (and aliases the old paths)
    order = list(graphlib.TopologicalSorter(graph).static_order())  # CycleError if not
    assert order.index("jaxacro.satcert") < order.index("jaxacro.walking.certify")
    assert order.index("jaxacro.walking.sweep") < order.index("jaxacro.walking")
