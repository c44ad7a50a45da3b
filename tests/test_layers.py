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
client = TestClient(create_app({url!r}))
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
