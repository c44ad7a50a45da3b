"""Runs that stop inside a pack (pruned by their callback, or failed) leave its compute at once.

Expectations are the same runs computed in the same test: the pack's survivors against the same runs trained
as a pack of their own (a run's numbers never depend on its pack-mates, test_pack.py) and against the pack
computing its stopped runs to the end (``keep_stopped``, the behaviour before they left); the shapes of what
the pack computes with, recorded at every update, against the number of runs still in it.
"""

import itertools

import numpy as np
import pytest

import wqe_test_tasks  # noqa: F401 - registers the test tasks
from wqe.rl import trainer as trainer_mod
from wqe.rl.config import train_config
from wqe.rl.trainer import Checkpointing, stream_seeds, train_runs

from helpers import small_member
from test_pack import ENSEMBLES

small = small_member


def curves(res):
    """Everything a run's result records but its times (repr: exact floats, NaN equal to itself)."""
    return repr(([(e.episode, e.step, e.ret) for e in res.episodes], [(t.step, t.episode, t.ret) for t in res.tests],
                 [t.weights for t in res.tests], [t.choices for t in res.tests], [t.mean_abs_td for t in res.tests],
                 res.performance, res.steps, res.pruned_at, res.error))


class PruneAt:
    """Stops its run at its first test point at or after ``step`` (a pruner's verdict)."""

    def __init__(self, step):
        self.step, self.stop_run = step, False

    def on_episode(self, rec):
        pass

    def on_test(self, point):
        self.stop_run = self.stop_run or point.step >= self.step


def _seeds():
    # Three config seeds whose Flaky copies (training and test) never fail, and one whose training copy fails
    # (its first-reset seed, the documented train-env stream, is 1 mod 4) and whose test copy does not.
    ok, bad = [], []
    for seed in range(200):
        s = stream_seeds(seed)
        if s[5] % 4 != 1:
            (bad if s[4] % 4 == 1 else ok).append(seed)
    return ok[:3] + bad[:1]


TWINS = [small(algo="td3", observation_steps=40), small(algo="sac", observation_steps=40),
         small(observation_steps=40)]
DDPG = [small(observation_steps=40), small(hidden1=8, activation="softmax", minibatch=8, replay_steps=32,
                                            observation_steps=40)]
MIXED = [[m.model_copy(update={"observation_steps": 40}) for m in ms] for ms in ENSEMBLES]


