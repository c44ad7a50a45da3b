"""The stacked fast path against a slow, obviously correct reference: one nn.Module and one Adam per member."""

import copy

import numpy as np
import pytest
import torch
from torch import nn

from wqe.aggregation import scores
from wqe.rl.config import MemberConfig
from wqe.rl.ensemble import Ensemble
from wqe.rl.replay import ReplayBuffer

OBS, ACT = 5, 2
HIGH = np.array([2.0, 0.5])


class RefActor(nn.Module):
    def __init__(self, h1, h2, act):
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(OBS, h1), nn.Linear(h1, h2), nn.Linear(h2, ACT)
        self.act = act

    def forward(self, s):
        return torch.tanh(self.l3(self.act(self.l2(self.act(self.l1(s)))))) * torch.tensor(HIGH, dtype=torch.float32)


class RefCritic(nn.Module):
    def __init__(self, h1, h2, act):
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(OBS, h1), nn.Linear(h1 + ACT, h2), nn.Linear(h2, 1)
        self.act = act

    def forward(self, s, a):
        h = self.act(self.l1(s))
        return self.l3(self.act(self.l2(torch.cat([h, a], dim=-1)))).squeeze(-1)


def load(module, params, e):
    for layer, (w, b) in zip([module.l1, module.l2, module.l3], zip(params[0::2], params[1::2])):
        layer.weight.data = w[e].detach().T.clone()
        layer.bias.data = b[e, 0].detach().clone()


class RefMember:
    """Plain DDPG, written the textbook way."""

    def __init__(self, cfg: MemberConfig, group, e):
        act = torch.relu if cfg.activation == "relu" else (lambda x: torch.softmax(x, dim=-1))
        self.cfg = cfg
        self.actor, self.critic = RefActor(cfg.hidden1, cfg.hidden2, act), RefCritic(cfg.hidden1, cfg.hidden2, act)
        load(self.actor, group.actor, e)
        load(self.critic, group.critic, e)
        self.actor_t, self.critic_t = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        self.opt_a = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor)
        self.opt_c = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr_critic)
        self.n = 0

    def td(self, s, a, r, s2, nd):
        with torch.no_grad():
            y = r * self.cfg.reward_scale + self.cfg.discount * nd * self.critic_t(s2, self.actor_t(s2))
            return y - self.critic(s, a)

    def update(self, s, a, r, s2, nd):
        with torch.no_grad():
            y = r * self.cfg.reward_scale + self.cfg.discount * nd * self.critic_t(s2, self.actor_t(s2))
        loss = ((self.critic(s, a) - y) ** 2).mean()
        self.opt_c.zero_grad()
        loss.backward()
        self.opt_c.step()
        actor_loss = -self.critic(s, self.actor(s)).mean()
        self.opt_a.zero_grad()
        actor_loss.backward()
        self.opt_a.step()
        self.n += 1
        if self.n % self.cfg.interval == 0:
            with torch.no_grad():
                for net, tgt in ((self.actor, self.actor_t), (self.critic, self.critic_t)):
                    for p, t in zip(net.parameters(), tgt.parameters()):
                        t.copy_((1 - self.cfg.tau) * t + self.cfg.tau * p)


MEMBERS = [
    MemberConfig(hidden1=32, hidden2=24, lr_actor=1e-3, lr_critic=3e-3, discount=0.99, reward_scale=0.1,
                 tau=0.05, interval=2, replay_steps=64, minibatch=16),
    MemberConfig(hidden1=12, hidden2=8, activation="softmax", lr_actor=1e-2, lr_critic=1e-3, discount=0.95,
                 reward_scale=1.0, tau=0.1, interval=1, replay_steps=16, minibatch=8),
    MemberConfig(hidden1=32, hidden2=24, lr_actor=1e-4, lr_critic=1e-2, discount=0.9, reward_scale=0.01,
                 tau=0.2, interval=3, replay_steps=64, minibatch=16),
]


def filled_buffer(n=300, seed=0):
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(1000, OBS, ACT)
    for _ in range(n):
        buf.add(rng.normal(size=OBS), rng.uniform(-1, 1, ACT) * HIGH, rng.normal() * 10, rng.normal(size=OBS),
                bool(rng.random() < 0.1))
    return buf


def reference_for(ens):
    refs = [None] * ens.n
    for g in ens.groups:
        for e, i in enumerate(g.indices):
            refs[i] = RefMember(ens.members[i], g, e)
    return refs


def fast_params(ens, i):
    for g in ens.groups:
        if i in g.indices:
            e = g.indices.index(i)
            return {k: [p[e].detach() for p in v] for k, v in g.parameters().items()}


def ref_params(ref):
    out = {}
    for name, net in (("actor", ref.actor), ("critic", ref.critic), ("actor_target", ref.actor_t),
                      ("critic_target", ref.critic_t)):
        out[name] = [x for layer in (net.l1, net.l2, net.l3) for x in (layer.weight.T, layer.bias[None])]
    return out


def test_groups_by_architecture_and_targets_start_as_copies():
    ens = Ensemble(MEMBERS, OBS, ACT, HIGH, seed=1)
    assert [g.indices for g in ens.groups] == [[0, 2], [1]]
    for g in ens.groups:
        for p, t in zip(g.actor + g.critic, g.actor_target + g.critic_target):
            assert torch.equal(p, t)


