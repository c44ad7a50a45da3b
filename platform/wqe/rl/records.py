"""What a run reports: its episode and test records, its result, and the callback contract that receives them.

The trainer calls a run's :class:`Callback` after every training episode (``on_episode``) and every greedy
test episode (``on_test``), asks it before each checkpoint (``on_checkpoint``) and reads ``stop_run`` after
each test point. Subclass it and override what you need (SB3's ``BaseCallback`` is the model); an object
that only has the methods still works (:func:`as_callback` adapts it).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["TestRecord", "EpisodeRecord", "RunResult", "Callback", "as_callback"]


@dataclass
class TestRecord:
    """One greedy test episode: its return, W, how often each actor was chosen, mean |TD| per critic."""

    __test__ = False  # not a pytest class

    step: int
    episode: int
    ret: float
    weights: list[float]
    choices: list[int]
    mean_abs_td: list[float]


@dataclass
class EpisodeRecord:
    """One training episode's return, with the training step count at its end and who acted."""

    episode: int
    step: int
    ret: float


@dataclass
class RunResult:
    """Everything a run produced: curves, W trace, action counts, the final performance."""

    config: dict[str, Any]
    members: list[dict[str, Any]]
    episodes: list[EpisodeRecord] = field(default_factory=list)
    tests: list[TestRecord] = field(default_factory=list)
    performance: float = float("nan")
    wall_seconds: float = 0.0
    #: The run's share of its packs' process time: each pack's wall time divided by its runs, summed over the
    #: packs it trained in (a resumed run's earlier packs included).
    compute_seconds: float = 0.0
    steps: int = 0
    error: str | None = None  # why the run stopped early (its task raised), None if it trained to the end
    pruned_at: int | None = None  # the step its callback stopped it at (a tuner's pruner), None if it did not
    #: The precision its matrix products used: its config's, or what ``"auto"`` resolved to on the machine it
    #: started on (``wqe.rl.precision``); a resumed run keeps the one it started in.
    precision: str = "fp32"

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (non-finite numbers become None)."""
        return _json_safe(asdict(self))


def _json_safe(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


class Callback:
    """Receives one run's progress as it trains (the CLI's progress bar, a study's store writer, a pruner).

    Every hook has a default that does nothing, so a callback overrides only what it needs."""

    #: True after ``on_test`` stops the run there (a tuner's pruner); its pack-mates go on. A subclass may make
    #: it a property.
    stop_run: bool = False

    def on_episode(self, rec: EpisodeRecord) -> None:
        """A training episode ended."""

    def on_test(self, point: TestRecord) -> None:
        """A greedy test episode ended."""

    def on_checkpoint(self) -> bool:
        """Called just before the run's checkpoint is written: make everything reported so far durable (a study
        writes it to the store) and answer whether the checkpoint may be written (False: the run is no longer
        ours to save)."""
        return True


class _Adapted(Callback):
    """A callback that does not subclass :class:`Callback`: its own methods, the defaults for what it lacks."""

    def __init__(self, target: Any) -> None:
        self.target = target

    @property
    def stop_run(self) -> bool:  # type: ignore[override]
        """The target's ``stop_run``, False if it has none."""
        return bool(getattr(self.target, "stop_run", False))

    def on_episode(self, rec: EpisodeRecord) -> None:
        """The target's ``on_episode``."""
        self.target.on_episode(rec)

    def on_test(self, point: TestRecord) -> None:
        """The target's ``on_test``."""
        self.target.on_test(point)

    def on_checkpoint(self) -> bool:
        """The target's ``on_checkpoint``, True if it has none."""
        hook = getattr(self.target, "on_checkpoint", None)
        return True if hook is None else bool(hook())


def as_callback(cb: Any) -> Callback:
    """``cb`` as a :class:`Callback`: itself if it is one, a no-op for None, else an adapter of its methods
    (callbacks written before the base class, which only had ``on_episode`` and ``on_test``)."""
    if cb is None:
        return Callback()
    return cb if isinstance(cb, Callback) else _Adapted(cb)
