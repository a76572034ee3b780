"""The package's structure, read from its source (ast, nothing imported): records of five or more
fields are built by keyword in the core modules, no module reaches into another's private names,
and the module-level import graph is acyclic."""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[2] / "jaxacro"

# The single-step core (the walking modules have their own owners and follow in their package).
CORE = (
    "activeset",
    "coords",
    "designs",
    "distributed",
    "errordyn",
    "fastmath",
    "gradient",
    "grids",
    "integrators",
    "lmi",
    "model",
    "montecarlo",
    "polytopes",
    "projection",
    "reference",
    "refine",
    "rollout",
    "satcert",
    "saturation",
    "validate",
)
# satcert's second half (the walking certificates) is moving to jaxacro.walking
SATCERT_END = "# Walking: certified errors across the impact"


def _modules() -> dict[str, ast.Module]:
    return {p.stem: ast.parse(p.read_text()) for p in sorted(PKG.glob("*.py"))}


def _records(tree: ast.Module) -> dict[str, list[str]]:
    """NamedTuple and dataclass records of a module: name → field names, in order."""
    out = {}
    for n in tree.body:
        if isinstance(n, ast.ClassDef):
            nt = any(ast.unparse(b).endswith("NamedTuple") for b in n.bases)
            dc = any("dataclass" in ast.unparse(d) for d in n.decorator_list)
            if nt or dc:
                out[n.name] = [s.target.id for s in n.body if isinstance(s, ast.AnnAssign)]
    return out


def _positional_constructions(mod: str, trees, last_line: int | None = None) -> list[str]:
    """Calls in ``mod`` that pass positional arguments to a record of ≥ 5 fields: by name
    (defined in the module or ``from .m import Name``), as ``m.Name`` (``from . import m``) or
    as ``cls(...)`` in the record's own class methods."""
    records = {m: _records(t) for m, t in trees.items()}
    tree = trees[mod]
    names = {k: (mod, k) for k in records[mod]}
    mods = {}
    for n in tree.body:
        if isinstance(n, ast.ImportFrom) and n.level == 1:
            for a in n.names:
                if n.module is None:
                    mods[a.asname or a.name] = a.name
                else:
                    names[a.asname or a.name] = (n.module, a.name)
    bad = []

    def visit(node, cls):
        if isinstance(node, ast.ClassDef):
            cls = node.name
        if isinstance(node, ast.Call) and node.args:
            f, key = node.func, None
            if isinstance(f, ast.Name):
                key = (mod, cls) if f.id == "cls" else names.get(f.id)
            elif isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name):
                key = (mods[f.value.id], f.attr) if f.value.id in mods else None
            fields = records.get(key[0], {}).get(key[1], []) if key else []
            if len(fields) >= 5 and (last_line is None or node.lineno < last_line):
                bad.append(f"{mod}.py:{node.lineno} {key[1]}({len(node.args)} positional)")
        for child in ast.iter_child_nodes(node):
            visit(child, cls)

    visit(tree, None)
    return bad


@pytest.mark.parametrize("mod", CORE)
def test_records_of_five_or_more_fields_are_built_by_keyword(mod):
    trees = _modules()
    last = None
    if mod == "satcert":
        lines = (PKG / "satcert.py").read_text().splitlines()
        last = next((i + 1 for i, line in enumerate(lines) if line.startswith(SATCERT_END)), None)
    assert _positional_constructions(mod, trees, last) == []


def test_the_keyword_check_finds_a_positional_record():
    """The check itself: a planted positional construction is reported."""
    src = (
        "from typing import NamedTuple\n"
        "class R(NamedTuple):\n    a: int\n    b: int\n    c: int\n    d: int\n    e: int\n"
        "x = R(1, 2, 3, 4, 5)\ny = R(a=1, b=2, c=3, d=4, e=5)\n"
    )
    bad = _positional_constructions("m", {"m": ast.parse(src)})
    assert bad == ["m.py:8 R(5 positional)"]


def _private_reaches(mod: str, tree: ast.Module) -> list[str]:
    """``from .m import _x`` and ``m._x`` for a jaxacro module m (dunders excepted)."""
    mods, bad = set(), []
    for n in ast.walk(tree):
        if isinstance(n, ast.ImportFrom) and n.level >= 1:
            if n.module is None:
                mods.update(a.asname or a.name for a in n.names)
            for a in n.names:
                if n.module is not None and a.name.startswith("_"):
                    bad.append(f"{mod}.py:{n.lineno} from .{n.module} import {a.name}")
    for n in ast.walk(tree):
        if (
            isinstance(n, ast.Attribute)
            and isinstance(n.value, ast.Name)
            and n.value.id in mods
            and n.attr.startswith("_")
            and not n.attr.startswith("__")
        ):
            bad.append(f"{mod}.py:{n.lineno} {n.value.id}.{n.attr}")
    return bad


def test_no_module_uses_another_modules_private_names():
    bad = [b for mod, tree in _modules().items() for b in _private_reaches(mod, tree)]
    assert bad == []


def test_the_module_level_import_graph_is_acyclic():
    """Module-level ``from . import m`` / ``from .m import x`` edges; the re-exports of moved
    names (``lmi.Projector``, ``activeset.ActiveSetProjector``) are imported on first use."""
    graph = {}
    for mod, tree in _modules().items():
        deps = set()
        for n in tree.body:
            if isinstance(n, ast.ImportFrom) and n.level == 1:
                if n.module is None:
                    deps.update(a.name for a in n.names)
                else:
                    deps.add(n.module.split(".")[0])
        graph[mod] = deps
    order = list(graphlib.TopologicalSorter(graph).static_order())  # CycleError if not
    assert order.index("lmi") < order.index("projection") > order.index("activeset")


def test_the_moved_projectors_keep_their_old_names():
    from jaxacro import activeset, lmi, projection
    from jaxacro.activeset import ActiveSetProjector
    from jaxacro.lmi import Projection, Projector

    assert Projector is projection.Projector and Projection is projection.Projection
    assert ActiveSetProjector is projection.ActiveSetProjector
    assert lmi.Projector is projection.Projector
    assert activeset.ActiveSetProjector is projection.ActiveSetProjector
    with pytest.raises(AttributeError):
        lmi.NoSuchName  # noqa: B018


def test_every_subpackage_is_installed():
    """pyproject.toml lists its packages by hand: every folder of jaxacro with an ``__init__.py``
    must be there, or a wheel would ship without it (an editable install hides the gap)."""
    import tomllib

    listed = set(
        tomllib.loads((PKG.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    found = {".".join(p.parent.relative_to(PKG.parent).parts) for p in PKG.rglob("__init__.py")}
    assert found == listed