@pytest.mark.parametrize("td_units", ["scaled", "env"])
def test_full_update_steps_match_reference(td_units):
    torch.manual_seed(0)
    ens = Ensemble(MEMBERS, OBS, ACT, HIGH, strategy="softmax_tderror", weight_lr=1e-2, td_units=td_units, seed=3)
    refs = reference_for(ens)
    w_raw = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    w_opt = torch.optim.Adam([w_raw], lr=1e-2)
    buf = filled_buffer()
    gen_fast, gen_ref = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    credit = [0, 0, 0]
    for _ in range(3):  # three env steps: rounds of 4 updates (members 0, 2) and 2 updates (member 1)
        ens.train_step(buf, gen_fast)
        due = []
        for i, m in enumerate(MEMBERS):
            credit[i] += m.replay_steps
            due.append(credit[i] // m.minibatch)
            credit[i] -= due[-1] * m.minibatch
        for r in range(max(due)):
            b = buf.sample(16, gen_ref)
            tds = []
            for i, ref in enumerate(refs):
                head = b.head(MEMBERS[i].minibatch)
                args = (head.obs[0], head.act[0], head.rew[0], head.next_obs[0], head.not_done[0])  # the one run
                td = ref.td(*args)[:8]
                if r < due[i]:
                    ref.update(*args)
                if td_units == "env":
                    td = td / MEMBERS[i].reward_scale
                tds.append(td)
            d = torch.stack(tds).double().square().sum(dim=1)
            w_opt.zero_grad()
            (torch.softmax(w_raw, 0) * d).sum().backward()
            w_opt.step()
    for i, ref in enumerate(refs):
        fast, slow = fast_params(ens, i), ref_params(ref)
        for name in fast:
            for a, b in zip(fast[name], slow[name]):
                assert torch.allclose(a, b, atol=2e-5, rtol=1e-4), (i, name, (a - b).abs().max())
    # Eq. 10 on the same TD errors: the hand-derived gradient and Adam equal autograd + torch.optim.Adam.
    assert np.allclose(ens.w_raw, w_raw.detach().numpy(), atol=1e-6)
    assert not np.allclose(ens.w_raw, 0.0)


def test_q_matrix_and_choice_match_reference():
    ens = Ensemble(MEMBERS, OBS, ACT, HIGH, strategy="tderror", seed=5)
    ens.w_raw = np.array([0.3, -1.0, 2.0])
    refs = reference_for(ens)
    obs = np.random.default_rng(1).normal(size=OBS).astype(np.float32)
    s = torch.tensor(obs)
    with torch.no_grad():
        actions = torch.stack([r.actor(s) for r in refs])
        q_ref = torch.stack([torch.stack([r.critic(s, a) for a in actions]) for r in refs])
    assert torch.allclose(ens.propose(s), actions, atol=1e-6)
    assert torch.allclose(ens.q_matrix(s, ens.propose(s)), q_ref, atol=1e-5)
    action, chosen = ens.act(obs)
    assert chosen == int(torch.argmax(scores(q_ref, ens.w_raw, "tderror")))
    assert np.allclose(action, actions[chosen].numpy(), atol=1e-6)
    assert np.all(np.abs(action) <= HIGH + 1e-6)


def test_weight_of_larger_td_critic_falls_and_weights_sum_to_one():
    ens = Ensemble(MEMBERS[:2], OBS, ACT, HIGH, strategy="softmax_tderror", weight_lr=1e-2, seed=0)
    rng = np.random.default_rng(0)
    history = []
    for _ in range(200):
        # critic 1's TD errors are consistently three times larger than critic 0's
        td = torch.tensor(np.stack([rng.normal(size=16), 3 * rng.normal(size=16)]), dtype=torch.float32)
        ens._weight_step(td)
        history.append(ens.weights())
    w = np.array(history)
    assert np.allclose(w.sum(axis=1), 1.0)
    assert w[-1, 1] < 0.1 < 0.9 < w[-1, 0]
    assert np.all(np.diff(w[:, 1]) < 0.01)  # falls (Adam may jitter, but never climbs back noticeably)


def test_nonfinite_td_still_lowers_that_weight():
    ens = Ensemble(MEMBERS[:2], OBS, ACT, HIGH, strategy="softmax_tderror", weight_lr=1e-2, seed=0)
    for _ in range(50):
        ens._weight_step(torch.tensor([[0.5] * 4, [float("nan"), float("inf"), 1.0, 1.0]]))
    w = ens.weights()
    assert np.isfinite(ens.w_raw).all() and w[1] < 0.5 < w[0] and w.sum() == pytest.approx(1.0)


def test_average_strategies_keep_uniform_weights():
    for strategy in ("average", "softmax_average"):
        ens = Ensemble(MEMBERS, OBS, ACT, HIGH, strategy=strategy, seed=0)
        buf = filled_buffer()
        gen = torch.Generator().manual_seed(0)
        for _ in range(3):
            ens.train_step(buf, gen)
        assert np.allclose(ens.weights(), 1 / 3)


def test_fractional_update_rate_keeps_long_run_rate():
    m = MemberConfig(hidden1=8, hidden2=8, replay_steps=64, minibatch=128)  # 0.5 updates per step
    ens = Ensemble([m], OBS, ACT, HIGH, seed=0)
    buf = filled_buffer()
    gen = torch.Generator().manual_seed(0)
    rounds = [ens.train_step(buf, gen) for _ in range(10)]
    assert rounds == [0, 1] * 5 and ens.groups[0].n_updates == 5
