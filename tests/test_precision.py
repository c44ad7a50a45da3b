"""Mixed precision (``precision = "bf16"``): bf16 matrix products over fp32 master weights."""

import json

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


# ------------------------------------------------------------------------------- where bf16 is native, "auto"
def fake_cpu(monkeypatch, tmp_path, capability, flags, key="flags"):
    """This process sees a CPU with torch capability ``capability`` and ``/proc/cpuinfo`` flags ``flags``."""
    from wqe.rl import hardware

    info = tmp_path / f"cpuinfo-{capability}-{'-'.join(flags) or 'none'}"
    info.write_text(f"processor\t: 0\nmodel name\t: Test CPU {capability}\n{key}\t\t: fpu sse2 {' '.join(flags)}\n\n"
                    "processor\t: 1\nmodel name\t: Test CPU\nflags\t\t: fpu\n")
    monkeypatch.setattr(hardware, "CPUINFO", info)
    monkeypatch.setattr(hardware, "cpu_capability", lambda: capability)
    monkeypatch.setattr(hardware, "warned", set())


@pytest.mark.parametrize("capability, flags, key, native", [
    ("AVX2", ["avx2", "fma"], "flags", False),  # an AMD EPYC of the project's kind: emulated
    ("AVX512", ["avx2", "avx512f", "avx512bw"], "flags", False),  # AVX-512 without its BF16 extension
    ("AVX512", ["avx512f", "avx512_bf16"], "flags", True),  # AMD Zen 4, Intel Cooper Lake
    ("AVX512", ["avx512f", "amx_bf16", "amx_tile"], "flags", True),  # Intel Sapphire Rapids: AMX
    ("AVX512_BF16", [], "flags", True),  # a torch that names the extension itself
    ("DEFAULT", ["asimd", "bf16"], "Features", True),  # aarch64 with BF16 (Graviton 3)
])
def test_native_bf16_reads_the_cpu_flags(monkeypatch, tmp_path, capability, flags, key, native):
    from wqe.rl import hardware

    fake_cpu(monkeypatch, tmp_path, capability, flags, key)
    assert hardware.native_bf16("cpu") is native
    line = hardware.machine_description("cpu")
    assert line.startswith(f"Test CPU {capability}, torch CPU capability {capability} ")
    assert ("native bf16" if native else "bf16 emulated") in line and "\n" not in line


@pytest.mark.parametrize("capability, native", [((7, 0), False), ((8, 0), True), ((9, 0), True)])
def test_native_bf16_on_a_gpu_needs_compute_capability_8(monkeypatch, capability, native):
    from wqe.rl import hardware

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: capability)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)  # torch says so even where emulated
    assert hardware.native_bf16("cuda") is native
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert hardware.native_bf16("cuda") is False


def emulation_lines(caplog):
    return [r.getMessage() for r in caplog.records if r.getMessage().startswith("bf16 is emulated")]


def test_bf16_where_it_is_emulated_warns_once_per_process(monkeypatch, tmp_path, caplog):
    fake_cpu(monkeypatch, tmp_path, "AVX2", ["avx2"])
    with caplog.at_level("WARNING"):
        _pack(MEMBERS, "fp32")
        assert emulation_lines(caplog) == []  # fp32 is never emulated
        for _ in range(3):  # a worker trains pack after pack: one line, not one per pack
            _pack(MEMBERS, "bf16")
    assert emulation_lines(caplog) == [
        'bf16 is emulated on this CPU (AVX2, no AVX-512 BF16/AMX): expect it several times slower than fp32; '
        'use precision = "fp32" or "auto"']


def test_bf16_where_it_is_native_does_not_warn(monkeypatch, tmp_path, caplog):
    fake_cpu(monkeypatch, tmp_path, "AVX512", ["avx512f", "amx_bf16", "amx_tile"])
    with caplog.at_level("WARNING"):
        _pack(MEMBERS, "bf16")
    assert emulation_lines(caplog) == []


