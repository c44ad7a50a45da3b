"""Runs trained in lockstep in one process (a pack): each run's numbers must not depend on its pack-mates."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from wqe.rl.config import MemberConfig, train_config
from wqe.rl.ensemble import OneRunEnsemble
from wqe.rl.replay import ReplayBuffer
from wqe.rl.trainer import pack_key, train, train_runs

from helpers import small_member


small = small_member


MEMBERS = [small(), small(hidden1=8, activation="softmax", minibatch=8, replay_steps=32),
           small(interval=3, tau=0.1, discount=0.9)]


def curves(res):
    return ([e.ret for e in res.episodes], [t.ret for t in res.tests], [t.weights for t in res.tests],
            [t.choices for t in res.tests], res.performance)


#: Swimmer (MuJoCo, two action dimensions) in 200-step episodes: its 1000-step ones tripled the cost, not the check.
@pytest.mark.parametrize("env, steps, options", [("cartpole", 400, {}), ("swimmer", 600, {"max_episode_steps": 200})],
                         ids=["cartpole-400", "swimmer-600"])
def test_packed_runs_equal_the_same_runs_trained_alone(env, steps, options):
    # Different seeds, modes, aggregations and member hyperparameters share one pack; each run must come out
    # exactly as when it trains alone (every member is its own matrix in the batched products, every run has
    # its own random streams), so a study's numbers do not depend on how the scheduler packed it.
    other = [small(lr_actor=1e-4), MEMBERS[1].model_copy(update={"reward_scale": 1.0}), MEMBERS[2]]
    cfgs = [train_config(env=env, steps=steps, seed=s, mode=m, aggregation=a, test_interval=1, env_options=options)
            for s, m, a in ((1, "online", "softmax_tderror"), (2, "alternate", "average"), (3, "online", "tderror"))]
    members = [MEMBERS, MEMBERS, other]
    packed = train_runs(cfgs, members, device="cpu")
    alone = [train(c, m, device="cpu") for c, m in zip(cfgs, members)]
    for p, a in zip(packed, alone):
        assert curves(p) == curves(a)
    assert curves(packed[0])[0] != curves(packed[2])[0]  # the runs really are different runs


def test_a_one_member_program_rounds_the_same_alone_and_packed():
    # A one-member stack's products with a dimension of 1 (the critic's output, the pendulum's one action)
    # take BLAS's matrix-vector path, which rounds differently from a stacked batch; networks.bmm_add runs them
    # as a stack of two. Without it this run (a best_single-like ensemble, batch 32) drifts when packed.
    one = [small(minibatch=32, replay_steps=32)]
    cfgs = [train_config(env="pendulum", steps=400, seed=s, test_interval=1) for s in (1, 2)]
    packed = train_runs(cfgs, [one] * 2, device="cpu")
    assert [curves(r) for r in packed] == [curves(train(c, one, device="cpu")) for c in cfgs]


def test_a_run_follows_its_documented_random_streams():
    # What a seed means, checked against an independent rollout computed here, on this machine (never against
    # floats recorded elsewhere: other CPUs round the network's matrix products differently). The six streams
    # of a run are SeedSequence(seed).spawn(6) = init, replay, noise, random policy, train env, test env; the
    # first observation_steps (200 here: episodes 1-2) act uniformly at random from the policy stream, and the
    # greedy test episodes before any training (step 0 and after episode 1) act with the untrained ensemble
    # initialised from the init stream.
    seed, members = 5, MEMBERS
    cfg = train_config(env="pendulum", steps=600, seed=seed, mode="online", test_interval=1)
    res = train(cfg, members, device="cpu")
    s_init, _, _, s_policy, s_env, s_eval = [int(q.generate_state(1, np.uint64)[0] >> 1)
                                             for q in np.random.SeedSequence(seed).spawn(6)]
    env = gym.make("wqe/PendulumSwingup-v0")
    policy = np.random.default_rng(s_policy)
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    random_returns = []
    for episode in range(2):
        env.reset(seed=s_env if episode == 0 else None)
        ret, done = 0.0, False
        while not done:
            _, r, term, trunc, _ = env.step(policy.uniform(low, high).astype(np.float32))
            ret, done = ret + r, term or trunc
        random_returns.append(ret)
    assert [e.ret for e in res.episodes[:2]] == random_returns

    untrained = OneRunEnsemble(members, 3, 1, high, strategy=cfg.aggregation, seed=s_init)
    obs, _ = env.reset(seed=s_eval)
    ret, done = 0.0, False
    while not done:
        a, _ = untrained.act(obs)
        obs, r, term, trunc, _ = env.step(np.clip(a, low, high).astype(np.float32))
        ret, done = ret + r, term or trunc
    assert res.tests[0].ret == res.tests[1].ret == ret  # nothing trains during the random phase
    assert res.tests[2].ret != ret and res.episodes[2].ret not in random_returns  # training has started
    other = train(cfg.model_copy(update={"seed": seed + 1}), members, device="cpu")
    assert [e.ret for e in other.episodes[:2]] != random_returns  # another seed is another rollout


def test_runs_that_cannot_share_a_pack_are_refused():
    cfg = train_config(env="pendulum", steps=300, seed=0)
    assert pack_key(cfg, MEMBERS) == pack_key(cfg.model_copy(update={"seed": 9, "aggregation": "average"}),
                                              [small(lr_actor=1e-2), *MEMBERS[1:]])
    # DDPG runs of different ensembles may share a pack (same member count and smallest minibatch) ...
    assert pack_key(cfg, MEMBERS) == pack_key(cfg, [small(hidden1=32), *MEMBERS[1:]])
    refused = [[*MEMBERS, small()],                                      # another number of members
               [small(minibatch=32), small(minibatch=32), small(minibatch=64)],  # another smallest minibatch
               [small(observation_steps=300), *MEMBERS[1:]]]             # another observation phase
    for other in refused:
        with pytest.raises(ValueError, match="same env, steps"):
            train_runs([cfg, cfg], [MEMBERS, other], device="cpu")
            raise AssertionError(f"packed {other}")
    # ... TD3 and SAC runs only with their own ensemble's shapes.
    twins = [small(algo="td3"), small(algo="sac")]
    with pytest.raises(ValueError, match="same env, steps"):
        train_runs([cfg, cfg], [twins, [small(algo="td3", hidden1=32), twins[1]]], device="cpu")
    with pytest.raises(ValueError, match="same env, steps"):
        train_runs([cfg, cfg.model_copy(update={"steps": 400})], [MEMBERS, MEMBERS], device="cpu")


#: Three ensembles that share no position's shape: other widths, activations and schedules (1, 4 and 0.25
#: updates per step for the same smallest minibatch 8), and two shapes that two of them share.
ENSEMBLES = [
    [small(minibatch=8, replay_steps=8), small(hidden1=8, activation="softmax", minibatch=8, replay_steps=32),
     small(hidden1=24, minibatch=16, replay_steps=64)],
    [small(hidden1=24, minibatch=16, replay_steps=64, lr_actor=1e-4), small(minibatch=8, replay_steps=2),
     small(hidden2=12, minibatch=8, replay_steps=8)],
    [small(hidden1=12, minibatch=8, replay_steps=16), small(hidden1=12, minibatch=8, replay_steps=16, tau=0.1),
     small(hidden1=8, activation="softmax", minibatch=8, replay_steps=32, discount=0.9)],
]


#: Swimmer (MuJoCo, two action dimensions) in 200-step episodes: its 1000-step ones tripled the cost, not the check.
@pytest.mark.parametrize("env, steps, options", [("cartpole", 400, {}), ("swimmer", 600, {"max_episode_steps": 200})],
                         ids=["cartpole-400", "swimmer-600"])
def test_runs_of_different_ensembles_pack_exactly(env, steps, options):
    # A pack across ensembles stacks each shape over whichever runs have it; every run makes its own number of
    # update rounds per step. Each run must still come out exactly as alone, and the pack must hold fewer
    # programs than its runs would alone (the shared shapes).
    cfgs = [train_config(env=env, steps=steps, seed=s, aggregation=a, test_interval=1, env_options=options)
            for s, a in ((1, "softmax_tderror"), (2, "average"), (3, "tderror"), (4, "softmax_tderror"))]
    members = [ENSEMBLES[0], ENSEMBLES[1], ENSEMBLES[2], ENSEMBLES[0]]
    packed = train_runs(cfgs, members, device="cpu")
    alone = [train(c, m, device="cpu") for c, m in zip(cfgs, members)]
    for p, a in zip(packed, alone):
        assert curves(p) == curves(a)
    assert len({curves(r)[1][-1] for r in packed}) == 4  # four different runs
    from wqe.rl.ensemble import EnsemblePack

    pack = EnsemblePack(members, 3, 1, np.ones(1), ["average"] * 4, [1e-4] * 4, ["scaled"] * 4, [1, 2, 3, 4])
    # Alone, the ensembles have 3, 3 and 2 shapes (run 4 repeats run 1's); packed, two are shared: 6 programs.
    assert pack.mixed and len(pack.groups) == 6


def _real(params, h1, h2, obs, act):
    """The unpadded block of a padded member's [W1, b1, W2, b2, W3, b3] (actor or critic)."""
    w1, b1, w2, b2, w3, b3 = params
    if w3.shape[-1] == 1:  # critic: W2 rows are [h1 units, padding, action]
        w2 = torch.cat([w2[:h1, :h2], w2[w2.shape[0] - act:, :h2]])
    else:
        w2 = w2[:h1, :h2]
    return [w1[:obs, :h1], b1[:, :h1], w2, b2[:, :h2], w3[:h2], b3]


