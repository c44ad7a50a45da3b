"""The stacked fast path against the readable reference (wqe.rl.reference): one nn.Module and one Adam per member."""

import numpy as np
import pytest
import torch

from wqe.aggregation import scores
from wqe.rl.config import MemberConfig
from wqe.rl.ensemble import OneRunEnsemble
from wqe.rl.reference import Actor, Critic, ReferenceEnsemble, ReferenceMember
from wqe.rl.replay import ReplayBuffer

OBS, ACT = 5, 2
HIGH = np.array([2.0, 0.5])


def load(module, params, e):
    """Copy stacked member e's [W1, b1, W2, b2, W3, b3] into a reference module's three layers."""
    for layer, (w, b) in zip([module.l1, module.l2, module.l3], zip(params[0::2], params[1::2])):
        layer.weight.data = w[e].detach().T.clone()
        layer.bias.data = b[e, 0].detach().clone()


def reference_member(cfg, group, e):
    """The readable reference member (wqe.rl.reference) starting from the fast member's exact weights."""
    actor, critic = Actor(OBS, ACT, cfg, HIGH), Critic(OBS, ACT, cfg)
    load(actor, group.actor, e)
    load(critic, group.critic, e)
    return ReferenceMember(cfg, actor, critic)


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
            refs[i] = reference_member(ens.members[i], g, e)
    return refs


def fast_params(ens, i):
    for g in ens.groups:
        if i in g.indices:
            e = g.indices.index(i)
            return {k: [p[e].detach() for p in v] for k, v in g.parameters().items()}


def ref_params(ref):
    out = {}
    for name, net in (("actor", ref.actor), ("critic", ref.critic), ("actor_target", ref.actor_target),
                      ("critic_target", ref.critic_target)):
        out[name] = [x for layer in (net.l1, net.l2, net.l3) for x in (layer.weight.T, layer.bias[None])]
    return out


def test_groups_by_architecture_and_targets_start_as_copies():
    ens = OneRunEnsemble(MEMBERS, OBS, ACT, HIGH, seed=1)
    assert [g.indices for g in ens.groups] == [[0, 2], [1]]
    for g in ens.groups:
        for p, t in zip(g.actor + g.critic, g.actor_target + g.critic_target):
            assert torch.equal(p, t)


@pytest.mark.parametrize("td_units", ["scaled", "env"])
def test_full_update_steps_match_reference(td_units):
    torch.manual_seed(0)
    ens = OneRunEnsemble(MEMBERS, OBS, ACT, HIGH, strategy="softmax_tderror", weight_lr=1e-2, td_units=td_units, seed=3)
    refs = reference_for(ens)
    reference = ReferenceEnsemble(refs, "softmax_tderror", weight_lr=1e-2, td_units=td_units)
    buf = filled_buffer()
    gen_fast, gen_ref = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)

    def sample(b):
        batch = buf.sample(b, gen_ref)  # the one run's rows, in the same stream order as the fast path
        return batch.obs[0], batch.act[0], batch.rew[0], batch.next_obs[0], batch.not_done[0]

    for _ in range(3):  # three env steps: rounds of 4 updates (members 0, 2) and 2 updates (member 1)
        assert ens.train_step(buf, gen_fast) == reference.train_step(sample)
    for i, ref in enumerate(refs):
        fast, slow = fast_params(ens, i), ref_params(ref)
        for name in fast:
            for a, b in zip(fast[name], slow[name]):
                assert torch.allclose(a, b, atol=2e-5, rtol=1e-4), (i, name, (a - b).abs().max())
    # Eq. 10 on the same TD errors: the hand-derived gradient and Adam equal autograd + torch.optim.Adam.
    assert np.allclose(ens.w_raw, reference.w_raw.detach().numpy(), atol=1e-6)
    assert not np.allclose(ens.w_raw, 0.0)


def test_q_matrix_and_choice_match_reference():
    ens = OneRunEnsemble(MEMBERS, OBS, ACT, HIGH, strategy="tderror", seed=5)
    ens.w_raw = np.array([0.3, -1.0, 2.0])
    reference = ReferenceEnsemble(reference_for(ens), "tderror")
    with torch.no_grad():
        reference.w_raw.copy_(torch.tensor([0.3, -1.0, 2.0]))
    obs = np.random.default_rng(1).normal(size=OBS).astype(np.float32)
    s = torch.tensor(obs)
    actions, q_ref = reference.q_matrix(s)
    assert torch.allclose(ens.propose(s), actions, atol=1e-6)
    assert torch.allclose(ens.q_matrix(s, ens.propose(s)), q_ref, atol=1e-5)
    action, chosen = ens.act(obs)
    ref_action, ref_chosen = reference.act(s)
    assert chosen == ref_chosen == int(torch.argmax(scores(q_ref, ens.w_raw, "tderror")))
    assert np.allclose(action, ref_action.numpy(), atol=1e-6)
    assert np.all(np.abs(action) <= HIGH + 1e-6)


def test_weight_of_larger_td_critic_falls_and_weights_sum_to_one():
    ens = OneRunEnsemble(MEMBERS[:2], OBS, ACT, HIGH, strategy="softmax_tderror", weight_lr=1e-2, seed=0)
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
    ens = OneRunEnsemble(MEMBERS[:2], OBS, ACT, HIGH, strategy="softmax_tderror", weight_lr=1e-2, seed=0)
    for _ in range(50):
        ens._weight_step(torch.tensor([[0.5] * 4, [float("nan"), float("inf"), 1.0, 1.0]]))
    w = ens.weights()
    assert np.isfinite(ens.w_raw).all() and w[1] < 0.5 < w[0] and w.sum() == pytest.approx(1.0)


def test_average_strategies_keep_uniform_weights():
    for strategy in ("average", "softmax_average"):
        ens = OneRunEnsemble(MEMBERS, OBS, ACT, HIGH, strategy=strategy, seed=0)
        buf = filled_buffer()
        gen = torch.Generator().manual_seed(0)
        for _ in range(3):
            ens.train_step(buf, gen)
        assert np.allclose(ens.weights(), 1 / 3)


def test_fractional_update_rate_keeps_long_run_rate():
    m = MemberConfig(hidden1=8, hidden2=8, replay_steps=64, minibatch=128)  # 0.5 updates per step
    ens = OneRunEnsemble([m], OBS, ACT, HIGH, seed=0)
    buf = filled_buffer()
    gen = torch.Generator().manual_seed(0)
    rounds = [ens.train_step(buf, gen) for _ in range(10)]
    assert rounds == [0, 1] * 5 and ens.groups[0].n_updates == 5
