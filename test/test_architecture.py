"""The import contract: the library's folders are layers, and every import points down.

``LAYERS`` is the one place where the order is written (docs/architecture.md explains it). A module may import
from its own layer and the layers below; it may not import from a layer above, take part in an import cycle, or
import another module's underscore names. A function-local import of the package's own modules is allowed only
where it defers an optional heavy dependency, and then says which in a ``# deferred: ...`` comment on the import
or the line above it. Deprecated aliases (re-exports of moved modules) are outside the layers.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
LIB = "lie_estimation"
NODES = "nodes"  # installed as the ``localisation`` package

# Bottom to top. ``lie_estimation`` itself (its __init__: the public API) sits on ``lie``.
LAYERS = (
    "lie_estimation.lie",
    "lie_estimation.io",
    "lie_estimation.sensors",
    "lie_estimation.filter",
    "lie_estimation.eval",
    "lie_estimation.smoothing",
    "lie_estimation.pipelines",
    "lie_estimation.experiments",
    "lie_estimation.datasets",
    "nodes",
    "lie_estimation.cli",
)

# Module paths kept for one release as re-exports of their new homes (docs/architecture.md, "Moved modules").
DEPRECATED_ALIASES = frozenset(
    [f"{LIB}.{m}" for m in ("atomic", "bagio", "base", "bundle", "calibration", "covariance", "eskf", "eskf_se2",
                            "jacobians", "landmarks", "messages", "metrics", "plots", "replay", "rn", "se2", "se3",
                            "sensor_offset", "simulate", "so2", "so3", "stereo", "timeline", "trajectory", "yamlio")]
    + [f"{LIB}.datasets.{m}" for m in ("cloud", "polar", "evaluate")]
    + [f"{LIB}.smoothing.bag"]
    + [f"{LIB}.evaluation"] + [f"{LIB}.evaluation.{m}" for m in ("experiment", "report", "runner")]
)


def _modules() -> dict[str, Path]:
    out = {}
    for root in (LIB, NODES):
        for path in sorted((REPO / root).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _resolve(name: str, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = name.split(".") if _is_package(name) else name.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _own(target: str) -> bool:
    return target.split(".")[0] in (LIB, NODES, "localisation")


def _canonical(target: str) -> str:
    """``localisation.x`` (the installed name of nodes/) as the source module ``nodes.x``."""
    return NODES + target[len("localisation"):] if target.split(".")[0] == "localisation" else target


class Import:
    def __init__(self, source: str, target: str, names: list[str], lineno: int, local: bool, comment: str):
        self.source, self.target, self.names, self.lineno, self.local, self.comment = (
            source, target, names, lineno, local, comment)

    def __repr__(self) -> str:
        return f"{MODULES[self.source].relative_to(REPO)}:{self.lineno}: {self.target} {self.names or ''}"


def _imports(name: str) -> list[Import]:
    path = MODULES[name]
    text = path.read_text()
    lines = text.splitlines()
    tree = ast.parse(text)
    out: list[Import] = []

    def visit(node: ast.AST, local: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = local or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                comment = " ".join(lines[max(0, child.lineno - 2): child.end_lineno])
                if isinstance(child, ast.Import):
                    for a in child.names:
                        if _own(a.name):
                            out.append(Import(name, _canonical(a.name), [], child.lineno, local, comment))
                else:
                    target = _resolve(name, child)
                    if _own(target):
                        out.append(Import(name, _canonical(target), [a.name for a in child.names], child.lineno,
                                          local, comment))
            visit(child, inner)

    visit(tree, False)
    return out


def _module_targets(imp: Import) -> list[str]:
    """The modules an import statement loads: ``from pkg import mod`` names the submodule ``pkg.mod``."""
    found = [imp.target] if imp.target in MODULES else []
    for n in imp.names:
        sub = f"{imp.target}.{n}"
        if sub in MODULES:
            found.append(sub)
    return found or [imp.target]


def _layer(module: str) -> int | None:
    if module == LIB:
        return 0
    best = None
    for i, layer in enumerate(LAYERS):
        if module == layer or module.startswith(layer + "."):
            best = i
    return best


IMPORTS = {m: _imports(m) for m in MODULES}
LAYERED = [m for m in MODULES if m not in DEPRECATED_ALIASES]


def test_every_module_has_a_layer():
    assert [m for m in LAYERED if _layer(m) is None] == []


def test_deprecated_aliases_are_re_exports_only():
    for m in DEPRECATED_ALIASES:
        assert m in MODULES, f"{m} is listed as an alias but does not exist: drop it from DEPRECATED_ALIASES"
        tree = ast.parse(MODULES[m].read_text())
        body = [s for s in tree.body if not (isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant))]
        assert body and all(isinstance(s, ast.ImportFrom) and [a.name for a in s.names] == ["*"] for s in body), (
            f"{m}: an alias holds `from <new home> import *` lines only")


def test_nothing_imports_a_higher_layer():
    upward = []
    for m in LAYERED:
        for imp in IMPORTS[m]:
            for t in _module_targets(imp):
                lt = _layer(t)
                if t in DEPRECATED_ALIASES or lt is None or lt > _layer(m):
                    upward.append(f"{imp!r} ({LAYERS[_layer(m)]} -> {t})")
    assert upward == []


def test_no_import_cycle():
    graph = {m: sorted({t for imp in IMPORTS[m] for t in _module_targets(imp) if t in MODULES and t != m})
             for m in LAYERED}
    # a package's __init__ re-exporting its own modules is not a cycle with them: Python loads it first
    for m in graph:
        graph[m] = [t for t in graph[m] if not (_is_package(t) and m.startswith(t + "."))]
    state: dict[str, int] = {}
    cycles = []

    def dfs(m: str, stack: list[str]) -> None:
        state[m] = 1
        for t in graph.get(m, ()):
            if state.get(t) == 1:
                cycles.append(" -> ".join(stack[stack.index(t):] + [t]))
            elif t not in state:
                dfs(t, stack + [t])
        state[m] = 2

    for m in graph:
        if m not in state:
            dfs(m, [m])
    assert cycles == []


def test_no_module_imports_another_modules_private_names():
    private = []
    for m in LAYERED:
        for imp in IMPORTS[m]:
            if any(part.startswith("_") and part != "__init__" for part in imp.target.split(".")):
                private.append(repr(imp))
            private += [f"{imp!r}: {n}" for n in imp.names if n.startswith("_") and n != "__version__"]
    assert private == []


def test_function_local_imports_of_own_modules_say_what_they_defer():
    hidden = [repr(imp) for m in LAYERED for imp in IMPORTS[m] if imp.local and "# deferred:" not in imp.comment]
    assert hidden == []


@pytest.mark.parametrize("module", sorted(LAYERED))
def test_module_size(module):
    """No module over ~500 lines, no class over ~300: one room per idea."""
    text = MODULES[module].read_text()
    lines = len(text.splitlines())
    classes = {node.name: node.end_lineno - node.lineno + 1
               for node in ast.walk(ast.parse(text)) if isinstance(node, ast.ClassDef)}
    assert lines <= 500
    assert {name: size for name, size in classes.items() if size > 300} == {}


def test_the_contract_catches_a_violation(tmp_path, monkeypatch):
    """The checks above can fail: an upward, private, hidden import in a module of the lowest layer is found."""
    bad = REPO / LIB / "lie" / "_contract_probe.py"
    monkeypatch.setitem(MODULES, f"{LIB}.lie._contract_probe", bad)
    text = "def f():\n    from ..pipelines.replay import _element\n"
    monkeypatch.setattr(Path, "read_text", lambda self, *a, **k: text if self == bad else _READ(self, *a, **k))
    imps = _imports(f"{LIB}.lie._contract_probe")
    assert len(imps) == 1 and imps[0].local and imps[0].target == f"{LIB}.pipelines.replay"
    assert _layer(imps[0].target) > _layer(f"{LIB}.lie._contract_probe")
    assert imps[0].names == ["_element"] and "# deferred:" not in imps[0].comment


_READ = Path.read_text


@pytest.mark.parametrize("alias", sorted(DEPRECATED_ALIASES))
def test_deprecated_aliases_still_import(alias):
    """Old module paths keep working for one release: each alias imports and exports what its new home does."""
    import importlib

    module = importlib.import_module(alias)
    tree = ast.parse(MODULES[alias].read_text())
    for stmt in tree.body:
        if isinstance(stmt, ast.ImportFrom):
            home = importlib.import_module(stmt.module)
            public = getattr(home, "__all__", [n for n in vars(home) if not n.startswith("_")])
            assert [n for n in public if not hasattr(module, n)] == [], f"{alias} lacks names of {stmt.module}"