@pytest.mark.parametrize("case", ["ddpg", "across ensembles", "td3 and sac", "async copies"])
def test_stopped_runs_leave_the_pack_and_the_others_go_on_exactly(case, monkeypatch):
    members = {"ddpg": [DDPG] * 4, "across ensembles": [MIXED[0], MIXED[1], MIXED[2], MIXED[0]],
               "td3 and sac": [TWINS] * 4, "async copies": [DDPG] * 4}[case]
    kind = "async" if case == "async copies" else "sync"
    # Run 1 is pruned at its first test from step 50 (training has begun); run 3's task raises at step 120.
    cfgs = [train_config(env="WqeTest/Flaky-v0", env_modules=["wqe_test_tasks"], env_options={"fail_at": 120},
                         steps=200, seed=s, aggregation=a, mode=m, test_interval=1, metric_window=3, vector_env=kind)
            for s, a, m in zip(_seeds(), ["softmax_tderror", "average", "tderror", "softmax_tderror"],
                               ["online", "alternate", "online", "alternate"])]
    shapes, envs = [], []

    def learn(self):
        # What the pack computes with at this update: its runs, the rows of its programs, W, replay and env.
        shapes.append((self.step, self.pack.runs, sum(g.actor[0].shape[0] for g in self.pack.groups),
                       self.pack.w_raw.shape[0], self.buffer.obs.shape[0], self.env.num_envs, len(self.streams)))
        learn_before(self)

    def make_vector(*args, **kw):
        envs.append(make_vector_before(*args, **kw))
        return envs[-1]

    learn_before, make_vector_before = trainer_mod.PackRun.learn, trainer_mod.make_vector
    monkeypatch.setattr(trainer_mod.PackRun, "learn", learn)
    monkeypatch.setattr(trainer_mod, "make_vector", make_vector)
    callbacks = [None, PruneAt(50), None, None]
    dropped = train_runs(cfgs, members, "cpu", callbacks)
    pruned_at, failed_at = dropped[1].pruned_at, dropped[3].steps
    assert dropped[1].error is None and 50 <= pruned_at < failed_at
    assert "sensor died" in dropped[3].error and failed_at == 120 and dropped[3].pruned_at is None

    # (2) Compute is dropped: after each stop the pack's programs, W, replay buffer, env copies and streams
    # hold only the runs still in it (the pack steps its rows, so a step's update comes after that step).
    n = len(members[0])
    for step, *rows in shapes:
        live = 4 - (step > pruned_at) - (step > failed_at)
        assert rows == [live, live * n, live, live, live, live], (step, rows)
    if kind == "sync":  # each training copy was stepped until its run stopped, and no further
        assert [e.steps for e in envs[0].envs] == [200, pruned_at, 200, failed_at - 1]  # the 120th step raised

    # (1) The survivors are exactly the same runs trained without their stopped mates, and the same as in the
    # pack that computes its stopped runs to the end; the stopped runs' results are those of the latter.
    monkeypatch.undo()
    kept = train_runs(cfgs, members, "cpu", [None, PruneAt(50), None, None], keep_stopped=True)
    alone = train_runs([cfgs[0], cfgs[2]], [members[0], members[2]], "cpu")
    assert [curves(r) for r in dropped] == [curves(r) for r in kept]
    assert [curves(dropped[0]), curves(dropped[2])] == [curves(r) for r in alone]
    assert [t.step for t in dropped[1].tests][-1] == pruned_at and dropped[1].steps == pruned_at
    assert curves(dropped[0]) != curves(dropped[2])  # the survivors really are different runs
    # A run that left early is charged its share of the pack until then, not until the pack's end.
    assert dropped[1].compute_seconds < dropped[0].compute_seconds
    assert dropped[1].wall_seconds < dropped[0].wall_seconds


class Killed(Exception):
    pass


def test_a_pack_resumes_its_survivors_exactly_after_a_prune():
    # Run 1 is pruned at step 100; the pack checkpoints about every 80 steps and dies at step 400. Only the
    # live runs were saved after the prune, and resumed as a pack of their own they end exactly as uninterrupted.
    ms = [small(observation_steps=100),
          small(hidden1=8, activation="softmax", minibatch=8, replay_steps=32, observation_steps=100)]
    cfgs = [train_config(env="pendulum", steps=500, seed=s, aggregation=a, mode=m, test_interval=1, metric_window=2)
            for s, a, m in ((3, "softmax_tderror", "online"), (4, "average", "alternate"), (5, "tderror", "online"))]
    full = train_runs(cfgs, [ms] * 3, "cpu", [None, PruneAt(100), None])
    assert full[1].pruned_at == 100 and full[0].steps == full[2].steps == 500

    class Die(PruneAt):
        def on_episode(self, rec):
            if rec.step >= 400:
                raise Killed

    saved, clock = {}, itertools.count()
    plan = Checkpointing(save=lambda i, st: saved.setdefault(i, []).append(st), every_s=80,
                         clock=lambda: float(next(clock)))
    with pytest.raises(Killed):
        train_runs(cfgs, [ms] * 3, "cpu", [Die(10**9), Die(100), Die(10**9)], checkpointing=plan)
    last = {i: sts[-1] for i, sts in saved.items()}
    assert sorted(last) == [0, 1, 2] and last[1]["step"] < 100  # the pruned run was saved only before its prune
    assert 100 < last[0]["step"] == last[2]["step"] < 400 and len(saved[0]) > len(saved[1])
    resumed = train_runs([cfgs[0], cfgs[2]], [ms, ms], "cpu", checkpointing=Checkpointing(resume=[last[0], last[2]]))
    assert [curves(r) for r in resumed] == [curves(full[0]), curves(full[2])]
    assert np.isfinite(resumed[0].performance)
