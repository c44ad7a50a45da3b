"""``precision = "auto"``: bf16 only where it pays, decided once per machine and pack shape.

Where bf16 is emulated (:func:`wqe.rl.hardware.native_bf16` is False) "auto" is fp32 at once, nothing timed.
Where it is native, a short pilot times a few pack steps (acting and every update due) of the pack's own
shape in fp32 and in bf16, side by side, and "auto" is bf16 only if bf16 is faster by :data:`BF16_MARGIN`.
The decision is remembered in this process and in a small JSON file (:func:`cache_path`), keyed by the
machine (:func:`wqe.rl.hardware.machine_description`), torch's intra-op thread count and the shape, so a
machine pilots each shape once per thread count (bf16's gain over fp32 changes with how many threads share a
matmul, so a decision timed on one thread does not carry to eight).

"auto" makes results machine-dependent: fp32 and bf16 runs of one seed differ (to bf16 rounding, then by
chaos), and which one a run gets depends on the machine it starts on. So fp32 stays the default. A run
resolves "auto" when its pack starts and records the answer (``RunResult.precision`` and its checkpoints): a
resumed run goes on in the precision it started in, whatever the machine it resumes on would choose.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import torch

from wqe.rl.config import MemberConfig
from wqe.rl.ensemble import EnsemblePack
from wqe.rl.hardware import machine_description, native_bf16
from wqe.rl.layout import shape_key
from wqe.rl.replay import ReplayBuffer

__all__ = ["BF16_MARGIN", "PILOT_SECONDS", "cache_path", "decision_key", "decisions", "pack_shape", "pilot_seconds",
           "resolve_precision"]

#: bf16 is chosen only if its pilot step is this many times faster than fp32's (timing noise must not flip it).
BF16_MARGIN = 1.1
#: Seconds the pilot times each precision for, at most about (after one warm-up step each).
PILOT_SECONDS = 0.5
#: Timed pilot steps per precision: at least, and at most.
PILOT_STEPS = (2, 10)
#: This process's decisions, by machine and shape (the cache file's entries, once read or measured).
decisions: dict[str, str] = {}
log = logging.getLogger(__name__)


def cache_path() -> Path:
    """The file of this machine's "auto" decisions: ``$WQE_CACHE_DIR/precision.json``, else under
    ``$XDG_CACHE_HOME/wqe`` or ``~/.cache/wqe``."""
    folder = os.environ.get("WQE_CACHE_DIR")
    if not folder:
        folder = str(Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "wqe")
    return Path(folder) / "precision.json"


def pack_shape(members: Sequence[Sequence[MemberConfig]], obs_dim: int, act_dim: int, layout: str,
               device: torch.device) -> str:
    """What the pilot's decision depends on besides the machine: the device, the runs, the task's dimensions,
    the layout and how many members of each stacked shape the pack holds."""
    shapes = sorted(Counter(tuple(shape_key(m)) for ms in members for m in ms).items())
    return f"{device.type} R={len(members)} obs={obs_dim} act={act_dim} layout={layout} members={shapes}"


def _read_cache(path: Path) -> dict[str, dict]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _write_cache(path: Path, key: str, entry: dict) -> None:
    # Read, merge and replace atomically: workers of one machine may pilot at once; the last one wins.
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        data = _read_cache(path)
        data[key] = entry
        # a unique temporary file: threads of one process, or hosts sharing a home folder, never share one
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f"{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as fh:
                fh.write(json.dumps(data, indent=1, sort_keys=True))
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError as err:  # a read-only home costs a repeated pilot, not the run
        log.info("precision auto: decision not cached in %s: %s", path, err)


def decision_key(device: torch.device | str, shape: str) -> str:
    """The cache key of an "auto" decision: the machine, torch's intra-op thread count now, and the shape."""
    return f"{machine_description(torch.device(device))} | {torch.get_num_threads()} threads | {shape}"


def resolve_precision(asked: str, device: torch.device | str, shape: str,
                      measure: Callable[[], Mapping[str, float]]) -> str:
    """The precision a pack computes in: ``fp32`` and ``bf16`` as asked; ``auto`` fp32 where bf16 is not
    native on ``device`` (nothing timed), else this machine's decision for ``shape``: remembered in this
    process, else read from :func:`cache_path`, else ``measure()`` (seconds per step of each precision) and
    cached."""
    if asked != "auto":
        return asked
    dev = torch.device(device)
    if not native_bf16(dev):
        return "fp32"
    key = decision_key(dev, shape)
    if key in decisions:
        return decisions[key]
    path = cache_path()
    entry = _read_cache(path).get(key)
    if isinstance(entry, dict) and entry.get("precision") in ("fp32", "bf16"):
        decisions[key] = entry["precision"]
        return decisions[key]
    seconds = measure()
    choice = "bf16" if seconds["bf16"] * BF16_MARGIN < seconds["fp32"] else "fp32"
    log.info("precision auto: %s (pilot: %.2f ms per step in fp32, %.2f ms in bf16; %s)", choice,
             1e3 * seconds["fp32"], 1e3 * seconds["bf16"], shape)
    decisions[key] = choice
    _write_cache(path, key, {"precision": choice, "fp32_s": seconds["fp32"], "bf16_s": seconds["bf16"],
                             "measured": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    return choice


def pilot_seconds(members: Sequence[Sequence[MemberConfig]], obs_dim: int, act_dim: int, low: np.ndarray,
                  high: np.ndarray, device: torch.device, layout: str = "group",
                  budget_s: float = PILOT_SECONDS) -> dict[str, float]:
    """Seconds per pack step (every run acts once, then every update due) in fp32 and in bf16, for a pack of
    these members on random replay data: the fastest of a few steps each, the two precisions alternating so
    that a change in the machine's load hits both. Draws only from its own seeded streams."""
    runs = len(members)
    rng = np.random.default_rng(0)
    rows = max(max(m.minibatch for m in ms) for ms in members)
    buffer = ReplayBuffer(rows, obs_dim, act_dim, device=device, runs=runs)
    for _ in range(rows):
        buffer.add(rng.normal(size=(runs, obs_dim)), rng.uniform(low, high, (runs, act_dim)), rng.normal(size=runs),
                   rng.normal(size=(runs, obs_dim)), np.zeros(runs, dtype=bool))
    obs = rng.normal(size=(runs, obs_dim)).astype(np.float32)
    steps, best = {}, {}
    for p in ("fp32", "bf16"):
        pack = EnsemblePack(members, obs_dim, act_dim, high, ["softmax_tderror"] * runs, [1e-4] * runs,
                            ["scaled"] * runs, list(range(runs)), device, layout, action_low=low, precision=p)
        gens = [torch.Generator().manual_seed(r) for r in range(runs)]
        steps[p] = lambda pack=pack, gens=gens: (pack.act(obs), pack.train_step(buffer, gens))
        steps[p]()  # warm-up: first-call allocations and kernel choices
        best[p] = float("inf")
    start, n = time.perf_counter(), 0
    while n < PILOT_STEPS[1] and (n < PILOT_STEPS[0] or time.perf_counter() - start < 2 * budget_s):
        for p, step in steps.items():
            t0 = time.perf_counter()
            step()
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            best[p] = min(best[p], time.perf_counter() - t0)
        n += 1
    return best
