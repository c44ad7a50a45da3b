"""Mixed precision (``precision = "bf16"``): bf16 matrix products over fp32 master weights."""

import numpy as np
import pytest
import torch

from wqe.rl.config import ConfigError, train_config
from wqe.rl.ensemble import EnsemblePack
from wqe.rl.networks import LOW_PRECISION_KERNELS, Precision
from wqe.rl.replay import ReplayBuffer
from wqe.rl.trainer import pack_key, train, train_runs
from wqe.study.spec import SpecError, expand, parse_spec

from helpers import small_member

small = small_member

MEMBERS = [small(), small(hidden1=8, activation="softmax", minibatch=8, replay_steps=32),
           small(interval=3, tau=0.1, discount=0.9)]
TWINS = [small(algo="td3", hidden1=16, hidden2=16), small(algo="sac", hidden1=16, hidden2=16)]


def curves(res):
    return ([e.ret for e in res.episodes], [t.ret for t in res.tests], [t.weights for t in res.tests],
            [t.choices for t in res.tests], res.performance)


def _pack(members, precision, runs=2, obs=3, act=1):
    return EnsemblePack([members] * runs, obs, act, np.ones(act), ["softmax_tderror"] * runs, [1e-3] * runs,
                        ["scaled"] * runs, list(range(1, runs + 1)), precision=precision)


def _filled(obs=3, act=1, runs=2, n=256, seed=0):
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(n, obs, act, runs=runs)
    for _ in range(n):
        buf.add(rng.normal(size=(runs, obs)), rng.uniform(-1, 1, (runs, act)), rng.normal(size=runs),
                rng.normal(size=(runs, obs)), np.zeros(runs, dtype=bool))
    return buf


def test_fp32_hands_out_the_parameters_themselves():
    # The default path must be the code it was before mixed precision existed: the same tensors, no copies.
    ps = [torch.randn(2, 3, 4, requires_grad=True), torch.zeros(2, 1, 4, requires_grad=True)]
    mp = Precision("fp32")
    mp.track({"net": ps})
    assert mp.grad("net") is ps
    assert all(c.data_ptr() == p.data_ptr() and not c.requires_grad for c, p in zip(mp.const("net"), ps))
    with pytest.raises(ValueError, match="unknown precision 'fp16'"):
        Precision("fp16")


@pytest.mark.parametrize("members", [MEMBERS, TWINS], ids=["ddpg", "td3-sac"])
def test_bf16_copies_follow_the_fp32_masters_through_training(members):
    # After any number of updates, every low-precision copy is exactly its master rounded to bf16 (so no
    # forward pass ever reads a stale weight), the masters and Adam moments stay fp32, and the output layers
    # and biases are never copied.
    pack = _pack(members, "bf16")
    buf, gens = _filled(), [torch.Generator().manual_seed(r) for r in range(2)]
    for _ in range(7):
        pack.train_step(buf, gens)
    for g in pack.groups:
        assert g.opt_critic.m[0].dtype == torch.float32
        for name, masters in g.parameters().items():
            consts = g.mp.const(name)
            for i, (p, c) in enumerate(zip(masters, consts)):
                assert p.dtype == torch.float32
                if i in LOW_PRECISION_KERNELS:
                    assert c.dtype == torch.bfloat16
                    assert torch.equal(c, p.detach().to(torch.bfloat16)), (name, i)
                else:
                    assert c.dtype == torch.float32


def test_a_bf16_update_is_the_fp32_update_to_bf16_rounding():
    # The same members, seeds and minibatches: one update round in bf16 and in fp32 (computed here) must agree
    # to bf16's precision (8 bits of mantissa: relative 2^-8 per product), not bit for bit.
    buf = _filled()
    packs = {p: _pack(MEMBERS, p) for p in ("fp32", "bf16")}
    tds = {}
    for p, pack in packs.items():
        gens = [torch.Generator().manual_seed(r) for r in range(2)]
        batch = buf.sample(pack.batch_max, gens)
        tds[p] = [g.update(batch.head(g.batch)) for g in pack.groups]
    for a, b in zip(tds["fp32"], tds["bf16"]):
        assert a.dtype == b.dtype == torch.float32
        torch.testing.assert_close(b, a, rtol=3e-2, atol=3e-2 * float(a.abs().mean()))
        assert not torch.equal(a, b)  # it really computed in bf16
    for ga, gb in zip(packs["fp32"].groups, packs["bf16"].groups):
        for pa, pb in zip(ga.actor + ga.critic, gb.actor + gb.critic):
            # One Adam step moves each weight by about lr; the two steps agree to a fraction of it.
            assert float((pa - pb).detach().abs().max()) < 2e-3


def test_bf16_runs_equal_alone_and_packed_and_repeat_exactly():
    # A bf16 run's numbers depend only on its seed, as in fp32: packed runs equal the same runs alone, and a
    # rerun gives the same curves bit for bit.
    cfgs = [train_config(env="pendulum", steps=400, seed=s, test_interval=1, precision="bf16", aggregation=a)
            for s, a in ((1, "softmax_tderror"), (2, "average"))]
    packed = train_runs(cfgs, [MEMBERS] * 2, device="cpu")
    alone = [train(c, MEMBERS, device="cpu") for c in cfgs]
    assert [curves(r) for r in packed] == [curves(r) for r in alone]
    fp32 = train(cfgs[0].model_copy(update={"precision": "fp32"}), MEMBERS, device="cpu")
    assert curves(fp32)[1] != curves(alone[0])[1]  # the precision reached the networks
    assert all(np.isfinite(r.performance) for r in packed)


def test_precision_is_part_of_the_pack_key_and_validated():
    a = train_config(env="pendulum", steps=100)
    b = a.model_copy(update={"precision": "bf16"})
    assert pack_key(a, MEMBERS) != pack_key(b, MEMBERS)
    with pytest.raises(ConfigError, match="precision"):
        train_config(env="pendulum", precision="fp16")


def test_a_spec_sets_the_precision_of_its_runs():
    text = """
envs = ["pendulum"]
aggregations = ["average"]
modes = ["online"]
steps = 100
precision = "bf16"
[members]
source = "presets"
groups = ["3good"]
"""
    _, runs = expand(parse_spec(text, "bf16.toml"))
    assert {r.config["precision"] for r in runs} == {"bf16"}
    with pytest.raises(SpecError, match="precision"):
        parse_spec(text.replace('"bf16"', '"fp8"'), "bad.toml")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here (runs where one is present)")
def test_a_bf16_pack_trains_on_cuda():
    # The tensor-core path: finite results, the random phase identical to the CPU's, copies in bf16 on the GPU.
    cfgs = [train_config(env="pendulum", steps=400, seed=s, test_interval=1, precision="bf16") for s in (1, 2)]
    gpu = train_runs(cfgs, [MEMBERS] * 2, device="cuda")
    cpu = train_runs(cfgs, [MEMBERS] * 2, device="cpu")
    for g, c in zip(gpu, cpu):
        assert [e.ret for e in g.episodes][:2] == [e.ret for e in c.episodes][:2]
        assert np.isfinite(g.performance) and len(g.tests) == len(c.tests)
