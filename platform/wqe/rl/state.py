"""The checkpoint state of one run: its format, its identity, and capturing and restoring it.

A run state is a plain dict (``wqe.rl.checkpoint`` writes it to a file) taken at a step boundary: resuming
from it is the next loop iteration of that run, bit for bit. It holds the run's place in training, its curves
so far, its ensemble (networks, targets, Adam moments, W, noise streams), its replay rows, every random stream
of the loop (:class:`RunStreams`) and its env copies' states. A run's state is separable from its
pack-mates', so it resumes in whatever pack it lands in next.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np
import torch

from wqe.rl.config import MemberConfig, TrainConfig
from wqe.rl.records import EpisodeRecord, RunResult, TestRecord
from wqe.rl.replay import OUNoise, ReplayBuffer

__all__ = ["STATE_FORMAT", "STATE_KEYS", "run_identity", "RunStreams", "capture", "check", "restore",
           "saved_precision", "resumed_precision"]

#: The layout of a checkpoint's run state; a file of another format restarts its run clean.
STATE_FORMAT = 1
#: What a run state holds at its top level (a file without one of them restarts its run clean).
STATE_KEYS = frozenset({"format", "identity", "step", "episodes", "ret", "obs", "wall_seconds", "curves", "ensemble",
                        "replay", "streams", "env", "test_env"})


def run_identity(config: TrainConfig, members: Sequence[MemberConfig]) -> str:
    """A digest of everything that defines a run (its config with the seed, every member): a checkpoint
    resumes only the run it was written by."""
    text = json.dumps([config.model_dump(mode="json"), [m.model_dump(mode="json") for m in members]],
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass
class RunStreams:
    """One run's random streams in the training loop (the ensemble's own travel with its state)."""

    replay: torch.Generator  # minibatch draws
    policy: np.random.Generator  # the uniformly random policy of the observation phase
    noise: OUNoise  # exploration noise, with its own stream
    epsilon: np.random.Generator  # online mode's member epsilon

    def state(self) -> dict[str, Any]:
        """Every stream's state, for a checkpoint."""
        return {"replay": self.replay.get_state(), "policy": self.policy.bit_generator.state,
                "noise": self.noise.state(), "epsilon": self.epsilon.bit_generator.state}

    def load(self, state: dict[str, Any]) -> None:
        """Put saved stream states back."""
        self.replay.set_state(state["replay"])
        self.policy.bit_generator.state = state["policy"]
        self.noise.load_state(state["noise"])
        self.epsilon.bit_generator.state = state["epsilon"]


def capture(*, identity: str, step: int, episodes: int, ret: float, obs: np.ndarray, wall_seconds: float,
            compute_seconds: float, result: RunResult, ensemble: dict[str, Any], replay: dict[str, Any],
            streams: RunStreams, env: bytes, test_env: bytes) -> dict[str, Any]:
    """One run's whole state at a step boundary: ``ensemble`` and ``replay`` are its rows' states in the pack,
    ``env`` and ``test_env`` its env copies' states; ``result.precision`` the precision it computes in (what
    ``"auto"`` resolved to: a resume keeps it)."""
    return {"format": STATE_FORMAT, "identity": identity, "step": step, "episodes": episodes, "ret": ret,
            "obs": np.array(obs, copy=True), "wall_seconds": wall_seconds, "compute_seconds": compute_seconds,
            "precision": result.precision,
            "curves": {"episodes": [asdict(e) for e in result.episodes], "tests": [asdict(t) for t in result.tests]},
            "ensemble": ensemble, "replay": replay, "streams": streams.state(), "env": env, "test_env": test_env}


def check(states: Sequence[dict[str, Any]], identities: Sequence[str]) -> int:
    """Raise unless every state is of this format and of its run, all from one step; return that step."""
    for i, st in enumerate(states):
        if st.get("format") != STATE_FORMAT or st.get("identity") != identities[i]:
            raise ValueError(f"run {i}: the checkpoint is of another format or another run configuration")
    if len({st["step"] for st in states}) > 1:
        raise ValueError("runs resumed into one pack must come from the same step")
    return int(states[0]["step"])


def saved_precision(state: dict[str, Any], config: TrainConfig) -> str:
    """The precision a run state was computed in (a file written before it was kept: its config's, which could
    not be ``auto`` then)."""
    return str(state.get("precision", config.precision))


def resumed_precision(states: Sequence[dict[str, Any] | None] | None, config: TrainConfig) -> str | None:
    """The one precision the saved states of a pack's runs were computed in; None without states. Runs saved
    in different precisions (``auto`` resolved differently on two machines) cannot resume in one pack."""
    found = {saved_precision(st, config) for st in states or () if st is not None}
    if len(found) > 1:
        raise ValueError(f"runs resumed into one pack must have been computed in one precision, got {sorted(found)}")
    return found.pop() if found else None


def restore(state: dict[str, Any], row: int, buffer: ReplayBuffer, streams: RunStreams,
            result: RunResult) -> tuple[int, float, np.ndarray, float, float]:
    """Put a run's replay rows (``row`` of ``buffer``), streams and curves back; returns its episodes, episode
    return so far, observation, wall seconds and compute seconds. Its ensemble and env copies are the
    caller's to load (the pack and the vector env load every run at once)."""
    buffer.load_run_state(row, state["replay"])
    streams.load(state["streams"])
    result.episodes = [EpisodeRecord(**e) for e in state["curves"]["episodes"]]
    result.tests = [TestRecord(**t) for t in state["curves"]["tests"]]
    compute = state.get("compute_seconds", state["wall_seconds"])  # files written before it was kept
    return state["episodes"], state["ret"], state["obs"], state["wall_seconds"], compute