def test_padded_layout_trains_like_separate_groups():
    # ReLU members of one schedule and different widths: zero-padded into one program they must follow the
    # per-architecture groups up to float rounding, and the padding must stay exactly zero.
    obs, act, high = 5, 2, np.array([2.0, 0.5])
    members = [MemberConfig(hidden1=32, hidden2=24, lr_actor=1e-3, lr_critic=3e-3, interval=2, tau=0.05),
               MemberConfig(hidden1=12, hidden2=8, lr_actor=1e-2, lr_critic=1e-3, interval=1, tau=0.1),
               MemberConfig(hidden1=20, hidden2=24, lr_actor=1e-4, lr_critic=1e-2, interval=3, tau=0.2)]
    grouped = OneRunEnsemble(members, obs, act, high, seed=4, layout="group")
    padded = OneRunEnsemble(members, obs, act, high, seed=4, layout="pad")
    assert len(grouped.groups) == 3 and len(padded.groups) == 1
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(500, obs, act)
    for _ in range(300):
        buf.add(rng.normal(size=obs), rng.uniform(-1, 1, act) * high, rng.normal() * 10, rng.normal(size=obs), False)
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    for _ in range(5):
        grouped.train_step(buf, g1)
        padded.train_step(buf, g2)
    pg = padded.groups[0]
    for i, m in enumerate(members):
        g = next(g for g in grouped.groups if i in g.indices)
        e, ep = g.indices.index(i), pg.indices.index(i)
        for name, ref in g.parameters().items():
            got = _real([p[ep].detach() for p in pg.parameters()[name]], m.hidden1, m.hidden2, obs, act)
            for a, b in zip(got, [p[e].detach() for p in ref]):
                assert torch.allclose(a, b, atol=1e-5), (i, name)
            total = sum(p[ep].detach().abs().sum() for p in pg.parameters()[name])
            assert torch.isclose(total, sum(x.abs().sum() for x in got))  # everything outside is exactly 0
    np.testing.assert_allclose(padded.w_raw, grouped.w_raw, atol=1e-6)
    s = torch.tensor(rng.normal(size=obs), dtype=torch.float32)
    torch.testing.assert_close(padded.q_matrix(s, padded.propose(s)), grouped.q_matrix(s, grouped.propose(s)),
                               atol=1e-5, rtol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here (runs where one is present)")
def test_a_pack_trains_on_cuda_like_on_cpu():
    # The same code on a GPU: the random phase is identical, the untrained test returns agree to float
    # rounding, and training finishes with finite numbers.
    cfgs = [train_config(env="pendulum", steps=400, seed=s, test_interval=1) for s in (1, 2)]
    gpu = train_runs(cfgs, [MEMBERS] * 2, device="cuda")
    cpu = train_runs(cfgs, [MEMBERS] * 2, device="cpu")
    for g, c in zip(gpu, cpu):
        assert [e.ret for e in g.episodes][:2] == [e.ret for e in c.episodes][:2]
        assert g.tests[0].ret == pytest.approx(c.tests[0].ret, rel=1e-4)
        assert np.isfinite(g.performance) and len(g.tests) == len(c.tests)
