"""R copies of one task, one per run of a lockstep pack, behind gymnasium's vector API.

- Gymnasium tasks (MuJoCo, a user's own) step as :class:`gymnasium.vector.SyncVectorEnv` (or
  :class:`~gymnasium.vector.AsyncVectorEnv`, one subprocess per copy, for slow tasks) in gymnasium's
  ``SAME_STEP`` autoreset mode: a copy whose episode ends is reset within the same ``step`` call and its last
  observation comes back in ``info["final_obs"]``. Every ``step`` is a real transition for every run, so runs
  whose episodes end at different steps stay in step.
- The GRL swing-ups step as one array operation over R (:class:`GRLVectorEnv`), behind the same interface.

Each copy has its own random stream: ``reset(seed=[s_0, ..., s_R-1])`` seeds copy r with s_r, as a gymnasium
env is seeded, and autoresets keep each copy's stream. A run's transitions therefore do not depend on which
runs share its pack.

Every copy of a gymnasium task is wrapped in :class:`Contained`: float32 flat observations, and an exception
or a non-finite number from the task ends that run (``info["wqe_error"]``), not the pack.
"""

from __future__ import annotations

import pickle
from functools import partial
from typing import Any, Literal, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv, VectorEnv
from gymnasium.vector.utils import batch_space

from wqe.envs import first_line, make_env
from wqe.envs.grl import GRLSwingupEnv

VectorKind = Literal["sync", "async"]


class CheckpointUnsupported(RuntimeError):
    """This task's state cannot be saved (something in it does not pickle); the message is one line."""


def _is(value: Any, module: str, *names: str) -> bool:
    # By name, so that a task that is not MuJoCo never imports mujoco.
    return type(value).__module__.startswith(module) and type(value).__name__ in names


def env_state(env: gym.Env) -> bytes:
    """Everything a task and its wrappers hold, as bytes: each layer's attributes (MuJoCo's ``MjData``
    whole, so that even the kinematics a task reads from the last substep come back; the constant model and
    renderer left out). Restored by :func:`load_env_state` into a copy built the same way, the copy goes on
    exactly as the original would (gymnasium's MuJoCo tasks pickle by constructor arguments only, so
    pickling the env itself would lose the episode)."""
    layers = []
    layer: Any = env
    while True:
        layers.append({k: v for k, v in vars(layer).items()
                       if k != "env" and not _is(v, "mujoco", "MjModel")
                       and not _is(v, "gymnasium.envs.mujoco", "MujocoRenderer", "BaseRender")})
        if not isinstance(layer, gym.Wrapper):
            break
        layer = layer.env
    try:
        return pickle.dumps(layers, protocol=pickle.HIGHEST_PROTOCOL)
    except Exception as err:  # noqa: BLE001 - any object a task holds may refuse
        raise CheckpointUnsupported(f"the task's state does not pickle ({type(err).__name__}: "
                                    f"{first_line(err)})") from None


def load_env_state(env: gym.Env, blob: bytes) -> None:
    """Put a state saved by :func:`env_state` back into ``env`` (built as the saved one was)."""
    layers = pickle.loads(blob)
    layer: Any = env
    for saved in layers:
        for k, v in saved.items():
            current = vars(layer).get(k)
            if _is(v, "mujoco", "MjData") and current is not None:
                import mujoco

                mujoco.mj_copyData(current, layer.model, v)  # in place: the task's views of data stay valid
            else:
                vars(layer)[k] = v
        if not isinstance(layer, gym.Wrapper):
            break
        layer = layer.env


