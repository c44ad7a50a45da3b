"""A spec and the database name code (env modules): nothing is imported without the side that runs it allowing it.

``study create`` imports a module named by a spec only with ``--allow-env-modules``, and only once everything
else in the spec is valid; a worker imports only the modules it was started with (``--env-module``,
``$WQE_ENV_MODULES``) besides wqe's own; ``sys.path`` is left as it was.
"""

import json
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
from helpers import SUBPROCESS_ENV

MODULE_TEXT = '''
import pathlib

pathlib.Path(__file__).with_name("imported-" + __name__).write_text("ran")  # the marker: it was imported

import gymnasium as gym

gym.register("Marker/Pendulum-v0", entry_point="wqe.envs.grl:GRLSwingupEnv", kwargs={"task": "pendulum"},
             max_episode_steps=100)
'''

SPEC = """
env_modules = [{modules}]
envs = [{envs}]
aggregations = [{aggregation}]
modes = ["online"]
runs = 1
steps = 120
test_interval = 2
metric_window = 2

[members]
source = "inline"
defaults = {{ hidden1 = 8, hidden2 = 8, observation_steps = 50 }}
[members.groups]
one = [{{ learning_rate = 1e-3 }}]
"""


@pytest.fixture
def user_module(tmp_path):
    """A module in the study's folder (not on sys.path) that leaves a marker file when imported."""
    name = f"marker_tasks_{uuid.uuid4().hex[:8]}"
    (tmp_path / f"{name}.py").write_text(MODULE_TEXT)
    return name, tmp_path / f"imported-{name}"


def spec(module, form="env_modules", aggregation='"average"'):
    if form == "env_modules":
        return SPEC.format(modules=f'"{module}"', envs='"Marker/Pendulum-v0"', aggregation=aggregation)
    return SPEC.format(modules="", envs=f'"{module}:Marker/Pendulum-v0"', aggregation=aggregation)


def env_without_allowance():
    return {k: v for k, v in SUBPROCESS_ENV.items() if k != "WQE_ENV_MODULES"}


def cli(tmp_path, *args):
    return subprocess.run([sys.executable, "-m", "wqe.cli", *args], capture_output=True, text=True, cwd=tmp_path,
                          env=env_without_allowance(), timeout=600)


def one_line_error(out, message):
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert message in out.stderr and "Traceback" not in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr


@pytest.mark.parametrize("form", ["env_modules", "module:EnvId"])
def test_create_imports_a_specs_module_only_when_allowed(tmp_path, user_module, form):
    module, marker = user_module
    (tmp_path / "mine.toml").write_text(spec(module, form))
    db = f"sqlite:///{tmp_path / 'w.db'}"
    one_line_error(cli(tmp_path, "study", "create", "mine.toml", "--db", db), "--allow-env-modules")
    assert not marker.exists()  # refused before any import
    assert cli(tmp_path, "study", "list", "--db", db).stdout.count("mine") == 0  # nothing stored
    out = cli(tmp_path, "study", "create", "mine.toml", "--db", db, "--allow-env-modules")
    assert out.returncode == 0, out.stderr
    assert marker.exists() and "created study 'mine': 1 runs" in out.stdout


def test_a_spec_rejected_for_another_reason_imports_nothing(tmp_path, user_module):
    module, marker = user_module
    for form in ("env_modules", "module:EnvId"):
        (tmp_path / "bad.toml").write_text(spec(module, form, aggregation='"median"'))
        out = cli(tmp_path, "study", "create", "bad.toml", "--db", f"sqlite:///{tmp_path / 'w.db'}",
                  "--allow-env-modules")
        one_line_error(out, "unknown aggregation 'median'")
        assert not marker.exists()


