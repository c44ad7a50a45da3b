"""End-to-end training runs: determinism, both modes, a diverging member, and real learning."""

import math

import numpy as np
import pytest
import torch

import wqe.rl.trainer as trainer_mod
from wqe.rl.config import train_config
from wqe.measure import performance
from wqe.rl.trainer import train

from helpers import small_member


small = small_member


def curves(res):
    return ([e.ret for e in res.episodes], [t.ret for t in res.tests], [t.weights for t in res.tests],
            [t.choices for t in res.tests])


def test_same_seed_same_curves_and_different_seed_differs():
    members = [small(), small(hidden1=8, activation="softmax", minibatch=8, replay_steps=32)]
    cfg = train_config(env="pendulum", steps=600, seed=11, test_interval=2)
    a, b = train(cfg, members, device="cpu"), train(cfg, members, device="cpu")
    assert curves(a) == curves(b)
    c = train(cfg.model_copy(update={"seed": 12}), members, device="cpu")
    assert curves(c)[0] != curves(a)[0]


@pytest.mark.parametrize("mode", ["online", "alternate"])
def test_run_records_everything(mode):
    members = [small(), small(lr_actor=1e-4), small(hidden2=8)]
    cfg = train_config(env="cartpole", steps=1000, seed=0, mode=mode, test_interval=2)
    res = train(cfg, members, device="cpu")
    assert [e.episode for e in res.episodes] == [1, 2, 3, 4, 5] and res.steps == 1000
    assert [t.step for t in res.tests] == [0, 400, 800]
    for t in res.tests:
        assert sum(t.choices) == 200 and len(t.weights) == 3 and math.isclose(sum(t.weights), 1.0)
    assert all(math.isnan(x) for x in res.tests[0].mean_abs_td)  # nothing trained before step 0
    assert all(math.isfinite(x) and x > 0 for x in res.tests[-1].mean_abs_td)
    assert not np.allclose(res.tests[-1].weights, 1 / 3)  # W was learned
    assert res.performance == pytest.approx(np.mean([res.tests[1].ret, res.tests[2].ret]))
    d = res.to_dict()
    assert d["config"]["mode"] == mode and len(d["members"]) == 3


def test_single_member_is_a_valid_ensemble():
    res = train(train_config(env="pendulum", steps=300, seed=0, test_interval=1), [small()], device="cpu")
    assert all(t.weights == [1.0] and t.choices == [100] for t in res.tests)


def test_performance_window():
    P = trainer_mod.TestRecord
    tests = [P(0, 0, -100.0, [], [], [])] + [P(i, i, float(i), [], [], []) for i in range(1, 6)]
    assert performance(tests, 2) == pytest.approx(4.5)
    assert performance(tests[:1], 20) == -100.0


class ActionRecorder:
    """Every action the trainer sends to an environment (training and test envs alike)."""

    seen = []

    def __init__(self, env):
        self.env = env

    def step(self, actions):
        ActionRecorder.seen.extend(np.array(actions).reshape(-1, 1))
        return self.env.step(actions)

    def __getattr__(self, name):
        return getattr(self.env, name)


def test_diverging_member_does_not_crash_or_poison(monkeypatch):
    make_vector, make_contained = trainer_mod.make_vector, trainer_mod.make_contained
    monkeypatch.setattr(trainer_mod, "make_vector", lambda *a, **k: ActionRecorder(make_vector(*a, **k)))
    monkeypatch.setattr(trainer_mod, "make_contained", lambda *a, **k: ActionRecorder(make_contained(*a, **k)))
    ActionRecorder.seen = []
    absurd = small(lr_actor=1e8, lr_critic=1e8)
    cfg = train_config(env="pendulum", aggregation="softmax_tderror", steps=1200, seed=0, test_interval=2)
    res = train(cfg, [small(), absurd], device="cpu")
    assert res.steps == 1200 and math.isfinite(res.performance)
    assert math.isnan(res.tests[-1].mean_abs_td[1]) or res.tests[-1].mean_abs_td[1] > 1e6  # it diverged
    w_bad = [t.weights[1] for t in res.tests]
    assert w_bad[-1] < 0.4 and w_bad[-1] < w_bad[2]  # its critic's weight falls under softmax_tderror
    acts = np.array(ActionRecorder.seen)
    assert len(acts) > 1200 and np.isfinite(acts).all() and np.all(np.abs(acts) <= 3.0)


def test_learns_pendulum_swingup():
    # Threshold: hanging at rest scores -5 pi^2 * 100 = -4935 per episode, and the untrained policy does about
    # that (step-0 test). A return above -3000 needs the pole upright for a good part of the episode, which
    # only a learned swing-up achieves. We require the last 5 tests to average above -3000 and beat the
    # untrained policy by at least 1500.
    members = [small(hidden1=64, hidden2=64, interval=1, observation_steps=1000)] * 2
    cfg = train_config(env="pendulum", aggregation="softmax_tderror", steps=7000, seed=0, test_interval=5)
    res = train(cfg, members, device="cpu")
    untrained = res.tests[0].ret
    late = float(np.mean([t.ret for t in res.tests[-5:]]))
    assert untrained < -4000
    assert late > -3000 and late > untrained + 1500, [round(t.ret) for t in res.tests]


@pytest.mark.slow
def test_a_td3_member_alone_learns_the_swingup_on_several_seeds():
    # Issue 29 item 16: TD3's exploration is 0.1 of the action half-range (0.3 V on the pendulum's +-3 V box),
    # not 0.1 V. Same thresholds as test_learns_pendulum_swingup (hanging at rest: -4935 per episode; above
    # -3000 needs the pole upright for much of the episode), for a TD3 member alone on each of three seeds,
    # trained as one pack (a pack's runs are independent: test_pack.py).
    from wqe.rl.config import MemberConfig
    from wqe.rl.trainer import train_runs

    td3 = MemberConfig(algo="td3", hidden1=64, hidden2=64, lr_actor=1e-3, lr_critic=1e-3, reward_scale=0.1)
    assert td3.noise_units == "half_range" and td3.ou_sigma == 0.1
    cfgs = [train_config(env="pendulum", aggregation="average", steps=10000, seed=s, test_interval=5)
            for s in (0, 1, 2)]
    for res in train_runs(cfgs, [[td3]] * 3, device="cpu"):
        rets = [round(t.ret) for t in res.tests]
        untrained, late = res.tests[0].ret, float(np.mean([t.ret for t in res.tests[-5:]]))
        assert res.error is None and untrained < -4000, rets
        assert late > -3000 and late > untrained + 1500, rets


def test_training_leaves_the_callers_denormal_setting_alone():
    from wqe.rl.trainer import denormals_flushed

    torch.set_flush_denormal(False)
    train(train_config(env="pendulum", steps=100, seed=0), [small(observation_steps=50)], device="cpu")
    assert not denormals_flushed()
    torch.set_flush_denormal(True)
    train(train_config(env="pendulum", steps=100, seed=0), [small(observation_steps=50)], device="cpu")
    assert denormals_flushed()
    torch.set_flush_denormal(False)
