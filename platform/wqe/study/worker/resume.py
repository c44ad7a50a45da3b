"""Resume planning: which claimed runs go on from a checkpoint, from which step, and with which stored points."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Callable

from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.orm import Session

from wqe.envs import check_allowed, named_modules
from wqe.rl.checkpoint import RunCheckpoint
from wqe.rl.config import ConfigError, MemberConfig, TrainConfig, describe_validation_error
from wqe.store.models import Member, Run, Study
from wqe.study import queue
from wqe.study.txn import transaction
from wqe.study.worker.settings import CheckpointSettings, checkpoint_scope

log = logging.getLogger(__name__)


@dataclass
class Part:
    """Claimed runs that train as one pack: each with its config, members, checkpoint file and saved state."""

    claims: list[queue.Claim] = field(default_factory=list)
    cfgs: list[TrainConfig] = field(default_factory=list)
    members: list[list[MemberConfig]] = field(default_factory=list)
    files: list[RunCheckpoint | None] = field(default_factory=list)
    states: list[dict[str, Any] | None] = field(default_factory=list)
    kept: list[tuple[int, int, int]] = field(default_factory=list)  # (episodes, tests, step) its checkpoint covers

    def add(self, claim: queue.Claim, cfg: TrainConfig, members: list[MemberConfig], file: RunCheckpoint | None,
            state: dict[str, Any] | None, kept: tuple[int, int, int]) -> None:
        """Add one run to the part."""
        for name, value in zip(("claims", "cfgs", "members", "files", "states", "kept"),
                               (claim, cfg, members, file, state, kept)):
            getattr(self, name).append(value)


def usable(f: RunCheckpoint | None, cfg: TrainConfig, members: list[MemberConfig]) -> dict[str, Any] | None:
    """The checkpoint's state if it is whole and this run's, else None (logged as a clean restart)."""
    from wqe.rl.state import STATE_FORMAT, STATE_KEYS, run_identity

    if f is None:
        return None
    state = f.load(run_identity(cfg, members))
    if state is not None and (state.get("format") != STATE_FORMAT or not STATE_KEYS <= state.keys()):
        log.warning("%s: checkpoint %s is of another format; restarting it from step 0", f.label, f.path)
        return None
    return state


def load_pack(session_factory: Callable[[], Session], claims: list[queue.Claim]
              ) -> tuple[list[TrainConfig], list[list[MemberConfig]], list[tuple[str, bytes | None]]]:
    """The claimed runs' configs and members (each ensemble's members load once; a pack may hold several), and
    each run's checkpoint scope (its study, as created: a recreated database never meets old checkpoints) and
    its study's checkpoint key."""
    cfgs, members, scopes, by_ensemble = [], [], [], {}
    with session_factory() as s:
        for c in claims:
            run = s.get(Run, c.run_id)
            study = s.get(Study, run.study_id)
            scopes.append((checkpoint_scope(study.name, study.created_at), study.checkpoint_key))
            if run.ensemble_id not in by_ensemble:
                by_ensemble[run.ensemble_id] = [MemberConfig(**m.config) for m in s.scalars(
                    select(Member).where(Member.ensemble_id == run.ensemble_id).order_by(Member.position))]
            members.append(by_ensemble[run.ensemble_id])
            # The database names the task's modules: refused unless this worker allows them, before any import.
            check_allowed(named_modules([run.config.get("env", "")], run.config.get("env_modules", ())))
            try:
                cfgs.append(TrainConfig(**run.config))
            except ValidationError as err:  # e.g. a task this worker cannot import
                raise ConfigError(describe_validation_error(err, "run config")) from None
    return cfgs, members, scopes


def _covered(state: dict[str, Any] | None) -> tuple[int, int, int]:
    # (training episodes, test points, step) a checkpoint holds; nothing without one.
    if state is None:
        return (0, 0, 0)
    return (len(state["curves"]["episodes"]), len(state["curves"]["tests"]), int(state["step"]))


def prepare(session_factory: Callable[[], Session], claims: list[queue.Claim], worker: str,
            checkpoints: CheckpointSettings) -> list[Part]:
    """Load the claimed runs and their checkpoints, set each run's stored points to what its checkpoint covers
    (:func:`queue.resume_at`), and group them by the step they resume from (0: a clean start), latest first,
    and by the precision their checkpoints were computed in (``auto`` may have resolved differently on the
    machines that saved them: each keeps its own).

    A missing, corrupt or foreign checkpoint, or one ahead of what the database holds (another database's
    folder, a host that saved later than the points it stored), means a clean start, logged. A run that is
    no longer ours is left out."""
    from wqe.rl.state import saved_precision

    cfgs, members, scopes = load_pack(session_factory, claims)
    parts: dict[tuple[int, str | None], Part] = {}
    for c, cfg, ms, (scope, key) in zip(claims, cfgs, members, scopes):
        f = checkpoints.file(c.run_id, scope, key)
        state = usable(f, cfg, ms)
        kept = _covered(state)
        # Points an earlier attempt stored past the checkpoint (or all, without one) go; the rest stay.
        ours = transaction(session_factory, queue.resume_at, c, worker, *kept, what=f"resuming run {c.run_id}")
        if ours is False:
            log.warning("run %d: lease lost before it started; leaving it to its new owner", c.run_id)
            continue
        if ours is None:
            log.warning("run %d: its checkpoint at step %d is ahead of the points the database holds; restarting "
                        "it from step 0", c.run_id, kept[2])
            state = None
        elif state is not None:
            log.info("run %d resumes from its checkpoint at step %d (%.0f s of training kept)", c.run_id,
                     kept[2], state.get("wall_seconds", 0.0))
        key = (_covered(state)[2], None if state is None else saved_precision(state, cfg))
        parts.setdefault(key, Part()).add(c, cfg, ms, f, state, _covered(state))
    return [parts[k] for k in sorted(parts, key=lambda k: (k[0], k[1] or ""), reverse=True)]