def test_sys_path_is_unchanged_after_create(tmp_path, user_module, monkeypatch):
    from wqe.study.create import load_spec
    from wqe.study.spec import SpecError

    module, marker = user_module
    (tmp_path / "mine.toml").write_text(spec(module))
    monkeypatch.chdir(tmp_path)
    before = list(sys.path)
    assert str(tmp_path) not in before
    with pytest.raises(SpecError, match="--allow-env-modules"):
        load_spec("mine.toml")
    assert not marker.exists() and sys.path == before
    parsed = load_spec("mine.toml", allow_env_modules=True)[2]
    assert marker.exists() and parsed.envs == ["Marker/Pendulum-v0"]
    assert sys.path == before and module in sys.modules  # found in the working folder for that import only
    # A module that is not there: one line, and still no lasting path change.
    (tmp_path / "gone.toml").write_text(spec("no_such_module_here"))
    with pytest.raises(SpecError, match="could not be imported"):
        load_spec("gone.toml", allow_env_modules=True)
    assert sys.path == before


def test_a_worker_imports_only_the_modules_it_allows(tmp_path, user_module):
    module, marker = user_module
    (tmp_path / "mine.toml").write_text(spec(module))
    db = f"sqlite:///{tmp_path / 'w.db'}"
    assert cli(tmp_path, "study", "create", "mine.toml", "--db", db, "--allow-env-modules",
               "--no-estimate").returncode == 0
    marker.unlink()  # create imported it; the workers below start fresh processes

    out = cli(tmp_path, "worker", "--db", db)
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    assert not marker.exists()  # the database named it; this worker never imported it
    status = json.loads(cli(tmp_path, "study", "status", "mine", "--db", db, "--json").stdout)
    assert status["runs"]["failed"] == 1 and len(status["failed"]) == 1
    error = status["failed"][0]["error"]
    assert error == (f"env module {module!r} is not allowed on this worker: start it with --env-module {module} "
                     f"(or WQE_ENV_MODULES={module}) if you trust that module")

    # Allowed (by the option, or by the variable): the run trains.
    for name, allowance, extra in (("opt", ["--env-module", module], {}),
                                   ("var", [], {"WQE_ENV_MODULES": f"other,{module}"})):
        assert cli(tmp_path, "study", "create", "mine.toml", "--name", name, "--db", db,
                   "--allow-env-modules", "--no-estimate").returncode == 0
        marker.unlink()
        out = subprocess.run([sys.executable, "-m", "wqe.cli", "worker", "--db", db, "--study", name, *allowance],
                             cwd=tmp_path, env={**env_without_allowance(), **extra}, capture_output=True, text=True,
                             timeout=600)
        assert out.returncode == 0 and "finished 1 runs" in out.stdout, out.stderr
        assert marker.exists()
        st = json.loads(cli(tmp_path, "study", "status", name, "--db", db, "--json").stdout)
        assert st["runs"]["done"] == 1, st


def test_the_in_process_gate_refuses_before_importing(tmp_path, user_module, monkeypatch):
    from wqe.envs import EnvError, only_modules, resolve_env

    module, marker = user_module
    monkeypatch.chdir(tmp_path)
    with only_modules([]):
        with pytest.raises(EnvError, match="not allowed on this worker"):
            resolve_env(f"{module}:Marker/Pendulum-v0")
        assert resolve_env("pendulum").paper  # wqe's own tasks need no allowance
    assert not marker.exists()
    with only_modules([module]):
        assert resolve_env("Marker/Pendulum-v0", [module]).episode_steps == 100
    assert marker.exists()


def test_shipped_specs_name_only_wqe_modules():
    import tomllib
    from wqe.envs import internal, named_modules
    from wqe.study.spec import parse_spec, shipped_spec_dirs

    specs = [p for d in shipped_spec_dirs() for p in sorted(Path(d).glob("*.toml"))]
    assert len(specs) >= 10
    for p in specs:
        data = tomllib.loads(p.read_text())
        assert all(internal(m) for m in named_modules(data.get("envs", []), data.get("env_modules", []))), p
        parse_spec(p.read_text(), str(p))  # no allowance needed
