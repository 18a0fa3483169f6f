"""The layers of docs/architecture.md, enforced from the code's own imports (deferred ones included).

Each package of ``torchrl_skills`` has a rank; an import from one package into another must point to a lower rank
(imports within a package are free), and no module may take part in an import cycle. The graph is read from the
source with ``ast`` (every ``import`` / ``from ... import`` anywhere in a module, in functions too), so a deferred
import is an arrow like any other. Two readings make the graph Python's own: ``from pkg import sub`` of a submodule
is an import of ``pkg.sub``; importing one's own parent package is implicit in any import and not an arrow.
Deprecated re-export shims (modules with ``__deprecated_shim__ = True``) are the one exception: they may point up,
and no other module may import them.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: where each installed package's sources live (pyproject's package-dir mapping)
SOURCES = {"torchrl_skills": ROOT / "torchrl_skills", "torchrl_skills.envs": ROOT / "envs",
           "torchrl_skills.recipes": ROOT / "recipes"}
#: the layers, top (may import anything below) to bottom; docs/architecture.md draws the same table
RANKS = {
    "": 12,  # the root package re-exports the public API
    "testing": 11,
    "recipes": 10,
    "studies": 9,
    "training": 8,
    "evaluation": 7,
    "envs": 6,
    "adaptation": 5,
    "objectives": 4,
    "modules": 3, "data": 3,
    "utils": 1, "keys": 1,
}


def _modules(sources=SOURCES) -> dict[str, Path]:
    out = {}
    for pkg, directory in sorted(sources.items(), key=lambda kv: -len(kv[0])):
        for path in directory.rglob("*.py"):
            parts = list(path.relative_to(directory).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out.setdefault(".".join([pkg] + parts), path)
    return out


def _resolve(name: str, modules) -> str | None:
    while name and name not in modules:
        name = name.rsplit(".", 1)[0] if "." in name else ""
    return name or None


def import_graph(modules: dict[str, Path], root: str = "torchrl_skills") -> dict[str, set[str]]:
    """``{module: {modules it imports}}`` of every module of the package, deferred imports included."""
    graph = {}
    for name, path in modules.items():
        is_pkg = path.name == "__init__.py"
        tree = ast.parse(path.read_text(), filename=str(path))
        targets = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name.split(".") if is_pkg else name.split(".")[:-1]
                    base = base[: len(base) - node.level + 1]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                for alias in node.names:
                    sub = f"{mod}.{alias.name}"
                    targets.add(sub if sub in modules else mod)
        deps = set()
        for t in targets:
            if not t.startswith(root):
                continue
            r = _resolve(t, modules)
            if r is None or r == root or r == name or name.startswith(r + "."):
                continue  # the root package, itself, or its own parents (implicit in any import)
            deps.add(r)
        graph[name] = deps
    return graph


def _package(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _is_shim(path: Path) -> bool:
    """A module-level ``__deprecated_shim__ = True`` (the marker, not a mention of it in a docstring)."""
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__deprecated_shim__" for t in node.targets):
            return getattr(node.value, "value", None) is True
    return False


def layering_violations(graph, modules, ranks=RANKS) -> list[str]:
    """Every arrow that does not point to a lower layer (or into a deprecated shim), as ``"a -> b"``."""
    bad = []
    for a, deps in sorted(graph.items()):
        shim_a = _is_shim(modules[a])
        for b in sorted(deps):
            if _is_shim(modules[b]):
                bad.append(f"{a} -> {b} (a deprecated shim: import the new home)")
                continue
            pa, pb = _package(a), _package(b)
            if shim_a or pa == pb:
                continue
            if pa not in ranks or pb not in ranks:
                bad.append(f"{a} -> {b} (a package without a layer: add it to RANKS and docs/architecture.md)")
            elif ranks[pb] >= ranks[pa]:
                bad.append(f"{a} -> {b} ({pa} is layer {ranks[pa]}, {pb} is {ranks[pb]})")
    return bad


def cycles(graph) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    import sys

    old = sys.getrecursionlimit()
    sys.setrecursionlimit(max(old, 10000))
    try:
        for v in sorted(graph):
            if v not in index:
                visit(v)
    finally:
        sys.setrecursionlimit(old)
    return out


def test_imports_point_down_the_layers():
    modules = _modules()
    graph = import_graph(modules)
    assert len(graph) > 100
    bad = layering_violations(graph, modules)
    assert not bad, "imports that point up or sideways:\n" + "\n".join(bad)


def test_no_import_cycles():
    found = cycles(import_graph(_modules()))
    assert not found, f"import cycles: {found}"


def test_every_package_has_a_layer_in_the_docs():
    text = (ROOT / "docs" / "architecture.md").read_text()
    packages = {_package(m) for m in _modules()}
    assert packages <= set(RANKS), sorted(packages - set(RANKS))
    for pkg in set(RANKS) - {""}:
        assert f"`{pkg}`" in text, f"docs/architecture.md does not place {pkg}"


def _tree(tmp_path, files: dict) -> dict:
    for rel, text in files.items():
        p = tmp_path / "pkg" / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return _modules({"torchrl_skills": tmp_path / "pkg"})


@pytest.mark.parametrize("planted", [
    "from torchrl_skills.training import fit\n",  # at module level
    "def f():\n    from torchrl_skills.training.loop import fit\n",  # deferred
    "import torchrl_skills.training.loop\n",
])
def test_the_checks_catch_a_planted_upward_import(tmp_path, planted):
    modules = _tree(tmp_path, {
        "__init__.py": "", "training/__init__.py": "from .loop import fit\n",
        "training/loop.py": "from torchrl_skills.data import x\n\ndef fit():\n    pass\n",
        "data/__init__.py": "", "data/x.py": planted,
    })
    graph = import_graph(modules)
    bad = layering_violations(graph, modules)
    assert bad and "torchrl_skills.data.x -> torchrl_skills.training" in bad[0]
    assert cycles(graph)  # data.x -> training (-> training.loop) -> data.x


def test_a_relative_import_of_a_sibling_is_not_an_import_of_the_package(tmp_path):
    modules = _tree(tmp_path, {"__init__.py": "", "envs/__init__.py": "from . import a, b\n", "envs/a.py": "from . import b\n",
                               "envs/b.py": "X = 1\n"})
    graph = import_graph(modules)
    assert graph["torchrl_skills.envs.a"] == {"torchrl_skills.envs.b"} and not cycles(graph)
