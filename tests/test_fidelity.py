"""Where the shipped specs must run the system the paper ran: presets, random-ensemble draws and seeds, the
authors' online exploration, training-only random starts, and stored cart-pole results after the rename."""

import json

import numpy as np
import pytest
import sqlalchemy as sa

import wqe.rl.ensemble as ensemble_mod
from wqe.rl import presets
from wqe.rl.config import train_config
from wqe.rl.trainer import train, train_runs
from wqe.study.spec import expand, find_spec, parse_spec

from helpers import small_member


# The bad members of the authors' public 1good_2bad files (renata-garcia/wce_ddpg@9b8fbdf,
# cfg/agent_{pd,cp,hc}_1good_2bad_j0.yaml), typed from the YAMLs: lr_actor/lr_critic act L1-L2 interval gamma rs.
PUBLIC_1GOOD2BAD = {
    "pendulum": [(1e-4, 1e-3, "softmax", 100, 50, 100, 0.99, 1.0), (1e-4, 1e-3, "softmax", 100, 50, 10, 0.99, 1.0)],
    "cartpole": [(1e-3, 1e-4, "softmax", 100, 50, 10, 0.99, 1.0), (1e-3, 1e-3, "softmax", 100, 50, 100, 0.99, 1.0)],
    "halfcheetah": [(1e-4, 1e-4, "softmax", 100, 50, 100, 0.99, 1.0),
                    (1e-3, 1e-4, "softmax", 100, 50, 100, 0.99, 1.0)],
}


def _t(m):
    return (m.lr_actor, m.lr_critic, m.activation, m.hidden1, m.hidden2, m.interval, m.discount, m.reward_scale)


@pytest.mark.parametrize("env", ["pendulum", "cartpole", "halfcheetah"])
def test_1good3bad_is_the_public_1good2bad_plus_one_1good7bad_member(env):
    good = presets.group(env, "best_single")[0]
    two, three = presets.group(env, "1good2bad"), presets.group(env, "1good3bad")
    one, seven = presets.group(env, "1good1bad"), presets.group(env, "1good7bad")
    assert [_t(m) for m in two[1:]] == PUBLIC_1GOOD2BAD[env] and _t(two[0]) == _t(good)
    # 1good3bad = 1good2bad + the first 1good7bad bad member that 1good2bad lacks (the authors' order)
    extra = next(m for m in seven[1:] if _t(m) not in PUBLIC_1GOOD2BAD[env])
    assert [_t(m) for m in three] == [_t(m) for m in two] + [_t(extra)]
    assert [m.role for m in three] == ["good", "bad", "bad", "bad"]
    # the groups nest, and every bad group has a reward-scale-1 softmax member, as every public one does
    for small_g, big_g in ((one, two), (two, three), (three, seven)):
        assert {_t(m) for m in small_g} <= {_t(m) for m in big_g}
    for g in (one, two, three, seven):
        assert any(m.activation == "softmax" and m.reward_scale == 1.0 for m in g[1:])
    assert presets.group("cartpole-corrected", "1good3bad") == presets.group("cartpole", "1good3bad")


def test_swimmer_random30_draws_a_schedule_per_ensemble_and_a_seed_per_ensemble():
    spec = parse_spec(find_spec("swimmer-random30").read_text())
    ensembles, runs = expand(spec)
    assert len(ensembles) == 30 and len(runs) == 60
    for e in ensembles:  # one replay_steps / minibatch pair per ensemble, as in the authors' code
        assert len({(m.replay_steps, m.minibatch) for m in e.members}) == 1
    assert len({(e.members[0].replay_steps, e.members[0].minibatch) for e in ensembles}) > 1  # still drawn
    by_ensemble = {}
    for r in runs:
        by_ensemble.setdefault(r.ensemble, set()).add(r.seed)
    assert all(len(seeds) == 1 for seeds in by_ensemble.values())  # both aggregations of one ensemble: paired
    assert len({next(iter(s)) for s in by_ensemble.values()}) == 30  # every ensemble its own seed
    assert {r.config["member_epsilon"] for r in runs} == {0.05}


