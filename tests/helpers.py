"""Shared by the test modules: the tiny real study they run, and the environment for CLI subprocesses."""

import os
from pathlib import Path

import wqe

#: Subprocesses import the same wqe as the tests, wherever it is installed from.
SUBPROCESS_ENV = {**os.environ, "PYTHONPATH": str(Path(wqe.__file__).resolve().parents[1])}

#: A study that trains in seconds: 2 aggregations x 2 modes x ``runs``, 8-unit members, 100 random steps first.
TINY = """
description = "tiny"
envs = ["pendulum"]
aggregations = ["average", "softmax_tderror"]
modes = ["online", "alternate"]
runs = {runs}
steps = {steps}
test_interval = 1
metric_window = 2

[members]
source = "inline"
defaults = {{ hidden1 = 8, hidden2 = 8, observation_steps = 100 }}
[members.groups]
pair = [{{ learning_rate = 1e-3 }}, {{ activation = "softmax", reward_scale = 1.0 }}]
"""


def tiny_spec(runs: int, steps: int) -> str:
    """The tiny study's TOML text."""
    return TINY.format(runs=runs, steps=steps)


def new_study(url: str, spec_text: str, name: str = "s") -> int:
    """Migrate the database at ``url``, store a study from ``spec_text`` under ``name``; returns its id."""
    from wqe.store.engine import make_engine, sessions, upgrade
    from wqe.study.create import create_study
    from wqe.study.spec import parse_spec

    engine = make_engine(url)
    upgrade(engine)
    with sessions(engine)() as s:
        return create_study(s, name, name, spec_text, parse_spec(spec_text), {}).id


def small_member(**kw):
    """A 16-16 member that trains in seconds (lr 1e-3, reward scale 0.1, 200 random steps first)."""
    from wqe.rl.config import MemberConfig

    base = dict(hidden1=16, hidden2=16, lr_actor=1e-3, lr_critic=1e-3, reward_scale=0.1, observation_steps=200)
    return MemberConfig(**{**base, **kw})
