"""The architecture's rules, checked: dependencies point one way, and a dashboard host needs no torch."""

import ast
import subprocess
import sys
from pathlib import Path

import wqe

from helpers import SUBPROCESS_ENV

PKG = Path(wqe.__file__).resolve().parent

#: What each layer may not import (the arrows of docs/architecture.md only point downwards).
FORBIDDEN = {
    "envs": ("wqe.rl", "wqe.study", "wqe.store", "wqe.analysis", "wqe.web", "wqe.cli"),
    "rl": ("wqe.study", "wqe.store", "wqe.analysis", "wqe.web", "wqe.cli"),
    "store": ("wqe.rl", "wqe.study", "wqe.analysis", "wqe.web", "wqe.cli"),
    "study": ("wqe.analysis", "wqe.web"),
    "analysis": ("wqe.web", "wqe.cli", "wqe.rl.trainer", "wqe.rl.ensemble", "wqe.aggregation"),
    "web": ("wqe.cli", "wqe.rl.trainer", "wqe.rl.ensemble", "wqe.aggregation"),
}


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_dependencies_point_one_way():
    bad = []
    for layer, banned in FORBIDDEN.items():
        for path in (PKG / layer).rglob("*.py"):
            for name in _imports(path):
                if any(name == b or name.startswith(b + ".") for b in banned):
                    bad.append(f"{path.relative_to(PKG)} imports {name}")
    assert not bad, bad
    assert FORBIDDEN.keys() <= {p.name for p in PKG.iterdir() if p.is_dir()}  # the rules name real layers


BLOCK_TORCH = """
import importlib.abc, sys
class NoTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is not installed on this dashboard host")
sys.meta_path.insert(0, NoTorch())
"""


def test_the_dashboard_and_analysis_run_without_torch(tmp_path):
    # A host that only serves the dashboard or exports tables does not need torch: with torch unimportable,
    # the app starts on a real database, answers its API and renders a page, and the tables compute.
    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    script = BLOCK_TORCH + f"""
from fastapi.testclient import TestClient
from wqe.store.engine import make_engine, upgrade
upgrade(make_engine({url!r}))
import wqe.analysis.tables, wqe.analysis.stats, wqe.study.status
from wqe.web.app import create_app
client = TestClient(create_app({url!r}), base_url="http://localhost")
assert client.get("/api/studies").status_code == 200
assert client.get("/").status_code == 200
assert "torch" not in sys.modules
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=SUBPROCESS_ENV,
                         cwd=tmp_path, timeout=300)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-3000:]
    # the blocker really blocks: importing the trainer fails in the same setting
    fails = subprocess.run([sys.executable, "-c", BLOCK_TORCH + "import wqe.rl.trainer"], capture_output=True,
                           text=True, env=SUBPROCESS_ENV, timeout=300)
    assert fails.returncode != 0 and "dashboard host" in fails.stderr


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _import_graph() -> dict[str, set[str]]:
    """Module -> the wqe modules it imports anywhere in its body (function-local imports count)."""
    modules = {_module_name(p): p for p in PKG.rglob("*.py") if "migrations" not in p.parts}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                # ``from wqe.study import queue`` imports the module wqe.study.queue
                found = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            targets |= {f for f in found if f in modules and f != name}
        graph[name] = targets
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan's algorithm)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles_counting_function_local_imports():
    # A package's __init__ that re-exports its submodules is one module with them, not a cycle.
    graph = _import_graph()
    cycles = [c for c in _cycles(graph) if not all(m.startswith(min(c, key=len) + ".") or m == min(c, key=len)
                                                   for m in c)]
    assert not cycles, cycles
    # the check sees a cycle when there is one
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c"]]


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _private_uses(tree: ast.AST, where: str) -> list[str]:
    """``from wqe.x import _name``, and ``mod._name`` where ``mod`` is a wqe module imported here."""
    bad, modules = [], set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("wqe"):
            bad += [f"{where}: from {node.module} import {a.name}" for a in node.names if _private(a.name)]
            modules |= {a.asname or a.name for a in node.names if not _private(a.name)}
        elif isinstance(node, ast.Import):
            modules |= {a.asname or a.name for a in node.names if a.name.startswith("wqe")}
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _private(node.attr) and isinstance(node.value, ast.Name) \
                and node.value.id in modules:
            bad.append(f"{where}: {node.value.id}.{node.attr}")
    return bad


def test_no_private_names_across_modules():
    bad = [b for path in PKG.rglob("*.py") for b in _private_uses(ast.parse(path.read_text()), str(path.relative_to(PKG)))]
    assert not bad, bad
    # the check sees both forms
    probe = ast.parse("from wqe.a import _x\nfrom wqe.study import tuning\ntuning._optuna()\n")
    assert _private_uses(probe, "p") == ["p: from wqe.a import _x", "p: tuning._optuna"]


def test_the_study_layer_never_imports_the_cli_or_the_report():
    bad = [f"{path.relative_to(PKG)} imports {name}" for path in (PKG / "study").rglob("*.py")
           for name in _imports(path) if name.split(".")[:2] in (["wqe", "cli"], ["wqe", "report"])]
    assert not bad, bad


def test_module_and_function_sizes():
    # No module over 500 lines and no function over 80 in the package (the migrations aside).
    long_modules, long_functions = [], []
    for path in PKG.rglob("*.py"):
        if "migrations" in path.parts:
            continue
        text = path.read_text()
        if text.count("\n") > 500:
            long_modules.append(f"{path.relative_to(PKG)}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > 80:
                    long_functions.append(f"{path.relative_to(PKG)}:{node.lineno} {node.name}: {n} lines")
    assert not long_modules and not long_functions, long_modules + long_functions
