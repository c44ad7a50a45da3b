"""The benchmark scripts that a test can afford: ``gpu_check.py --dry-run`` runs every step at tiny sizes."""

import json
import math
import subprocess
import sys
from pathlib import Path

from helpers import SUBPROCESS_ENV

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_check_dry_run_exercises_every_section(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_check.py"), "--dry-run"], cwd=ROOT,
                         env={**SUBPROCESS_ENV, "OUT": str(tmp_path)}, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    lines = out.stdout.splitlines()
    assert lines[0] == "# GPU check (dry run)" and lines[1].startswith("machine: ") and "torch CPU capability" in lines[1]
    headings = [ln for ln in lines if ln.startswith("## ")]
    assert headings == ["## 1. CUDA tests", "## 2. Speed", "## 3. CPU against CUDA", "## 4. Projected study wall time",
                        "## Result"]
    assert "all checks passed" in out.stdout
    assert (tmp_path / "gpu_check.md").read_text().splitlines() == lines[:len(lines) - 1]  # all but "wrote ..."
    data = json.loads((tmp_path / "gpu_check.json").read_text())
    assert data["ok"] is True and data["dry_run"] is True and data["cuda_tests"]["returncode"] == 0
    # every case, pack size and precision measured, at a positive rate
    got = {(r["env"], r["runs"], r["precision"]) for r in data["speeds"] if r["steps_per_s"] > 0}
    assert got == {(e, r, p) for e in ("pendulum", "halfcheetah", "cartpole", "swimmer") for r in (2, 3)
                   for p in ("fp32", "bf16")}
    # Without a GPU the check compares the CPU with itself: the same seeds on one device agree exactly.
    if data["device"] == "cpu":
        assert all(d["td"] == 0.0 and d["q"] == 0.0 for d in data["first_updates"].values())
    # The projections: every run of each spec, its steps, and finite positive hours in both precisions.
    proj = data["projections"]
    assert proj["paper-regret"]["runs"] == 2310 and proj["swimmer-random30"]["run_steps"] == 60 * 500_000
    assert all(math.isfinite(p[k]) and p[k] > 0 for p in proj.values() for k in ("fp32_hours", "bf16_hours"))
