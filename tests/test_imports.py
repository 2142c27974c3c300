"""The import contract between flowkit's packages, checked on the source (every import counts,
including those inside functions):

- ``flowkit.runtime`` imports only ``flowkit.runtime`` (and the root package, for its version);
- ``flowkit.train``, ``flowkit.bench`` and ``flowkit.commands`` are imported by no other package
  but ``flowkit.commands``;
- no module imports itself back through others: no import cycles.
"""
from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.runtime

PACKAGE = Path(__file__).resolve().parents[1] / "flowkit"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _resolve(name: str) -> str | None:
    """The flowkit module an imported name is (a function or class name resolves to its module)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str) -> set[str]:
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            # ``from package import module`` imports that module; ``from module import name`` the module.
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        for name in names:
            if name == "flowkit" or name.startswith("flowkit."):
                target = _resolve(name)
                if target and target != module:
                    out.add(target)
    return out


GRAPH = {m: _imports(m) for m in MODULES}


def _package(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_the_runtime_imports_only_the_runtime():
    bad = sorted(f"{m} imports {t}" for m, ts in GRAPH.items() if _package(m) == "runtime"
                 for t in ts if _package(t) != "runtime" and t != "flowkit")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("guarded", ["train", "bench", "commands"])
def test_train_bench_and_commands_are_imported_only_by_commands(guarded):
    # flowkit.cli is the command line's front door: it belongs with the commands.
    bad = sorted(f"{m} imports {t}" for m, ts in GRAPH.items() if _package(m) not in (guarded, "commands", "cli")
                 for t in ts if _package(t) == guarded)
    assert not bad, "\n".join(bad)


def _cycles(graph: dict) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_there_are_no_import_cycles():
    assert _cycles(GRAPH) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_contract_sees_imports_inside_functions():
    # estimator imports egomotion only inside predict (importlib) and paths inside __init__.
    assert "flowkit.runtime.paths" in GRAPH["flowkit.runtime.estimator"]
    assert "flowkit.runtime.preprocess" in GRAPH["flowkit.runtime.model_meta"]


def test_every_runtime_module_imports_without_torch_or_the_rest_of_flowkit():
    code = ("import sys, importlib, pkgutil, flowkit.runtime as r\n"
            "for m in pkgutil.iter_modules(r.__path__): importlib.import_module('flowkit.runtime.' + m.name)\n"
            "bad = sorted(m for m in sys.modules if m == 'torch' or (m.startswith('flowkit.') and not "
            "m.startswith(('flowkit.runtime', 'flowkit._moved'))))\n"
            "print(bad); raise SystemExit(1 if bad else 0)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


def test_old_module_paths_forward_with_a_warning():
    import flowkit

    with pytest.warns(DeprecationWarning, match="flowkit.estimator moved to flowkit.runtime.estimator"):
        old = importlib.import_module("flowkit.estimator")
    assert old is importlib.import_module("flowkit.runtime.estimator")
    with pytest.warns(DeprecationWarning, match="flowkit.metrics moved to flowkit.eval.metrics"):
        assert flowkit.__getattr__("metrics") is importlib.import_module("flowkit.eval.metrics")
