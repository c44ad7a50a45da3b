"""docker-compose.yml is valid (checked by Debian's docker-compose, which needs no engine) and says what we run."""

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(shutil.which("docker-compose") is None and os.environ.get("CI") != "true",
                    reason="docker-compose (Debian package) is not installed; CI installs it")
def test_compose_file_is_valid_and_has_the_services():
    out = subprocess.run(["docker-compose", "-f", str(ROOT / "docker-compose.yml"), "config"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    for needle in ("postgres:15", "worker", "dashboard", "migrate", "--forever", "127.0.0.1:8000:8000"):
        assert needle in out.stdout
    bad = ROOT / "docker-compose.yml"
    broken = bad.read_text().replace("services:", "servicez:")
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / "wqe-broken-compose.yml"
    tmp.write_text(broken)
    assert subprocess.run(["docker-compose", "-f", str(tmp), "config", "-q"], capture_output=True).returncode != 0


def test_dockerfile_installs_the_package_with_cpu_torch():
    text = (ROOT / "Dockerfile").read_text()
    assert "whl/cpu" in text and "pip install ." in text and 'ENTRYPOINT ["platform"]' in text
