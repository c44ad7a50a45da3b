"""TD3 and SAC members: the stacked learners against plain per-member implementations (wqe.rl.reference,
nn.Module + torch.optim.Adam, CleanRL-style), over several full update steps, given the same minibatches and
the same noise draws."""

import numpy as np
import pytest
import torch

from wqe.rl.config import MemberConfig
from wqe.rl.networks import init_actor, init_critic
from wqe.rl.reference import Actor, Critic, ReferenceSACMember, ReferenceTD3Member, SACActor
from wqe.rl.sac import SACGroup
from wqe.rl.td3 import TD3Group

from test_ensemble import OBS, ACT, filled_buffer, load

HIGH = np.array([2.0, 0.5])
LOW = np.array([-1.0, -0.5])  # an asymmetric box on the first action
SCALE = torch.tensor((HIGH - LOW) / 2, dtype=torch.float32)
CENTER = torch.tensor((HIGH + LOW) / 2, dtype=torch.float32)

TD3 = [MemberConfig(algo="td3", hidden1=16, hidden2=12, minibatch=32, replay_steps=32, lr_critic=1e-3, tau=0.05,
                    discount=0.95, reward_scale=0.1),
       MemberConfig(algo="td3", hidden1=16, hidden2=12, minibatch=32, replay_steps=32, lr_actor=1e-3, tau=0.2,
                    interval=4, target_noise=0.5, noise_clip=0.3)]
SAC = [MemberConfig(algo="sac", hidden1=16, hidden2=12, minibatch=32, replay_steps=32, lr_actor=1e-3, tau=0.05,
                    reward_scale=0.1, lr_alpha=1e-2),
       MemberConfig(algo="sac", hidden1=16, hidden2=12, minibatch=32, replay_steps=32, alpha=0.2, autotune=False,
                    interval=2, target_entropy=-0.5, discount=0.9)]


def layers(module):
    return [x for layer in (module.l1, module.l2, module.l3) for x in (layer.weight.T, layer.bias[None])]


def build(algo, members):
    gen = torch.Generator().manual_seed(5)
    e = len(members)
    out_dim = 2 * ACT if algo == "sac" else ACT
    actor = init_actor(e, OBS, out_dim, 16, 12, gen)
    critic, critic2 = init_critic(e, OBS, ACT, 16, 12, gen), init_critic(e, OBS, ACT, 16, 12, gen)
    cls = SACGroup if algo == "sac" else TD3Group
    group = cls(members, list(range(e)), 1, actor, critic, critic2, SCALE, torch.device("cpu"), CENTER)
    refs = []
    for i, m in enumerate(members):
        a = SACActor(OBS, ACT, m, HIGH, LOW) if algo == "sac" else Actor(OBS, ACT, m, HIGH, LOW)
        c1, c2 = Critic(OBS, ACT, m), Critic(OBS, ACT, m)
        for module, params in ((a, group.actor), (c1, group.critic), (c2, group.critic2)):
            load(module, params, i)
        refs.append(ReferenceSACMember(m, a, c1, c2) if algo == "sac" else ReferenceTD3Member(m, a, c1, c2))
    return group, refs


@pytest.mark.parametrize("algo, members", [("td3", TD3), ("sac", SAC)])
def test_update_steps_match_the_per_member_reference(algo, members):
    group, refs = build(algo, members)
    buf = filled_buffer()
    gen, noise = torch.Generator().manual_seed(1), torch.Generator().manual_seed(2)
    for step in range(6):  # six updates: covers the delayed actor, every interval, and alpha learning
        b = buf.sample(32, gen)
        eps = tuple(torch.randn(len(members), 32, ACT, generator=noise) for _ in range(group.noise_draws))
        td_before = group.td(b, eps)
        td = group.update(b, eps)
        assert torch.equal(td, td_before)  # update returns the pre-update TD errors W learns from
        args = (b.obs[0], b.act[0], b.rew[0], b.next_obs[0], b.not_done[0])
        for i, ref in enumerate(refs):
            e = tuple(x[i] for x in eps) if algo == "sac" else eps[0][i]
            assert torch.allclose(td[i], ref.td(*args, e), atol=1e-5, rtol=1e-5), (step, i)
            ref.update(*args, e)
    names = {"actor": "actor", "critic": "critic1", "critic2": "critic2", "critic_target": "critic1_target",
             "critic2_target": "critic2_target"}
    if algo == "td3":
        names["actor_target"] = "actor_target"
    for i, ref in enumerate(refs):
        fast = group.parameters()
        for fast_name, ref_name in names.items():
            for a, b in zip([p[i].detach() for p in fast[fast_name]], layers(getattr(ref, ref_name))):
                assert torch.allclose(a, b, atol=1e-5, rtol=1e-4), (i, fast_name, (a - b).abs().max())
        if algo == "sac":
            assert torch.allclose(group.log_alpha[i].detach(), ref.log_alpha.detach(), atol=1e-6)
    if algo == "sac":  # alpha moved where autotune is on, and stayed where it is off
        assert group.alpha()[0] != 1.0 and group.alpha()[1] == pytest.approx(0.2)
    # the networks really moved, so the comparison compared something
    assert not torch.allclose(group.critic[0], group.critic_target[0])


