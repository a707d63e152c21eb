"""The package's shape: no import cycle among the modules of aniformer_kernels/ and no Python file over 700 lines.

The import graph is read from the sources (AST), not by importing them, so it holds for modules that need a GPU or
an optional dependency to import: an edge a -> b for every ``import``/``from ... import`` in a, at module level or
inside a function, that names module b (``from .p import name`` names module p.name when there is one, else p).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "aniformer_kernels"
MAX_LINES = 700


def _module_name(path: Path, package: Path) -> str:
    parts = path.relative_to(package.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(package: Path = PACKAGE) -> dict:
    """{module: set of modules of the package it imports}."""
    files = {_module_name(p, package): p for p in package.rglob("*.py")}
    graph = {}
    for name, path in files.items():
        is_pkg = path.name == "__init__.py"
        base = name.split(".") if is_pkg else name.split(".")[:-1]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    anchor = base[:len(base) - (node.level - 1)]
                    mod = ".".join(anchor + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in files else mod for a in node.names]
            for t in targets:
                # the longest prefix that is a module of the package (aniformer_kernels._C, built, is none)
                while t and t not in files:
                    t = t.rpartition(".")[0]
                if t and t != name:
                    edges.add(t)
        graph[name] = edges
    return graph


def find_cycle(graph: dict):
    """One import cycle as a list of modules (first == last), or None."""
    state, stack = {}, []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def test_import_graph_is_read():
    graph = import_graph()
    assert "aniformer_kernels.triton._chunked" in graph["aniformer_kernels.triton.attention"]
    assert "aniformer_kernels.triton.heuristics" in graph["aniformer_kernels.triton._chunked"]
    assert "aniformer_kernels._dispatch" in graph["aniformer_kernels.triton.attention"]   # `from .. import x`


def test_find_cycle_finds_one(tmp_path):
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    pkg = tmp_path / "aniformer_kernels"      # two modules importing each other, one of them inside a function
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from . import a\n")
    (pkg / "a.py").write_text("from .sub import b\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "b.py").write_text("def f():\n    from ..a import g\n")
    assert find_cycle(import_graph(pkg)) == ["aniformer_kernels.a", "aniformer_kernels.sub.b", "aniformer_kernels.a"]


def test_no_import_cycle_in_the_package():
    cycle = find_cycle(import_graph())
    assert cycle is None, " -> ".join(cycle)


def test_no_python_file_over_the_line_limit():
    long = {str(p.relative_to(PACKAGE.parent)): n for p in PACKAGE.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, long


def test_environment_is_read_in_config_alone():
    """Every environment variable the package reads is read in aniformer_kernels/config.py (and documented there)."""
    readers = []
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Attribute) and node.attr in ("environ", "getenv", "putenv"):
                readers.append(str(path.relative_to(PACKAGE.parent)))
    assert readers and set(readers) == {"aniformer_kernels/config.py"}, sorted(set(readers))
    doc = (PACKAGE / "config.py").read_text()
    for name in ("ANIFORMER_KERNELS_BACKEND", "ANIFORMER_KERNELS_SKIP_JIT_BUILD", "XDG_CACHE_HOME", "TRITON_INTERPRET"):
        assert f"``{name}``" in doc, name


def test_public_api():
    """The top level exports the ops, the modules, patch and optimize, backend introspection and the error type; the layout
    helpers come from aniformer_kernels.layout, the backend variable's name from aniformer_kernels.config."""
    import aniformer_kernels as ak
    from aniformer_kernels import config, layout

    assert sorted(ak.__all__) == sorted([
        "vertex_attention", "spadain", "spadain_dual", "pointwise_conv", "Conv1x1", "VertexSelfAttention", "SPAdaIN",
        "SPAdaINResBlock", "VertexLayerNorm", "patch", "optimize", "available_backends", "explain_backend", "unsupported",
        "BackendUnavailableError"])
    assert all(callable(getattr(ak, name)) for name in ak.__all__)
    assert not any(hasattr(ak, name) for name in ("is_channels_last", "to_channels_last", "pointwise_conv_split",
                                                  "ENV_VAR"))
    assert sorted(layout.__all__) == ["is_channels_last", "pointwise_conv_split", "to_channels_first",
                                      "to_channels_last"]
    assert all(callable(getattr(layout, name)) for name in layout.__all__)
    assert config.ENV_VAR == "ANIFORMER_KERNELS_BACKEND"