def test_per_member_schedules_stay_available_and_seeds_stay_distinct_with_replicates():
    text = find_spec("swimmer-random30").read_text().replace('batch_draw = "ensemble"', 'batch_draw = "member"')
    text = text.replace("runs = 1\n", "runs = 3\n")
    ensembles, runs = expand(parse_spec(text))
    assert any(len({(m.replay_steps, m.minibatch) for m in e.members}) > 1 for e in ensembles)
    seeds = {(r.ensemble, r.replicate): r.seed for r in runs}
    assert len(set(seeds.values())) == 30 * 3
    for r in runs:  # the cells of one ensemble and replicate share the seed
        assert r.seed == seeds[(r.ensemble, r.replicate)]


def test_too_many_random_seeds_is_a_spec_error():
    from wqe.study.spec import SpecError

    text = find_spec("swimmer-random30").read_text().replace("ensembles = 30", "ensembles = 10000")
    with pytest.raises(SpecError, match="seeds"):
        parse_spec(text.replace("runs = 1\n", "runs = 11\n"))


def test_preset_studies_keep_common_random_numbers_across_groups():
    spec = parse_spec(find_spec("pendulum-groups").read_text())
    _, runs = expand(spec)
    by_rep = {}
    for r in runs:
        by_rep.setdefault(r.replicate, set()).add(r.seed)
    assert all(len(s) == 1 for s in by_rep.values()) and len(by_rep) == 30


@pytest.mark.parametrize("name", ["pendulum-groups", "cartpole-groups", "halfcheetah-groups", "paper-regret",
                                  "swimmer-random30"])
def test_reproduction_specs_explore_like_the_authors(name):
    _, runs = expand(parse_spec(find_spec(name).read_text()))
    assert {r.config["member_epsilon"] for r in runs} == {0.05}


def _record_overrides(monkeypatch):
    seen = []
    original = ensemble_mod.EnsemblePack.act

    def act(self, obs, override=None):
        if override is not None:
            seen.append(override.copy())
        return original(self, obs, override)

    monkeypatch.setattr(ensemble_mod.EnsemblePack, "act", act)
    return seen


def test_online_member_epsilon_acts_with_a_uniform_random_member(monkeypatch):
    cheap = dict(observation_steps=100, replay_steps=1, minibatch=16)  # one update per 16 steps: fast
    members = [small_member(**cheap), small_member(hidden1=8, **cheap), small_member(interval=3, **cheap)]
    seen = _record_overrides(monkeypatch)
    cfg = train_config(env="pendulum", steps=2100, seed=1, mode="online", member_epsilon=0.2, test_interval=100)
    res = train(cfg, members, device="cpu")
    k = np.concatenate(seen)
    assert len(k) == 2000  # one draw per training step after the 100 random ones; none in test episodes
    explored = k[k >= 0]
    # Binomial(2000, 0.2): mean 400, sd 17.9; 5 sd either way
    assert 310 < len(explored) < 490
    counts = np.bincount(explored, minlength=3)
    assert counts.min() > len(explored) / 3 - 5 * np.sqrt(len(explored) * 2 / 9)  # uniform over members
    base = train(cfg.model_copy(update={"member_epsilon": 0.0}), members, device="cpu")
    assert [e.ret for e in res.episodes] != [e.ret for e in base.episodes]
    assert [e.ret for e in res.episodes[:1]] == [e.ret for e in base.episodes[:1]]  # the random phase is shared


def test_member_epsilon_leaves_alternate_mode_alone_and_packs_stay_exact(monkeypatch):
    members = [small_member(replay_steps=16), small_member(hidden1=8, replay_steps=16)]
    alt = train_config(env="pendulum", steps=400, seed=2, mode="alternate", test_interval=1)
    a = train(alt, members, device="cpu")
    b = train(alt.model_copy(update={"member_epsilon": 0.5}), members, device="cpu")
    assert [t.ret for t in a.tests] == [t.ret for t in b.tests] and [e.ret for e in a.episodes] == \
        [e.ret for e in b.episodes]
    cfgs = [train_config(env="pendulum", steps=400, seed=s, mode=m, member_epsilon=e, test_interval=1)
            for s, m, e in ((3, "online", 0.3), (4, "online", 0.0), (5, "alternate", 0.3))]
    packed = train_runs(cfgs, [members] * 3, device="cpu")
    for p, c in zip(packed, cfgs):
        alone = train(c, members, device="cpu")
        assert [e.ret for e in p.episodes] == [e.ret for e in alone.episodes]
        assert [t.ret for t in p.tests] == [t.ret for t in alone.tests]