class Contained(gym.Wrapper):
    """One copy of a task as a run sees it: float32 flat observations, errors contained.

    An exception in ``reset``/``step``, or a NaN/inf observation or reward, sets :attr:`error` (one line) and
    from then on the copy answers every call with a zero observation, reward 0, ``terminated`` and
    ``info["wqe_error"]``: the trainer records that run failed and the pack's other runs go on. The task's own
    info dicts are dropped (the trainer does not read them, and merging them costs time every step).
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        box = env.observation_space
        self.observation_space = spaces.Box(np.asarray(box.low, np.float32).reshape(-1),
                                            np.asarray(box.high, np.float32).reshape(-1), dtype=np.float32)
        self.error: str | None = None
        self.steps = 0
        self._zero = np.zeros(self.observation_space.shape, dtype=np.float32)

    def _fail(self, where: str, err: BaseException | str) -> None:
        what = err if isinstance(err, str) else f"{type(err).__name__}: {first_line(err)}"
        self.error = f"the task failed in {where} after {self.steps} steps: {what}"

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Reset the task; a failed copy stays failed."""
        if self.error is None:
            try:
                obs, _ = self.env.reset(seed=seed, options=options)
                obs = np.asarray(obs, dtype=np.float32).reshape(-1)
                if np.isfinite(obs).all():
                    return obs, {}
                self._fail("reset", "a non-finite observation")
            except Exception as err:  # noqa: BLE001 - a task's error ends its run, never the pack
                self._fail("reset", err)
        return self._zero.copy(), {"wqe_error": self.error}

    @property
    def wqe_state(self) -> bytes | str:
        """This copy's whole state (:func:`env_state`), or why it cannot be saved (a message: raising here
        would end an async sub-env's process); set it to restore. Gymnasium's vector envs reach sub-envs by
        attribute, also across processes."""
        try:
            return env_state(self)
        except CheckpointUnsupported as err:
            return str(err)

    @wqe_state.setter
    def wqe_state(self, blob: bytes) -> None:
        load_env_state(self, blob)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Step the task; a failed copy answers with a terminal zero transition and its error."""
        if self.error is None:
            try:
                obs, reward, terminated, truncated, _ = self.env.step(action)
                self.steps += 1
                obs = np.asarray(obs, dtype=np.float32).reshape(-1)
                reward = float(reward)
                if np.isfinite(obs).all() and np.isfinite(reward):
                    return obs, reward, bool(terminated), bool(truncated), {}
                self._fail("step", "a non-finite observation or reward")
            except Exception as err:  # noqa: BLE001 - a task's error ends its run, never the pack
                self._fail("step", err)
        return self._zero.copy(), 0.0, True, False, {"wqe_error": self.error}


def make_contained(name: str, modules: Sequence[str] = (), **options: Any) -> Contained:
    """One copy of a task, wrapped in :class:`Contained` (construction errors still raise EnvError)."""
    return Contained(make_env(name, modules, **options))


class GRLVectorEnv(VectorEnv):
    """R copies of a GRL swing-up stepped as one array operation, with the vector API of SAME_STEP autoreset.

    Its episodes have a fixed length and never terminate, so every copy resets at the same step.
    """

    def __init__(self, single: GRLSwingupEnv, runs: int) -> None:
        self.num_envs = runs
        self.single_observation_space = single.observation_space
        self.single_action_space = single.action_space
        self.observation_space = batch_space(single.observation_space, runs)
        self.action_space = batch_space(single.action_space, runs)
        self.metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}
        self.batch = single.make_batch(runs)
        self.episode_steps = self.batch.p.episode_steps
        self._rngs = [seeding.np_random(None)[0] for _ in range(runs)]
        self._t = 0

    def reset(self, *, seed: int | Sequence[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start every copy's episode; seeds as gymnasium's vector envs take them (None keeps a stream)."""
        if isinstance(seed, int):
            seed = [seed + r for r in range(self.num_envs)]
        for r, s in enumerate(seed if seed is not None else [None] * self.num_envs):
            if s is not None:
                self._rngs[r] = seeding.np_random(s)[0]
        self._t = 0
        return self.batch.reset(self._rngs).astype(np.float32), {}

    def row_states(self) -> list[bytes]:
        """Each copy's state: its physical state, its random stream and the episode's step."""
        return [pickle.dumps({"state": self.batch.state[r].copy(), "rng": self._rngs[r].bit_generator.state,
                              "t": self._t}) for r in range(self.num_envs)]

    def load_row_states(self, states: Sequence[bytes]) -> None:
        """Put saved copies' states back (all rows: copies share the episode's step)."""
        loaded = [pickle.loads(b) for b in states]
        if len({d["t"] for d in loaded}) > 1:
            raise ValueError("runs resumed into one pack must be at the same step of their episodes")
        for r, d in enumerate(loaded):
            self.batch.state[r] = d["state"]
            self._rngs[r].bit_generator.state = d["rng"]
        self._t = loaded[0]["t"]

    def keep(self, rows: Sequence[int]) -> None:
        """Keep only the copies ``rows`` (in this order), in place: the others stop being stepped."""
        rows = list(rows)
        self.batch.state, self.batch.n = self.batch.state[rows], len(rows)
        self._rngs = [self._rngs[r] for r in rows]
        self.num_envs = len(rows)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Apply ``[R, act]`` actions; at the time limit every copy resets and ``final_obs`` holds the last."""
        obs, reward = self.batch.step(np.asarray(actions, dtype=np.float64))
        self._t += 1
        obs = obs.astype(np.float32)
        never = np.zeros(self.num_envs, dtype=bool)
        if self._t < self.episode_steps:
            return obs, np.asarray(reward, dtype=np.float64), never, never, {}
        final = np.empty(self.num_envs, dtype=object)
        final[:] = list(obs)
        info = {"final_obs": final, "_final_obs": np.ones(self.num_envs, dtype=bool)}
        obs, _ = self.reset()
        return obs, np.asarray(reward, dtype=np.float64), never, ~never, info


class CopiesSubset(VectorEnv):
    """Some copies of a vector env that cannot drop copies (:class:`~gymnasium.vector.AsyncVectorEnv`, whose
    copies live in their own processes): the kept copies step as before; the others go on stepping, in their
    processes, with the centre of the action box, and their results are discarded. Closing it closes the
    whole env."""

    def __init__(self, env: VectorEnv, rows: Sequence[int]) -> None:
        if isinstance(env, CopiesSubset):  # a subset of a subset: rows of the one underlying env
            env, rows = env.env, [env.rows[r] for r in rows]
        self.env, self.rows = env, list(rows)
        self.num_envs = len(self.rows)
        self.metadata = env.metadata
        self.single_observation_space, self.single_action_space = env.single_observation_space, env.single_action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        box = self.single_action_space
        self._idle = np.tile((np.asarray(box.low) + np.asarray(box.high)) / 2, (env.num_envs, 1)).astype(box.dtype)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Step every copy (the dropped ones idle) and return the kept copies' results."""
        full = self._idle.copy()
        full[self.rows] = actions
        obs, reward, terminated, truncated, info = self.env.step(full)
        rows = self.rows
        return obs[rows], reward[rows], terminated[rows], truncated[rows], _info_rows(info, rows)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """The attribute of each kept copy."""
        values = self.env.get_attr(name)
        return tuple(values[r] for r in self.rows)

    def close_extras(self, **kwargs: Any) -> None:
        """Close the underlying env, every copy of it."""
        self.env.close(**kwargs)