@pytest.fixture
def auto_cache(monkeypatch, tmp_path):
    """An empty decision cache file and in-process memo; the cache file's path."""
    from wqe.rl import precision

    monkeypatch.setenv("WQE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(precision, "decisions", {})
    return tmp_path / "cache" / "precision.json"


def never(): raise AssertionError("the pilot ran where nothing should be timed")  # noqa: E704


def test_auto_is_fp32_where_bf16_is_emulated_without_timing(monkeypatch, tmp_path, auto_cache):
    from wqe.rl import precision, trainer

    fake_cpu(monkeypatch, tmp_path, "AVX2", ["avx2"])
    assert precision.resolve_precision("auto", "cpu", "any shape", never) == "fp32"
    assert precision.resolve_precision("bf16", "cpu", "any shape", never) == "bf16"  # asked for: as asked
    monkeypatch.setattr(trainer, "pilot_seconds", lambda *a, **k: never())
    cfg = train_config(env="pendulum", steps=300, seed=1, test_interval=1, precision="auto")
    auto = train(cfg, MEMBERS, device="cpu")
    fp32 = train(cfg.model_copy(update={"precision": "fp32"}), MEMBERS, device="cpu")
    assert auto.precision == "fp32" and fp32.precision == "fp32" and curves(auto) == curves(fp32)
    assert not auto_cache.exists()  # nothing measured, nothing cached


def test_auto_where_bf16_is_native_takes_the_pilots_decision_once(monkeypatch, tmp_path, auto_cache):
    from wqe.rl import hardware, precision

    fake_cpu(monkeypatch, tmp_path, "AVX512", ["amx_bf16", "amx_tile"])
    calls = []

    def pilot(fp32, bf16):
        return lambda: calls.append(1) or {"fp32": fp32, "bf16": bf16}

    assert precision.resolve_precision("auto", "cpu", "shape A", pilot(1.0, 0.5)) == "bf16"
    assert precision.resolve_precision("auto", "cpu", "shape A", never) == "bf16"  # remembered in-process
    assert len(calls) == 1
    cached = json.loads(auto_cache.read_text())
    key = f"{hardware.machine_description('cpu')} | {torch.get_num_threads()} threads | shape A"
    assert list(cached) == [key] and cached[key]["precision"] == "bf16" and cached[key]["fp32_s"] == 1.0
    monkeypatch.setattr(precision, "decisions", {})  # a new process on this machine: the file decides
    assert precision.resolve_precision("auto", "cpu", "shape A", never) == "bf16"
    # bf16 must win by the margin: 5% faster is timing noise, fp32 stays; another shape pilots on its own.
    assert precision.resolve_precision("auto", "cpu", "shape B", pilot(1.0, 0.95)) == "fp32"
    assert len(calls) == 2 and len(json.loads(auto_cache.read_text())) == 2
    # the same machine and shape at another thread count: bf16's gain changes with the threads, so it pilots
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(threads + 1)
        assert precision.resolve_precision("auto", "cpu", "shape A", pilot(1.0, 2.0)) == "fp32" and len(calls) == 3
    finally:
        torch.set_num_threads(threads)
    assert precision.resolve_precision("auto", "cpu", "shape A", never) == "bf16"  # back at its count: remembered
    fake_cpu(monkeypatch, tmp_path, "AVX512_BF16", [])  # another machine (model, capability): its own decision
    assert precision.resolve_precision("auto", "cpu", "shape A", pilot(1.0, 2.0)) == "fp32" and len(calls) == 4


def test_an_auto_run_is_the_run_of_its_resolved_precision(monkeypatch, tmp_path, auto_cache):
    # The pilot really runs (a "native" machine) and the run is then bit for bit the bf16 run: the pilot draws
    # from no stream of the run's.
    from wqe.rl import precision, trainer

    fake_cpu(monkeypatch, tmp_path, "AVX512", ["amx_bf16"])
    seen = []

    def timed(*args, **kw):
        seen.append(precision.pilot_seconds(*args, **kw))
        return {"fp32": 1.0, "bf16": 0.1}  # whatever it measured, say bf16 pays

    monkeypatch.setattr(trainer, "pilot_seconds", timed)
    cfgs = [train_config(env="pendulum", steps=300, seed=s, test_interval=1, precision="auto") for s in (1, 2)]
    auto = train_runs(cfgs, [MEMBERS] * 2, device="cpu")
    bf16 = train_runs([c.model_copy(update={"precision": "bf16"}) for c in cfgs], [MEMBERS] * 2, device="cpu")
    assert len(seen) == 1 and all(v > 0 and np.isfinite(v) for v in seen[0].values()) and set(seen[0]) == {
        "fp32", "bf16"}
    assert [r.precision for r in auto] == ["bf16", "bf16"] and [curves(r) for r in auto] == [curves(r) for r in bf16]
    assert auto[0].to_dict()["precision"] == "bf16"
    train_runs(cfgs, [MEMBERS] * 2, device="cpu")  # the same shape again: decided, no second pilot
    assert len(seen) == 1


def test_auto_packs_with_auto_only_and_a_spec_accepts_it():
    a = train_config(env="pendulum", steps=100, precision="auto")
    assert pack_key(a, MEMBERS) == pack_key(a.model_copy(update={"seed": 5}), MEMBERS)
    assert pack_key(a, MEMBERS) not in {pack_key(a.model_copy(update={"precision": p}), MEMBERS)
                                        for p in ("fp32", "bf16")}
    text = ('envs = ["pendulum"]\naggregations = ["average"]\nmodes = ["online"]\nsteps = 100\nprecision = "auto"\n'
            '[members]\nsource = "presets"\ngroups = ["3good"]\n')
    assert {r.config["precision"] for r in expand(parse_spec(text, "auto.toml"))[1]} == {"auto"}


def test_a_worker_warns_once_for_all_its_bf16_packs(monkeypatch, tmp_path, sqlite_url, caplog):
    # A worker trains pack after pack in one process: the emulation warning is one line, not one per pack.
    import helpers
    from wqe.study import worker

    fake_cpu(monkeypatch, tmp_path, "AVX2", ["avx2"])
    spec = helpers.tiny_spec(1, 150).replace("metric_window = 2", 'metric_window = 2\nprecision = "bf16"')
    sid = helpers.new_study(sqlite_url, spec)
    with caplog.at_level("WARNING"):
        assert worker.work(sqlite_url, [sid], pack=1, checkpoints=worker.CheckpointSettings(None, 0.0)) == 4
    assert len(emulation_lines(caplog)) == 1


def test_a_study_stores_the_precision_each_run_computed_in(monkeypatch, tmp_path, sqlite_url, auto_cache):
    # "auto" resolves per pack on the machine that trains it (here one that says bf16 pays): the store keeps
    # each run's answer when it ends (schema 0007) and the runs export shows it; a fp32 study's runs say fp32.
    import helpers
    from sqlalchemy import select

    from wqe.analysis.exports import export_table
    from wqe.rl import trainer
    from wqe.store.engine import make_engine, sessions
    from wqe.store.models import Run
    from wqe.study import worker
    from wqe.study.queue import get_study

    fake_cpu(monkeypatch, tmp_path, "AVX512", ["amx_bf16"])
    pilots = []
    monkeypatch.setattr(trainer, "pilot_seconds", lambda *a, **k: pilots.append(1) or {"fp32": 1.0, "bf16": 0.1})
    spec = helpers.tiny_spec(1, 150)
    helpers.new_study(sqlite_url, spec.replace("metric_window = 2", 'metric_window = 2\nprecision = "auto"'), "auto")
    helpers.new_study(sqlite_url, spec, "plain")
    with sessions(make_engine(sqlite_url))() as s:
        assert s.scalars(select(Run.precision)).all() == [None] * 8  # nothing resolved before a run ends
    assert worker.work(sqlite_url, None, pack=1, checkpoints=worker.CheckpointSettings(None, 0.0)) == 8
    assert len(pilots) == 1  # one pack shape: piloted once, then remembered
    with sessions(make_engine(sqlite_url))() as s:
        for name, want in (("auto", "bf16"), ("plain", "fp32")):
            _, rows = export_table(s, get_study(s, name), "runs")
            assert len(rows) == 4 and [r["precision"] for r in rows] == [want] * 4
            assert {r["status"] for r in rows} == {"done"}