def test_random_start_randomises_training_episodes_only(monkeypatch):
    # GRL's pendulum draws a random start only when not testing; the test episodes start hanging down.
    starts = []
    import wqe.envs.grl as grl

    original = grl.BatchPendulum.reset

    def reset(self, rng):
        obs = original(self, rng)
        starts.append((self.random_start, self.state[:, 0].copy()))
        return obs

    monkeypatch.setattr(grl.BatchPendulum, "reset", reset)
    members = [small_member()]
    cfg = train_config(env="pendulum", steps=300, seed=4, test_interval=1, env_options={"random_start": True})
    res = train(cfg, members, device="cpu")
    train_starts = [s for rs, s in starts if rs]
    test_starts = [s for rs, s in starts if not rs]
    assert len(test_starts) == len(res.tests) and all(np.all(s == np.pi) for s in test_starts)
    assert len(train_starts) >= 3 and len({float(s[0]) for s in train_starts}) == len(train_starts)
    fixed = train(cfg.model_copy(update={"env_options": {}}), members, device="cpu")
    assert res.tests[0].ret == fixed.tests[0].ret  # the same untrained policy from the same start
    assert res.episodes[0].ret != fixed.episodes[0].ret


def test_stored_cartpole_runs_are_renamed_to_what_they_ran(tmp_path):
    # Before schema 0002 the key "cartpole" ran the textbook physics unless env_options set grl_quirk.
    from alembic import command

    from wqe.store.engine import alembic_config, make_engine

    engine = make_engine(f"sqlite:///{tmp_path / 'old.db'}")
    command.upgrade(alembic_config(engine), "0001")
    spec = {"envs": ["cartpole", "pendulum"], "steps": {"cartpole": 10, "pendulum": 10}, "runs": 1,
            "env_options": {}}
    grl_spec = {"envs": ["cartpole"], "steps": 10, "runs": 1, "env_options": {"cartpole": {"grl_quirk": True}}}
    with engine.begin() as c:
        for sid, sp in ((1, spec), (2, grl_spec)):
            c.execute(sa.text("INSERT INTO studies (id, name, spec_name, spec_text, spec, overrides, created_at) "
                              "VALUES (:i, :n, 'x', 'envs = [\"cartpole\"]', :s, '{}', '2026-01-01')"),
                      {"i": sid, "n": f"s{sid}", "s": json.dumps(sp)})
        rows = ((1, 1, 1, "cartpole", {}), (2, 1, 2, "pendulum", {}), (3, 2, 3, "cartpole", {"grl_quirk": True}))
        for rid, sid, eid, env, opts in rows:
            c.execute(sa.text("INSERT INTO ensembles (id, study_id, env, group_name) VALUES (:e, :s, :env, 'g')"),
                      {"e": eid, "s": sid, "env": env})
            cfg = {"env": env, "env_options": opts, "seed": 0}
            c.execute(sa.text("INSERT INTO runs (id, study_id, ensemble_id, env, group_name, aggregation, mode, seed, "
                              "replicate, config, status, attempts, progress_step, steps_total) VALUES "
                              "(:r, :s, :e, :env, 'g', 'average', 'online', 0, 0, :c, 'done', 1, 0, 10)"),
                      {"r": rid, "s": sid, "e": eid, "env": env, "c": json.dumps(cfg)})
    command.upgrade(alembic_config(engine), "head")
    with engine.connect() as c:
        runs = {r.id: (r.env, json.loads(r.config)) for r in c.execute(sa.text("SELECT id, env, config FROM runs"))}
        ens = dict(c.execute(sa.text("SELECT id, env FROM ensembles")).all())
        specs = {r.id: (json.loads(r.spec), r.spec_text) for r in c.execute(sa.text("SELECT id, spec, spec_text "
                                                                                    "FROM wqe_studies"))}
    assert runs[1] == ("cartpole-corrected", {"env": "cartpole-corrected", "env_options": {}, "seed": 0})
    assert runs[2][0] == "pendulum" and runs[3] == ("cartpole", {"env": "cartpole", "env_options": {}, "seed": 0})
    assert ens == {1: "cartpole-corrected", 2: "pendulum", 3: "cartpole"}
    assert specs[1][0]["envs"] == ["cartpole-corrected", "pendulum"] and "cartpole-corrected" in specs[1][0]["steps"]
    assert "corrected physics" in specs[1][1] and specs[2][0]["env_options"] == {}
    assert train_config(**runs[1][1]).env == "cartpole-corrected"  # a pending renamed run still trains
