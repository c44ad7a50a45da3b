"""Any gymnasium task: terminations, runs of a pack that end episodes at different steps, a user's own module,
unsupported spaces, and a task that fails during a run."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import wqe_test_tasks
from wqe.envs import EnvError, make_env, resolve_env
from wqe.rl import trainer as trainer_mod
from wqe.rl.config import ConfigError, train_config
from wqe.rl.ensemble import EnsemblePack
from wqe.rl.replay import ReplayBuffer
from wqe.rl.trainer import stream_seeds, train, train_runs

from helpers import SUBPROCESS_ENV, small_member

small = small_member
TASK = "WqeTest/RandomStop-v0"
MODULE = ["wqe_test_tasks"]
MEMBERS = [small(observation_steps=60), small(hidden1=8, activation="softmax", observation_steps=60)]


def curves(res):
    # repr: exact (shortest round-trip) floats, and NaN (a critic before its first update) equals itself
    return repr(([(e.episode, e.step, e.ret) for e in res.episodes], [(t.step, t.episode, t.ret) for t in res.tests],
            [t.weights for t in res.tests], [t.choices for t in res.tests], [t.mean_abs_td for t in res.tests],
            res.performance, res.steps, res.error))


def cfg(**kw):
    base = dict(env=TASK, env_modules=MODULE, steps=300, test_interval=2, metric_window=3)
    return train_config(**{**base, **kw})


def test_a_terminating_task_trains_as_a_pack_exactly_as_alone():
    cfgs = [cfg(seed=1), cfg(seed=2, mode="alternate", aggregation="average"), cfg(seed=3, aggregation="tderror")]
    packed = train_runs(cfgs, [MEMBERS] * 3, device="cpu")
    alone = [train(c, MEMBERS, device="cpu") for c in cfgs]
    for p, a in zip(packed, alone):
        assert curves(p) == curves(a)
    ends = [[e.step for e in r.episodes] for r in packed]
    assert ends[0] != ends[1] and ends[1] != ends[2]  # the runs really ended episodes at different steps
    for r in packed:  # episodes terminated early (the walk reaches 1 in about 7-14 steps), none hit the limit
        lengths = np.diff([0] + [e.step for e in r.episodes])
        assert lengths.max() < wqe_test_tasks.LIMIT and len(r.episodes) > 15
        assert r.steps == 300 and r.error is None


class Recording(ReplayBuffer):
    """A replay buffer that keeps every transition it was given, with the flags the env returned."""

    added = []

    def add(self, obs, act, rew, next_obs, terminated):
        super().add(obs, act, rew, next_obs, terminated)
        Recording.added.append((np.array(obs), np.array(next_obs), np.array(terminated),
                                self.not_done[:, (self.pos - 1) % self.capacity].clone().numpy()))


def test_terminations_are_stored_without_bootstrap_and_truncations_with_it(monkeypatch):
    # Checked on the replay contents against the task's own rules: a stored next observation is the true
    # successor (its time is one step on, never a reset observation), it ended the episode by termination iff
    # its walk reached 1 (not_done = 0), and a time-limit cut (t = LIMIT, walk below 1) keeps not_done = 1.
    monkeypatch.setattr(trainer_mod, "ReplayBuffer", Recording)
    Recording.added = []
    # A slow walk: about half the episodes reach the time limit first. Training starts at step 200.
    train_runs([cfg(seed=s, steps=400, env_options={"speed": 0.07}) for s in (4, 5)], [[small()]] * 2, device="cpu")
    obs = np.stack([a[0] for a in Recording.added])  # [T, R, 3]
    nxt = np.stack([a[1] for a in Recording.added])
    not_done = np.stack([a[3] for a in Recording.added])
    np.testing.assert_allclose(nxt[..., 0], obs[..., 0] + 1 / 30, atol=1e-6)  # successors, not resets
    terminal = nxt[..., 1] >= 1.0
    assert np.array_equal(not_done == 0.0, terminal)
    cut = (np.abs(nxt[..., 0] - 1.0) < 1e-6) & ~terminal
    assert terminal.sum() > 10 and cut.sum() > 0 and (not_done[cut] == 1.0).all()


def test_alternate_mode_switches_the_acting_member_per_episode_of_each_run(monkeypatch):
    seen = []
    original = EnsemblePack.member_actions

    def spy(self, obs, k, explore=False):
        seen.append(np.array(k))
        return original(self, obs, k, explore)

    monkeypatch.setattr(EnsemblePack, "member_actions", spy)
    members = [small(observation_steps=0)] * 3
    results = train_runs([cfg(seed=s, mode="alternate", steps=200) for s in (7, 8)], [members] * 2, device="cpu")
    k = np.stack(seen)  # [steps, R]: who acted in each run at each training step
    for r, res in enumerate(results):
        starts = [0] + [e.step for e in res.episodes]
        for e, (a, b) in enumerate(zip(starts, starts[1:])):
            assert (k[a:b, r] == e % 3).all()
    assert [e.step for e in results[0].episodes] != [e.step for e in results[1].episodes]


def test_tests_follow_each_runs_own_episodes_or_a_common_step_schedule():
    by_episode = train_runs([cfg(seed=1), cfg(seed=2)], [MEMBERS] * 2, device="cpu")
    for res in by_episode:
        ends = {e.episode: e.step for e in res.episodes}
        assert [t.episode for t in res.tests] == list(range(0, len(res.episodes) + 1, 2))
        assert all(t.step == (ends[t.episode] if t.episode else 0) for t in res.tests)
    by_step = train_runs([cfg(seed=1, test_steps=50), cfg(seed=2, test_steps=50)], [MEMBERS] * 2, device="cpu")
    for res in by_step:
        assert [t.step for t in res.tests] == [0, 50, 100, 150, 200, 250, 300]
    assert [t.episode for t in by_step[0].tests] != [t.episode for t in by_step[1].tests]


def test_the_actor_covers_an_asymmetric_action_box():
    # tanh maps onto [low, high] = [0, 2] x [-1, 3]: greedy actions of an untrained actor lie inside the box
    # and around its centre (1, 1), not around 0 as a symmetric scaling would put them.
    env = make_env(TASK, MODULE)
    low, high = env.action_space.low, env.action_space.high
    pack = EnsemblePack([MEMBERS], 3, 2, high, ["average"], [1e-4], ["scaled"], [0], action_low=low)
    a = pack.member_actions(np.random.default_rng(0).normal(size=(1, 3)).astype(np.float32), [0])
    proposals = pack.propose(__import__("torch").zeros(1, 3))[0].numpy()
    assert ((proposals >= low) & (proposals <= high)).all() and np.allclose(proposals.mean(0), 1.0, atol=0.5)
    assert a.shape == (1, 2)


@pytest.mark.parametrize("task, message", [
    ("WqeTest/DictObs-v0", "has a Dict observation space: wqe supports Box observations"),
    ("WqeTest/Unbounded-v0", "has an unbounded action space"),
    ("CartPole-v1", "has a Discrete action space"),
    ("WqeTest/Matrix-v0", "shaped action space: wqe needs a flat Box action space"),
    ("WqeTest/NoLimit-v0", "has no time limit"),
])
def test_unsupported_spaces_get_one_line_errors(task, message):
    with pytest.raises(EnvError, match=message):
        make_env(task, MODULE)
    out = subprocess.run([sys.executable, "-m", "wqe.cli", "train", "--env", task, "--env-module", "wqe_test_tasks",
                          "--steps", "10", "--no-progress"], capture_output=True, text=True, timeout=300,
                         env={**SUBPROCESS_ENV, "PYTHONPATH": f"{SUBPROCESS_ENV['PYTHONPATH']}:{Path(__file__).parent}"})
    assert out.returncode == 2 and message in out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr


def test_unknown_tasks_and_modules_get_one_line_errors():
    with pytest.raises(EnvError, match="did you mean Hopper-v5"):
        resolve_env("Hopper")
    with pytest.raises(ConfigError, match="env module 'no_such_module' could not be imported"):
        train_config(env="no_such_module:Task-v0")
    assert resolve_env("Hopper-v5").episode_steps == 1000 and resolve_env("pendulum").paper


def _seeds_with(failing: int, total: int) -> list[int]:
    # Config seeds whose training or test copy gets a first-reset seed = 1 mod 4 (the Flaky task then raises
    # on that copy's 40th step), computed from the documented streams; ``failing`` of ``total`` such seeds.
    fail, ok = [], []
    for seed in range(100):
        s = stream_seeds(seed)
        (fail if s[4] % 4 == 1 or s[5] % 4 == 1 else ok).append(seed)
    return fail[:failing] + ok[:total - failing]


def test_a_task_that_raises_ends_only_its_run():
    seeds = _seeds_with(1, 3)
    cfgs = [cfg(env="WqeTest/Flaky-v0", seed=s, steps=200) for s in seeds]
    packed = train_runs(cfgs, [MEMBERS] * 3, device="cpu")
    assert "sensor died" in packed[0].error and packed[0].steps < 200
    assert all(r.error is None and r.steps == 200 for r in packed[1:])
    alone = [train(c, MEMBERS, device="cpu") for c in cfgs]
    for p, a in zip(packed, alone):
        assert curves(p) == curves(a)


def test_a_users_module_runs_in_a_study_end_to_end(tmp_path):
    # The module lives in the study's folder, not on sys.path: the CLI finds it there, as python -m would.
    shutil.copy(Path(wqe_test_tasks.__file__), tmp_path / "my_tasks.py")
    (tmp_path / "mine.toml").write_text("""
