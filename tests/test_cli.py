"""The ``platform`` command: help, a real tiny training run, and one-line errors for bad input."""

import json
import subprocess
import sys

import pytest

from helpers import SUBPROCESS_ENV

from wqe.rl.config import ConfigError, member_from_dict


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "wqe.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


def test_help_lists_commands():
    out = run("--help")
    assert out.returncode == 0
    for cmd in ("train", "envs", "presets"):
        assert cmd in out.stdout


def test_train_writes_json(tmp_path):
    members = tmp_path / "m.toml"
    members.write_text('[defaults]\nhidden1 = 8\nhidden2 = 8\nobservation_steps = 100\n'
                       '[[members]]\nlearning_rate = 1e-3\n[[members]]\nactivation = "softmax"\n')
    out_file = tmp_path / "run.json"
    out = run("train", "--env", "pendulum", "--members", str(members), "--steps", "300", "--test-interval", "1",
              "--aggregation", "tderror", "--out", str(out_file), "--no-progress")
    assert out.returncode == 0, out.stderr
    assert "performance" in out.stdout
    data = json.loads(out_file.read_text())
    assert data["config"]["aggregation"] == "tderror" and len(data["members"]) == 2
    assert data["members"][0]["lr_actor"] == data["members"][0]["lr_critic"] == 1e-3
    assert len(data["tests"]) == 4 and len(data["episodes"]) == 3
    assert data["performance"] == pytest.approx(sum(t["ret"] for t in data["tests"][1:]) / 3)


def test_train_precision_auto_says_what_this_machine_chose(tmp_path):
    members = tmp_path / "m.toml"
    members.write_text('[defaults]\nhidden1 = 8\nhidden2 = 8\nobservation_steps = 100\n[[members]]\n')
    out = subprocess.run([sys.executable, "-m", "wqe.cli", "train", "--env", "pendulum", "--members", str(members),
                          "--steps", "200", "--precision", "auto", "--no-progress", "--device", "cpu", "--out",
                          str(tmp_path / "run.json")], capture_output=True, text=True, timeout=300,
                         env={**SUBPROCESS_ENV, "WQE_CACHE_DIR": str(tmp_path / "cache")})  # a pilot's cache
    assert out.returncode == 0, out.stderr
    chosen = json.loads((tmp_path / "run.json").read_text())["precision"]
    assert chosen in ("fp32", "bf16") and f"precision auto: {chosen} on this machine" in out.stdout


def test_train_several_seeds_in_lockstep_matches_single_runs(tmp_path):
    members = tmp_path / "m.toml"
    members.write_text('[defaults]\nhidden1 = 8\nhidden2 = 8\nobservation_steps = 100\n[[members]]\n[[members]]\n'
                       'activation = "softmax"\n')
    common = ("train", "--env", "cartpole", "--members", str(members), "--steps", "400", "--test-interval", "1",
              "--no-progress")
    out = run(*common, "--seed", "3", "--seeds", "2", "--out", str(tmp_path / "both.json"))
    assert out.returncode == 0, out.stderr
    assert "seed 3: performance" in out.stdout and "seed 4: performance" in out.stdout and "mean over 2 seeds" in out.stdout
    both = json.loads((tmp_path / "both.json").read_text())["runs"]
    for k, seed in enumerate((3, 4)):
        single = run(*common, "--seed", str(seed), "--out", str(tmp_path / f"{seed}.json"))
        assert single.returncode == 0, single.stderr
        alone = json.loads((tmp_path / f"{seed}.json").read_text())
        assert both[k]["tests"] == alone["tests"] and both[k]["episodes"] == alone["episodes"]


@pytest.mark.parametrize("args,message", [
    (["--layout", "diagonal"], "unknown layout 'diagonal'"),
    (["--env", "Walker-v9"], "unknown env 'Walker-v9'"),
    (["--aggregation", "median"], "unknown aggregation 'median'"),
    (["--mode", "sometimes"], "mode"),
    (["--group", "2good"], "unknown group '2good'"),
    (["--env", "swimmer", "--group", "3good"], "no preset groups for env 'swimmer'"),
    (["--env", "CartPole-v1"], "has a Discrete action space"),
    (["--env", "Hopper-v5", "--env-module", "no_such_module"], "env module 'no_such_module' could not be imported"),
    (["--steps", "0"], "steps"),
    (["--precision", "fp16"], "precision"),
    (["--members", "/nonexistent.toml"], "no such file"),
])
def test_bad_input_is_one_line_error(args, message):
    out = run("train", "--no-progress", *args)
    assert out.returncode == 2
    assert message in out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr


def test_bad_member_file_is_one_line_error(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text("[[members]]\ntau = 2.0\n")
    out = run("train", "--no-progress", "--members", str(f))
    assert out.returncode == 2 and "tau" in out.stderr and "less than or equal to 1" in out.stderr
    assert "Traceback" not in out.stderr
    f.write_text("[[members]\n")
    out = run("train", "--no-progress", "--members", str(f))
    assert out.returncode == 2 and "not valid TOML" in out.stderr


@pytest.mark.parametrize("field,value,allowed", [
    ("tau", 0.0, "greater than 0"), ("discount", 1.5, "less than or equal to 1"),
    ("minibatch", 0, "greater than or equal to 1"), ("activation", "tanh", "'relu' or 'softmax'"),
    ("lr_actor", float("nan"), "finite"), ("hidden1", 10**6, "less than or equal to 4096"),
    ("bogus", 1, "unknown field 'bogus'"),
])
def test_member_validation_names_field_and_range(field, value, allowed):
    with pytest.raises(ConfigError) as err:
        member_from_dict({field: value}, "member 3")
    msg = str(err.value)
    assert msg.startswith("member 3: ") and field in msg and allowed in msg and "\n" not in msg


def test_missing_ray_is_one_line(tmp_path):
    url = f"sqlite:///{tmp_path / 'r.db'}"
    from helpers import new_study, tiny_spec

    new_study(url, tiny_spec(1, 100), name="t")
    code = ("import sys, builtins; real = builtins.__import__\n"
            "def imp(name, *a, **k):\n"
            "    if name == 'ray' or name.startswith('ray.'): raise ImportError('no ray')\n"
            "    return real(name, *a, **k)\n"
            "builtins.__import__ = imp\n"
            "from wqe.cli import main; sys.argv = ['platform', 'study', 'run', 't', '--executor', 'ray', '--db', "
            f"{url!r}]; main()")
    out = subprocess.run([sys.executable, "-c", code], env=SUBPROCESS_ENV, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "needs Ray: pip install -e '.[ray]'" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr
