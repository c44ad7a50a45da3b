"""Every seed formula of wqe.study.seeds, against numbers worked by hand from its documented formulas, and the
seeds a created study stores (ensemble runs from `expand`, a tuning study's first trials)."""

from sqlalchemy import select

from helpers import new_study
from wqe.study import seeds
from wqe.study.spec import expand, parse_spec


def test_the_constants_are_the_documented_ones():
    assert seeds.SEED_STRIDE == 100_000
    assert (seeds.TRIAL_SEEDS, seeds.SEED_BLOCK, seeds.TUNING_STREAMS) == (20_000, 1_000, 40)
    assert seeds.RETRAIN_SEEDS == 20_000 + 40 * 1_000 == 60_000
    assert seeds.ASK_SEED_FACTOR == 7919


def test_each_formula_by_hand():
    # S * 100000 + k * runs + r
    assert seeds.run_seed(0, 3) == 3
    assert seeds.run_seed(4, 0) == 400_000
    assert seeds.run_seed(2, 1, draw=3, runs=5) == 200_000 + 15 + 1 == 200_016
    # S * 100000 + 20000 + k * 1000 + n
    assert seeds.trial_seed(0, 0, 0) == 20_000
    assert seeds.trial_seed(1, 2, 7) == 100_000 + 20_000 + 2_000 + 7 == 122_007
    # S * 100000 + 60000 + k * 1000 + r
    assert seeds.retrain_seed(0, 0, 0) == 60_000
    assert seeds.retrain_seed(1, 2, 4) == 100_000 + 60_000 + 2_000 + 4 == 162_004
    # (S * 100000 + 20000 + k * 1000 + n) * 7919 + 1
    assert seeds.ask_seed(0, 0, 0) == 20_000 * 7919 + 1 == 158_380_001
    assert seeds.ask_seed(0, 1, 3) == 21_003 * 7919 + 1 == 166_322_758
    assert seeds.ask_seed(3, 39, 999) == (300_000 + 20_000 + 39_000 + 999) * 7919 + 1 == 2_850_832_082


RANDOM = """
envs = ["pendulum"]
aggregations = ["average", "softmax_tderror"]
modes = ["online", "alternate"]
runs = 2
steps = 100
seed = 3
[members]
source = "random"
ensembles = 3
size = 2
"""

INLINE = """
envs = ["pendulum"]
aggregations = ["average", "softmax_tderror"]
modes = ["online"]
runs = 3
steps = 100
seed = 1
[members]
source = "inline"
[members.groups]
a = [{}]
b = [{}, {}]
"""


def test_expand_gives_random_draws_their_own_seeds_and_groups_shared_ones():
    ensembles, runs = expand(parse_spec(RANDOM))
    groups = [e.group for e in ensembles]
    for r in runs:  # replicate r of draw k: 3 * 100000 + k * 2 + r, for every aggregation and mode
        assert r.seed == 300_000 + groups.index(r.group) * 2 + r.replicate == r.config["seed"]
    assert sorted({r.seed for r in runs}) == [300_000 + i for i in range(6)]
    _, runs = expand(parse_spec(INLINE))
    assert all(r.seed == 100_000 + r.replicate for r in runs) and {r.seed for r in runs} == {100_000, 100_001, 100_002}


TUNING = """
kind = "tuning"
envs = ["pendulum"]
aggregations = ["average"]
modes = ["online"]
runs = 1
steps = 100
seed = 2
[members]
source = "random"
ensembles = 2
size = 2
[members.space]
hidden1 = [8, 16]
hidden2 = [8]
[tuning]
tuners = ["random", "tpe"]
seeds = 2
trials = 3
parallel = 2
retrain = 1
"""


def test_a_created_tuning_study_stores_the_documented_seeds(tmp_path):
    from wqe.store.engine import make_engine, sessions
    from wqe.store.models import Run, Tuner, TuningRun

    url = f"sqlite:///{tmp_path / 'wqe.db'}"
    sid = new_study(url, TUNING, "t")
    with sessions(make_engine(url))() as s:
        ens = s.scalars(select(Run).where(Run.study_id == sid, Run.group_name.like("random-%"))).all()
        assert sorted(r.seed for r in ens) == [200_000, 200_001]
        tuners = s.scalars(select(Tuner).where(Tuner.study_id == sid).order_by(Tuner.id)).all()
        assert [(t.tuner, t.seed) for t in tuners] == [("random", 0), ("random", 1), ("tpe", 0), ("tpe", 1)]
        for k, t in enumerate(tuners):  # the first batch of each stream: trials 0 and 1
            got = s.execute(select(TuningRun.number, Run.seed).join(Run, Run.id == TuningRun.run_id).where(
                TuningRun.tuner_id == t.id).order_by(TuningRun.number)).all()
            assert [tuple(g) for g in got] == [(n, 200_000 + 20_000 + k * 1_000 + n) for n in (0, 1)]


def test_ask_seeds_stay_below_numpys_limit_for_any_study_seed():
    # (6 * 100_000 + 20_000) * 7919 + 1 = 4_909_780_001 passes 2**32 - 1, which numpy refuses: reduced mod 2**32,
    # as 4_909_780_001 - 4_294_967_296 = 614_812_705; seeds below the limit are unchanged.
    import numpy as np
    import optuna

    assert seeds.ask_seed(6, 0, 0) == 614_812_705
    assert seeds.ask_seed(5, 0, 0) == 4_117_880_001  # below the limit: as before
    for study_seed in (0, 5, 6, 1000, 10**6):
        s = seeds.ask_seed(study_seed, 39, 999)
        np.random.default_rng(s)  # accepted
        optuna.samplers.RandomSampler(seed=s)
        assert 0 <= s < 2**32