def test_td3_proposes_inside_the_box_and_scores_with_the_smaller_critic():
    group, refs = build("td3", TD3)
    s = torch.randn(1, 7, OBS)
    a = group.propose(s)
    assert a.shape == (2, 7, ACT)
    assert (a >= torch.tensor(LOW, dtype=torch.float32) - 1e-6).all() and (a <= torch.tensor(HIGH) + 1e-6).all()
    cand = torch.randn(1, 3, ACT)
    scores = group.q_actions(s[:, :1], cand)
    for i, ref in enumerate(refs):
        expected = torch.minimum(ref.critic1(s[0, :1].expand(3, -1), cand[0]), ref.critic2(s[0, :1].expand(3, -1), cand[0]))
        assert torch.allclose(scores[i], expected, atol=1e-5)


def test_sac_proposes_its_squashed_mean():
    group, refs = build("sac", SAC)
    s = torch.randn(1, 4, OBS)
    for i, ref in enumerate(refs):
        assert torch.allclose(group.propose(s)[i], ref.actor.deterministic(s[0]), atol=1e-6)


def _small(algo, **kw):
    base = dict(algo=algo, hidden1=16, hidden2=16, minibatch=32, replay_steps=32, observation_steps=200)
    return MemberConfig(**{**base, **kw})


MIXED = [MemberConfig(hidden1=16, hidden2=16, lr_actor=1e-3, lr_critic=1e-3, reward_scale=0.1, observation_steps=200),
         _small("td3"), _small("sac")]


def test_a_mixed_ensemble_trains_as_a_pack_exactly_as_alone():
    from wqe.rl.config import train_config
    from wqe.rl.trainer import train, train_runs
    from test_any_task import curves

    cfgs = [train_config(env="pendulum", steps=500, seed=s, mode=m, aggregation=a, test_interval=1)
            for s, m, a in ((1, "online", "softmax_tderror"), (2, "alternate", "average"))]
    packed = train_runs(cfgs, [MIXED] * 2, device="cpu")
    alone = [train(c, MIXED, device="cpu") for c in cfgs]
    assert [curves(r) for r in packed] == [curves(r) for r in alone]
    assert packed[0].tests[-1].weights != packed[1].tests[-1].weights


def test_a_diverging_sac_member_does_not_poison_the_run():
    import math

    from wqe.rl.config import train_config
    from wqe.rl.trainer import train

    absurd = _small("sac", lr_actor=1e8, lr_critic=1e8, lr_alpha=1e8)
    res = train(train_config(env="pendulum", steps=700, seed=0, test_interval=1), [MIXED[0], absurd], device="cpu")
    assert math.isfinite(res.performance) and all(math.isfinite(t.ret) for t in res.tests)
    assert res.tests[-1].weights[1] < 0.5  # softmax_tderror moved weight off the diverged critic


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_a_td3_and_a_sac_member_learn_the_pendulum_swing_up(algo):
    # As test_training.test_learns_pendulum_swingup for DDPG: hanging at rest scores about -4935, and a
    # return above -3000 needs the pole up for a good part of the episode.
    from wqe.rl.config import train_config
    from wqe.rl.trainer import train

    member = _small(algo, hidden1=64, hidden2=64, minibatch=64, replay_steps=64, observation_steps=1000,
                    reward_scale=0.1, ou_sigma=0.3, lr_actor=1e-3, lr_critic=1e-3)
    res = train(train_config(env="pendulum", steps=7000, seed=0, test_interval=5), [member], device="cpu")
    untrained, late = res.tests[0].ret, float(np.mean([t.ret for t in res.tests[-5:]]))
    assert untrained < -4000 and late > -3000 and late > untrained + 1500, [round(t.ret) for t in res.tests]


