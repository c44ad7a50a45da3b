"""The one place that builds the queue's rows: an ensemble with its members, and a run of it.

Study creation and the tuner streams both queue runs; building the rows here keeps what a run stores (its
``steps_total`` from its config, its group from its ensemble) the same wherever it was queued.
"""

from __future__ import annotations

from typing import Any, Sequence

from wqe.store.models import Ensemble, Member, Run


def ensemble_row(study_id: int, env: str, group: str, members: Sequence[dict[str, Any]]) -> Ensemble:
    """An ensemble of ``members`` (their configs as JSON-ready dicts, in position order)."""
    return Ensemble(study_id=study_id, env=env, group_name=group,
                    members=[Member(position=i, config=m) for i, m in enumerate(members)])


def run_row(study_id: int, ensemble_id: int, env: str, group: str, aggregation: str, mode: str, seed: int,
            replicate: int, config: dict[str, Any]) -> Run:
    """A pending run of ensemble ``ensemble_id`` with its run config (``config["steps"]`` is its length)."""
    return Run(study_id=study_id, ensemble_id=ensemble_id, env=env, group_name=group, aggregation=aggregation,
               mode=mode, seed=seed, replicate=replicate, config=config, steps_total=config["steps"])
