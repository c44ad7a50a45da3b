"""Every seed of a study, in one place: its runs, its tuner streams' trials and retrains, and the samplers'.

A study with ``seed = S`` owns the block of :data:`SEED_STRIDE` seeds from ``S * SEED_STRIDE``:

- Preset and inline groups: replicate ``r`` of every cell trains with seed ``S * SEED_STRIDE + r``, so cells
  that are compared on the same ensemble also share initial weights and random streams (common random
  numbers), which makes the paired comparison between aggregations sharper.
- Random ensembles are independent draws, so each gets its own seeds: replicate ``r`` of draw ``k`` (the
  ensemble's index among its env's draws) trains with ``S * SEED_STRIDE + k * runs + r``; the aggregations
  and modes of one ensemble still share them (the paired design).
- A tuning study: its random ensembles' runs take the first :data:`TRIAL_SEEDS` of the block; trial ``n`` of
  tuner stream ``k`` takes ``S * SEED_STRIDE + TRIAL_SEEDS + k * SEED_BLOCK + n``; retrain ``r`` of stream
  ``k``'s best trial takes ``S * SEED_STRIDE + RETRAIN_SEEDS + k * SEED_BLOCK + r``, where ``RETRAIN_SEEDS =
  TRIAL_SEEDS + TUNING_STREAMS * SEED_BLOCK``: never a seed any trial or ensemble run used (so selection
  bias does not flatter tuning).
- The sampler that asks trial ``n`` of stream ``k`` is seeded with ``(trial_seed * ASK_SEED_FACTOR + 1) mod 2**32``.

The spec's validation keeps each part inside its range (``ensembles * runs <= SEED_STRIDE``, at most
``TUNING_STREAMS`` streams of fewer than ``SEED_BLOCK`` trials, ``ensembles * runs <= TRIAL_SEEDS`` in a
tuning study).
"""

from __future__ import annotations

#: Seeds per study seed: study ``S`` owns ``[S * SEED_STRIDE, (S + 1) * SEED_STRIDE)``.
SEED_STRIDE = 100_000
#: A tuning study's block: the random ensembles' runs take the first TRIAL_SEEDS, each tuner stream's trials
#: a SEED_BLOCK of their own after them (TUNING_STREAMS streams at most), and the retrains come after all those.
TRIAL_SEEDS, SEED_BLOCK, TUNING_STREAMS = 20_000, 1_000, 40
RETRAIN_SEEDS = TRIAL_SEEDS + TUNING_STREAMS * SEED_BLOCK
#: From a trial's run seed to the seed of the sampler that asks it (7919, the 1000th prime).
ASK_SEED_FACTOR = 7919
#: Seeds numpy accepts are below this.
SEED_LIMIT = 2**32


def run_seed(study_seed: int, replicate: int, draw: int = 0, runs: int = 0) -> int:
    """Replicate ``replicate`` of an ensemble's cell: ``S * SEED_STRIDE + draw * runs + replicate`` (draw 0: a
    preset or inline group, whose cells share seeds; a random ensemble's index among its env's draws)."""
    return study_seed * SEED_STRIDE + draw * runs + replicate


def trial_seed(study_seed: int, stream: int, number: int) -> int:
    """The run seed of trial ``number`` of the study's tuner stream ``stream`` (its index in the study)."""
    return study_seed * SEED_STRIDE + TRIAL_SEEDS + stream * SEED_BLOCK + number


def retrain_seed(study_seed: int, stream: int, retrain: int) -> int:
    """The run seed of retrain ``retrain`` of stream ``stream``'s best trial: fresh, no trial or ensemble's."""
    return study_seed * SEED_STRIDE + RETRAIN_SEEDS + stream * SEED_BLOCK + retrain


def ask_seed(study_seed: int, stream: int, number: int) -> int:
    """The seed of the sampler that asks trial ``number`` of stream ``stream``."""
    # A sampler is made again for every ask (asks happen in whichever worker advances), seeded by the stream
    # and the trial number: a fixed seed would repeat its first draw at every ask.
    # numpy (Optuna's samplers) takes seeds below 2**32: reduced modulo it, every seed that was valid before is
    # the same, and a study seed of 6 or more (whose products pass 2**32) no longer stops its streams.
    return (trial_seed(study_seed, stream, number) * ASK_SEED_FACTOR + 1) % SEED_LIMIT