def _info_rows(info: dict[str, Any], rows: list[int]) -> dict[str, Any]:
    # A vector info dict (arrays with one entry per copy, and their "_key" masks) for the copies ``rows``.
    return {k: _info_rows(v, rows) if isinstance(v, dict) else v[rows] for k, v in info.items()}


def _same(env: gym.Env) -> gym.Env:
    return env


def keep_copies(env: VectorEnv, rows: Sequence[int]) -> VectorEnv:
    """``env`` with only the copies ``rows`` (in this order) stepped, each going on exactly as before: the GRL
    batch in place, a :class:`~gymnasium.vector.SyncVectorEnv` as a new one over the kept copies (the dropped
    ones stay with the old env, which the caller closes as before), any other as a :class:`CopiesSubset`."""
    if isinstance(env, GRLVectorEnv):
        env.keep(rows)
        return env
    if isinstance(env, SyncVectorEnv):
        # In SAME_STEP autoreset a SyncVectorEnv carries nothing between steps but its copies.
        return SyncVectorEnv([partial(_same, env.envs[r]) for r in rows], autoreset_mode=env.autoreset_mode)
    return CopiesSubset(env, rows)


def make_vector(name: str, runs: int, modules: Sequence[str] = (), kind: VectorKind = "sync",
                **options: Any) -> VectorEnv:
    """R copies of a task for a lockstep pack (see the module docstring); ``options`` go to each copy."""
    if kind not in ("sync", "async"):
        raise ValueError(f"unknown vector env kind {kind!r}: choose sync or async")
    probe = make_env(name, modules, **options)
    try:
        if isinstance(probe.unwrapped, GRLSwingupEnv):
            return GRLVectorEnv(probe.unwrapped, runs)
    finally:
        probe.close()
    fns = [partial(make_contained, name, tuple(modules), **options) for _ in range(runs)]
    if kind == "async":
        return AsyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
    return SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)


def vector_states(env: VectorEnv) -> list[bytes]:
    """Every copy's whole state, one per run (raises :class:`CheckpointUnsupported` for a task that cannot be
    saved)."""
    if isinstance(env, GRLVectorEnv):
        return env.row_states()
    states = list(env.get_attr("wqe_state"))
    for st in states:
        if isinstance(st, str):
            raise CheckpointUnsupported(st)
    return states


def load_vector_states(env: VectorEnv, states: Sequence[bytes]) -> None:
    """Put every copy's saved state back (one per run, in the pack's order)."""
    if isinstance(env, GRLVectorEnv):
        env.load_row_states(states)
    else:
        env.set_attr("wqe_state", list(states))


def final_observations(next_obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
    """The observations each copy actually reached this step: ``next_obs``, with the last observation of an
    episode that ended (and was autoreset) put back in its row. This is what the replay buffer stores."""
    if "_final_obs" not in info:
        return next_obs
    out = np.array(next_obs, copy=True)
    for r in np.flatnonzero(info["_final_obs"]):
        out[r] = info["final_obs"][r]
    return out


def errors(info: dict[str, Any], runs: int) -> list[str | None]:
    """Each copy's contained error from this step's info (None where it is healthy)."""
    if "_wqe_error" not in info:
        return [None] * runs
    return [str(info["wqe_error"][r]) if info["_wqe_error"][r] else None for r in range(runs)]