def test_the_dashboard_and_the_exports_show_each_members_algorithm(tmp_path):
    from fastapi.testclient import TestClient

    from helpers import new_study
    from wqe.analysis.exports import export_table
    from wqe.store.engine import make_engine, sessions
    from wqe.store.models import Study
    from wqe.study.worker import work
    from wqe.web.app import create_app

    spec = """
envs = ["pendulum"]
aggregations = ["softmax_tderror"]
modes = ["online"]
runs = 1
steps = 250
test_interval = 1
[members]
source = "inline"
defaults = { hidden1 = 8, hidden2 = 8, minibatch = 16, replay_steps = 16, observation_steps = 100 }
[members.groups]
trio = [{ algo = "ddpg" }, { algo = "td3" }, { algo = "sac" }]
"""
    url = f"sqlite:///{tmp_path / 'w.db'}"
    new_study(url, spec, "algos")
    work(url)
    with sessions(make_engine(url))() as s:
        study = s.query(Study).one()
        cols, rows = export_table(s, study, "weights")
    assert "algo" in cols and [r["algo"] for r in rows[:3]] == ["ddpg", "td3", "sac"]
    client = TestClient(create_app(url), base_url="http://localhost")
    run = client.get("/api/studies/algos/runs").json()[0]
    members = client.get(f"/api/runs/{run['id']}").json()["members"]
    assert [m["algo"] for m in members] == ["ddpg", "td3", "sac"] and members[1]["label"].startswith("td3 ")


def test_each_learners_default_exploration_is_in_its_units(monkeypatch):
    # TD3's (and SAC's, in an ensemble's mean) default exploration is Gaussian 0.1 of the action half-range per
    # dimension: the TD3 paper's 0.1 on a +-1 box, CleanRL's exploration_noise * action_scale. DDPG's OU sigma
    # stays the paper's Table 1 value, 1 in action units. RandomStop's box [0, 2] x [-1, 3] has half-ranges
    # (1, 2), so a TD3 member explores with sigma (0.1, 0.2), a DDPG member with (1, 1).
    from wqe.rl.config import train_config
    from wqe.rl.replay import OUNoise
    from wqe.rl.trainer import train

    seen = []
    sample = OUNoise.sample

    def spy(self, theta=None, sigma=None):
        seen.append(tuple(np.broadcast_to(self.sigma if sigma is None else sigma, (2,)).tolist()))
        return sample(self, theta, sigma)

    monkeypatch.setattr(OUNoise, "sample", spy)
    tiny = dict(hidden1=8, hidden2=8, minibatch=8, replay_steps=8, observation_steps=10)
    td3, sac, ddpg = MemberConfig(algo="td3", **tiny), MemberConfig(algo="sac", **tiny), MemberConfig(**tiny)
    cases = [([td3], "online", {(0.1, 0.2)}), ([ddpg], "online", {(1.0, 1.0)}),
             ([td3, sac, ddpg], "online", {((0.1 + 0.1 + 1.0) / 3, (0.2 + 0.2 + 1.0) / 3)}),  # the members' mean
             ([td3, ddpg], "alternate", {(0.1, 0.2), (1.0, 1.0)})]  # the acting member's own
    for members, mode, expected in cases:
        seen.clear()
        cfg = train_config(env="WqeTest/RandomStop-v0", env_modules=("wqe_test_tasks",), steps=80, seed=0,
                           mode=mode)
        train(cfg, members, device="cpu")
        rounded = {tuple(round(x, 12) for x in row) for row in seen}  # the mean's last bit is the sum's order's
        assert len(seen) > 20 and rounded == {tuple(round(x, 12) for x in row) for row in expected}, (mode, rounded)


def test_a_members_noise_units_follow_what_it_sets_and_stored_members_keep_theirs():
    from wqe.rl.presets import group

    pendulum = np.array([3.0])  # the swing-up's +-3 V box
    assert MemberConfig(algo="td3").exploration_sigma(pendulum) == pytest.approx([0.3])
    assert MemberConfig(algo="sac").exploration_sigma(pendulum) == pytest.approx([0.3])
    assert MemberConfig().exploration_sigma(pendulum) == 1.0  # DDPG: the paper's sigma 1 in action units
    # an ou_sigma set without units is in action units, as the field always was
    assert MemberConfig(algo="td3", ou_sigma=0.3).exploration_sigma(pendulum) == 0.3
    assert MemberConfig(algo="td3", ou_sigma=0.2, noise_units="half_range").exploration_sigma(pendulum) == \
        pytest.approx([0.6])
    # A TD3 member stored before noise_units existed: its full dump, ou_sigma 0.1 and no units. It keeps
    # training what it stored (0.1 V), and dumps back as it was stored.
    stored = MemberConfig(algo="td3").model_dump(mode="json")
    del stored["noise_units"]
    old = MemberConfig(**stored)
    assert old.noise_units == "action" and old.exploration_sigma(pendulum) == 0.1
    assert old.model_dump(mode="json") == stored
    # a DDPG member's dump has no new key, so its stored rows and run identities (checkpoints) are unchanged
    assert "noise_units" not in MemberConfig().model_dump() and MemberConfig(**MemberConfig().model_dump()) == \
        MemberConfig()
    # the mixed preset's TD3 and SAC members take the defaults, scaled once by the box, not twice
    mixed = group("pendulum", "mixed", 3.0)
    assert [m.exploration_sigma(pendulum) for m in mixed[2:]] == [pytest.approx([0.3])] * 2
