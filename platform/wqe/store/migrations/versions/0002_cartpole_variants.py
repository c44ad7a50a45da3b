"""cart-pole variants: stored 'cartpole' results ran the corrected physics unless they set grl_quirk

Before this revision the env key ``cartpole`` meant the textbook dynamics (theta_dot^2), and GRL's dynamics as
the paper ran them needed ``env_options = {cartpole = {grl_quirk = true}}``. Now ``cartpole`` is GRL's and
``cartpole-corrected`` the textbook one, so stored rows are renamed to what they actually ran: runs and
ensembles of ``cartpole`` without ``grl_quirk`` become ``cartpole-corrected``; with it, they stay ``cartpole``
and lose the option (the physics is part of the env now). Study specs are renamed the same way.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15 19:00:00
"""
from __future__ import annotations

import json
from typing import Any

import sqlalchemy as sa
from alembic import op

revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None

OLD, NEW = "cartpole", "cartpole-corrected"


def _json(value: Any) -> Any:
    return json.loads(value) if isinstance(value, str) else value


def _ran_grl(env_options: dict[str, Any] | None) -> bool:
    return bool((env_options or {}).get("grl_quirk"))


def _rename_spec(spec: dict[str, Any]) -> dict[str, Any]:
    spec = dict(spec)
    if OLD not in spec.get("envs", []):
        return spec
    opts = dict(spec.get("env_options") or {})
    grl = _ran_grl(opts.get(OLD))
    if grl:
        opts[OLD] = {k: v for k, v in opts[OLD].items() if k != "grl_quirk"}
        if not opts[OLD]:
            del opts[OLD]
        spec["env_options"] = opts
        return spec
    key = lambda e: NEW if e == OLD else e  # noqa: E731
    spec["envs"] = [key(e) for e in spec["envs"]]
    for name in ("runs", "steps", "env_options"):
        if isinstance(spec.get(name), dict):
            spec[name] = {key(k): v for k, v in spec[name].items()}
    return spec


def upgrade() -> None:
    conn = op.get_bind()
    meta = sa.MetaData()
    runs = sa.Table("runs", meta, sa.Column("id", sa.Integer), sa.Column("ensemble_id", sa.Integer),
                    sa.Column("env", sa.String), sa.Column("config", sa.JSON))
    ensembles = sa.Table("ensembles", meta, sa.Column("id", sa.Integer), sa.Column("env", sa.String))
    studies = sa.Table("studies", meta, sa.Column("id", sa.Integer), sa.Column("spec", sa.JSON),
                       sa.Column("spec_text", sa.Text))
    corrected_ensembles: set[int] = set()
    grl_ensembles: set[int] = set()
    for row in conn.execute(sa.select(runs.c.id, runs.c.ensemble_id, runs.c.config).where(runs.c.env == OLD)):
        config = dict(_json(row.config))
        opts = dict(config.get("env_options") or {})
        if _ran_grl(opts):
            grl_ensembles.add(row.ensemble_id)
            config["env_options"] = {k: v for k, v in opts.items() if k != "grl_quirk"}
            conn.execute(runs.update().where(runs.c.id == row.id).values(config=config))
        else:
            corrected_ensembles.add(row.ensemble_id)
            config["env"] = NEW
            conn.execute(runs.update().where(runs.c.id == row.id).values(env=NEW, config=config))
    if corrected_ensembles:
        conn.execute(ensembles.update().where(ensembles.c.id.in_(corrected_ensembles)).values(env=NEW))
    for row in conn.execute(sa.select(studies.c.id, studies.c.spec, studies.c.spec_text)):
        spec = _json(row.spec)
        renamed = _rename_spec(spec)
        if renamed != spec:
            text = row.spec_text
            if NEW in renamed.get("envs", []):  # the spec as written still says cartpole: say what it ran
                text = (f"# wqe schema 0002: '{OLD}' below ran the corrected physics and is stored as '{NEW}'\n"
                        + text)
            conn.execute(studies.update().where(studies.c.id == row.id).values(spec=renamed, spec_text=text))


def downgrade() -> None:
    raise NotImplementedError("the cart-pole rename is one way: older wqe versions cannot tell the variants apart")
