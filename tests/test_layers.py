"""The layering contract: filter/ installs light, policies/ never reaches into sim/, and no package-internal
import cycle anywhere in filter/, policies/ or sim/."""

import ast
import pkgutil
import subprocess
import sys

import pytest

from tests.conftest import ROOT

PACKAGES = ("filter", "policies", "sim")


def _modules(package: str) -> list[str]:
    names = [m.name for m in pkgutil.iter_modules([str(ROOT / package)])]
    return [f"{package}.{name}" for name in names if name != "__main__"]


def _imported_after(modules: list[str]) -> set[str]:
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    return set(out.stdout.split())


def test_filter_imports_no_heavy_dependency_and_nothing_of_ours():
    loaded = _imported_after(["filter", *_modules("filter")])
    for forbidden in ("torch", "pybullet", "lerobot", "gymnasium", "matplotlib", "policies", "sim"):
        assert forbidden not in loaded, f"filter/ pulls in {forbidden}"


@pytest.mark.slow
def test_policies_never_import_sim():
    loaded = _imported_after(["policies", *_modules("policies")])
    assert "sim" not in loaded


def _module_files() -> dict[str, tuple[str, bool]]:
    """Every module of the packages: dotted name → (path, is a package ``__init__``)."""
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            is_pkg = parts[-1] == "__init__"
            out[".".join(parts[:-1] if is_pkg else parts)] = (str(path), is_pkg)
    return out


def import_graph() -> dict[str, set[str]]:
    """Module → the package-internal modules it imports, from every ``import`` and ``from … import`` in
    its source (function-level and ``TYPE_CHECKING`` imports included), parsed with :mod:`ast`."""
    modules = _module_files()
    graph: dict[str, set[str]] = {name: set() for name in modules}

    def resolve(name: str) -> str | None:  # the longest prefix of ``name`` that is one of our modules
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    for name, (path, is_pkg) in modules.items():
        here = name if is_pkg else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(open(path, encoding="utf-8").read(), path)):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = here.split(".")[: len(here.split(".")) - (node.level - 1)]
                    base = ".".join([*anchor, base] if base else anchor)
                # ``from pkg import sub`` imports the submodule; ``from pkg import name`` the module pkg
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for target in targets:
                if target.split(".")[0] in PACKAGES and (dep := resolve(target)) and dep != name:
                    graph[name].add(dep)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_import_graph_sees_relative_function_level_and_type_checking_imports():
    graph = import_graph()
    assert "policies.base" in graph["policies.demos"]  # from .base import LQRPolicy
    assert "policies.train" in graph["policies"]  # function-level: from .train import ARTIFACTS
    assert "filter.design" in graph["policies.base"]  # under TYPE_CHECKING
    assert "sim.bench.report" in graph["sim.bench.runner"]  # from sim.bench import report


def test_no_import_cycle():
    cycles = _cycles(import_graph())
    assert not cycles, f"import cycles: {cycles}"