description = "a user's tasks"
env_modules = ["my_tasks"]
envs = ["WqeTest/RandomStop-v0", "WqeTest/Flaky-v0"]
aggregations = ["average", "softmax_tderror"]
modes = ["online"]
runs = 2
steps = 150
test_steps = 50
metric_window = 2
seed = 0

[members]
source = "inline"
defaults = { hidden1 = 8, hidden2 = 8, observation_steps = 50 }
[members.groups]
pair = [{ learning_rate = 1e-3 }, { activation = "softmax" }]
""")
    db = f"sqlite:///{tmp_path / 'w.db'}"

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "wqe.cli", *args, "--db", db], capture_output=True, text=True,
                              cwd=tmp_path, env=SUBPROCESS_ENV, timeout=600)

    assert cli("study", "create", "mine.toml", "--allow-env-modules", "--no-estimate").returncode == 0
    run = cli("study", "run", "mine", "--workers", "1", "--pack", "4", "--env-module", "my_tasks")
    assert run.returncode == 0, run.stderr[-2000:]
    status = json.loads(cli("study", "status", "mine", "--json").stdout)
    # Flaky raises only where a first-reset seed is 1 mod 4: the runs of seed 0 and 1 (both aggregations)
    # fail or not as their documented streams say; RandomStop's four runs are done.
    flaky = [s for s in (0, 1) if stream_seeds(s)[4] % 4 == 1 or stream_seeds(s)[5] % 4 == 1]
    assert status["runs"]["done"] == 8 - 2 * len(flaky) and status["runs"]["failed"] == 2 * len(flaky)
    assert all("sensor died" in f["error"] for f in status["failed"])
    bad = subprocess.run([sys.executable, "-m", "wqe.cli", "train", "--env", "my_tasks:WqeTest/RandomStop-v0",
                          "--steps", "120", "--no-progress"], capture_output=True, text=True, cwd=tmp_path,
                         env=SUBPROCESS_ENV, timeout=300)
    assert bad.returncode == 0 and "performance" in bad.stdout, bad.stderr[-2000:]


def test_async_copies_give_the_same_runs_as_sync():
    # vector_env = "async" steps each copy in its own subprocess (for slow tasks); the numbers must not change.
    cfgs = [cfg(seed=1, steps=150), cfg(seed=2, steps=150, mode="alternate")]
    sync = train_runs(cfgs, [MEMBERS] * 2, device="cpu")
    asynchronous = train_runs([c.model_copy(update={"vector_env": "async"}) for c in cfgs], [MEMBERS] * 2,
                              device="cpu")
    assert [curves(r) for r in sync] == [curves(r) for r in asynchronous]


@pytest.mark.slow
def test_platform_train_learns_to_hop(tmp_path):
    # The check, as a user runs it: `platform train --env Hopper-v5 --steps 20000` with no other option
    # (the modern group, tests every 10 episodes). Hopper pays 1 per step alive plus forward speed; the untrained
    # policy falls within a few dozen steps (returns around 20-60). Measured here: the last 20 tests average
    # about 200-300. We require at least 2x the untrained return and above 120: only a policy that learned to
    # stay up and move forward gets there.
    out = subprocess.run([sys.executable, "-m", "wqe.cli", "train", "--env", "Hopper-v5", "--steps", "20000",
                          "--no-progress", "--out", str(tmp_path / "hop.json")], capture_output=True, text=True,
                         cwd=tmp_path, env=SUBPROCESS_ENV, timeout=3000)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "group modern" in out.stdout
    res = json.loads((tmp_path / "hop.json").read_text())
    untrained, perf = res["tests"][0]["ret"], res["performance"]
    assert perf > 120 and perf > 2 * untrained, [round(t["ret"]) for t in res["tests"]]


def test_a_task_without_presets_gets_a_generic_group():
    from wqe.study.sampling import members_for
    from wqe.study.spec import expand, parse_spec

    group, members = members_for("Hopper-v5")
    assert group == "modern" and len(members) == 3 and {m.ou_sigma for m in members} == {0.2}
    assert members_for("pendulum")[0] == "1good3bad"
    drawn = members_for("Hopper-v5", "random", seed=3, size=5)[1]
    assert len(drawn) == 5 and drawn == members_for("Hopper-v5", "random", seed=3, size=5)[1]
    assert drawn != members_for("Hopper-v5", "random", seed=4, size=5)[1]
    with pytest.raises(ValueError, match="no preset groups for env 'Hopper-v5'"):
        members_for("Hopper-v5", "3good")
    # in a spec, modern's noise follows the task's action box: half-ranges 1 and 2 here, so sigma 0.2 * 1.5
    spec = parse_spec(f'envs = ["{TASK}"]\nenv_modules = {MODULE!r}\n'.replace("'", '"') +
                      'aggregations = ["average"]\nmodes = ["online"]\nsteps = 100\n'
                      '[members]\nsource = "presets"\ngroups = ["modern", "paper-good"]\n', allow_env_modules=True)
    plans = expand(spec)[0]
    assert [p.group for p in plans] == ["modern", "paper-good"]
    assert [m.ou_sigma for m in plans[0].members] == pytest.approx([0.3] * 3)
