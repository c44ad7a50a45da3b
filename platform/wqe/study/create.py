"""Creating a study: a spec expanded into its ensembles, members and runs, stored in one transaction.

A tuning study also gets its tuner streams (Optuna studies in Optuna's storage on the same database), which
Optuna writes on its own connection: so the study's rows are committed first, and the streams are started in
transactions of their own.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from wqe.store.models import Study
from wqe.study import tuning
from wqe.study.errors import QueueError
from wqe.study.names import STUDY_NAME_MAX, study_name_problem
from wqe.study.rows import ensemble_row, run_row
from wqe.study.spec import StudySpec, apply_overrides, check_envs, expand, find_spec, parse_spec


def check_name(session: Session, name: str) -> None:
    """QueueError unless ``name`` is a valid study name not taken in this database."""
    problem = study_name_problem(name)
    if problem:
        raise QueueError(f"bad study name {name!r}: {problem} (1-{STUDY_NAME_MAX} characters, no '/', no control "
                         "characters)")
    if session.scalar(select(Study.id).where(Study.name == name)) is not None:
        raise QueueError(f"study {name!r} already exists (use --name to create another copy)")


def create_study(session: Session, name: str, spec_name: str, spec_text: str, spec: StudySpec,
                 overrides: dict[str, Any]) -> Study:
    """Store a study with every ensemble, member and run (and a tuning study's streams); commits. Fails if the
    name is taken."""
    check_name(session, name)
    if len(spec_name) > STUDY_NAME_MAX:  # (the file's name, when the study is stored under another)
        raise QueueError(f"spec name {spec_name[:20]!r}...: {len(spec_name)} characters, at most {STUDY_NAME_MAX} "
                         "allowed: rename the file")
    if spec.kind == "tuning":
        session.commit()  # Optuna's storage writes on its own connection: no transaction of ours may be open
        tuning.check_free(session, name, spec)
    plans, runs = expand(spec)
    study = Study(name=name, spec_name=spec_name, spec_text=spec_text, spec=spec.model_dump(mode="json"),
                  overrides=overrides)
    session.add(study)
    session.flush()
    ens_rows = [ensemble_row(study.id, plan.env, plan.group, [m.model_dump(mode="json") for m in plan.members])
                for plan in plans]
    session.add_all(ens_rows)
    session.flush()
    session.add_all(run_row(study.id, ens_rows[r.ensemble].id, r.env, r.group, r.aggregation, r.mode, r.seed,
                            r.replicate, r.config) for r in runs)
    session.commit()
    if spec.kind == "tuning":
        tuning.start(session, study, spec)
    return study


def load_spec(spec: str, steps: int | None = None, runs: int | None = None,
              allow_env_modules: bool = False) -> tuple[Path, str, StudySpec]:
    """A spec by name (``studies/NAME.toml``) or path: its file, its text, and the parsed spec with the
    overrides applied and every task checked; SpecError (one line) if anything is wrong. Its env modules
    outside wqe are imported only with ``allow_env_modules`` (after everything else is checked)."""
    path = find_spec(spec)
    text = path.read_text()
    parsed = apply_overrides(parse_spec(text, str(path), allow_env_modules), steps=steps, runs=runs,
                             allow_env_modules=allow_env_modules)
    check_envs(parsed, str(path))
    return path, text, parsed
