"""Tasks: any registered gymnasium task with a Box action space, and the paper's four as named aliases.

The paper's tasks are two GRL swing-ups (ours, batched) and two gymnasium MuJoCo tasks. Cart-pole comes
twice: ``cartpole`` is GRL's dynamics as the paper ran them, ``cartpole-corrected`` the textbook physics
(docs/method.md, Environments).

The paper used Swimmer-v2 and HalfCheetah-v2 (mujoco-py, MuJoCo 1.5/2.0), which no longer install; we use
gymnasium's ``-v5`` versions on ``mujoco==4.0.1``. v5 has the same observation and action spaces and reward
terms, but newer MuJoCo physics, so absolute returns are not comparable with the paper's.

Any other task: a gymnasium id (``Hopper-v5``), gymnasium's own ``module:EnvId`` form (the module is imported
first and registers the id), or an id that modules named in ``env_modules`` register. ``import wqe``
registers the ``wqe/`` tasks, as gymnasium plugin packages do.
"""

from __future__ import annotations

import difflib
import importlib
import os
import sys
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterable, Iterator, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

PENDULUM_ID = "wqe/PendulumSwingup-v0"
#: GRL's cart-pole as the paper ran it (its theta^2 centripetal term): alias ``cartpole``.
CARTPOLE_ID = "wqe/CartPoleSwingupGRL-v0"
#: The same task with the textbook theta_dot^2 term: alias ``cartpole-corrected``. Results never mix with
#: ``cartpole``: runs, ensembles, the dashboard and every export carry the alias.
CARTPOLE_CORRECTED_ID = "wqe/CartPoleSwingupCorrected-v0"
#: Ids of earlier wqe versions and what they ran: ``wqe/CartPoleSwingup-v0`` had the corrected physics.
RENAMED: dict[str, str] = {"wqe/CartPoleSwingup-v0": CARTPOLE_CORRECTED_ID}


class EnvError(ValueError):
    """A task cannot be used: unknown, not importable, or with spaces wqe does not support. One line."""


@dataclass(frozen=True)
class EnvInfo:
    """What the platform needs to know about a task beyond its gymnasium face."""

    env_id: str  # what gym.make takes: a registered id, or module:EnvId
    key: str  # short name used by presets and studies: the alias of a paper task, else the name as given
    episode_steps: int | None  # the time limit, None if the task has none
    paper: bool = False


ENVS: dict[str, EnvInfo] = {
    PENDULUM_ID: EnvInfo(PENDULUM_ID, "pendulum", 100, True),
    CARTPOLE_ID: EnvInfo(CARTPOLE_ID, "cartpole", 200, True),
    CARTPOLE_CORRECTED_ID: EnvInfo(CARTPOLE_CORRECTED_ID, "cartpole-corrected", 200, True),
    "Swimmer-v5": EnvInfo("Swimmer-v5", "swimmer", 1000, True),
    "HalfCheetah-v5": EnvInfo("HalfCheetah-v5", "halfcheetah", 1000, True),
}
ALIASES: dict[str, str] = {info.key: env_id for env_id, info in ENVS.items()}


def register_envs() -> None:
    """Register the ``wqe/`` tasks with gymnasium (idempotent; ``import wqe`` calls it)."""
    if PENDULUM_ID not in gym.registry:
        gym.register(PENDULUM_ID, entry_point="wqe.envs.grl:GRLSwingupEnv",
                     kwargs={"task": "pendulum"}, max_episode_steps=100)
    for env_id, dynamics in ((CARTPOLE_ID, "grl"), (CARTPOLE_CORRECTED_ID, "corrected")):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="wqe.envs.grl:GRLSwingupEnv",
                         kwargs={"task": "cartpole", "dynamics": dynamics}, max_episode_steps=200)


register_envs()


#: The modules workers may import besides wqe's own: ``WQE_ENV_MODULES=a,b`` (``--env-module`` adds to it).
ENV_MODULES_VAR = "WQE_ENV_MODULES"
# None: any module a caller names is imported (a command line's own --env-module); a set: only these and wqe's
# own (a worker, whose modules are named by the database: see only_modules).
_allowed: frozenset[str] | None = None


def internal(module: str) -> bool:
    """Whether a module is part of wqe itself (always allowed: it ships with the code that imports it)."""
    return module == "wqe" or module.startswith("wqe.")


def env_key(name: str) -> str:
    """The key :func:`resolve_env` gives a task, computed without importing anything."""
    env_id = RENAMED.get(name, ALIASES.get(name, name))
    return ENVS[env_id].key if env_id in ENVS else env_id


def named_modules(envs: Sequence[str], modules: Sequence[str] = ()) -> list[str]:
    """Every module that resolving ``envs`` would import: ``modules`` and each ``module:EnvId``'s module."""
    out = list(modules)
    for name in envs:
        module = RENAMED.get(name, ALIASES.get(name, name)).rpartition(":")[0]
        if module:
            out.append(module)
    return list(dict.fromkeys(out))


def allowed_modules(extra: Sequence[str] = ()) -> frozenset[str]:
    """The modules this worker may import besides wqe's: ``extra`` and ``$WQE_ENV_MODULES``."""
    listed = [m.strip() for m in os.environ.get(ENV_MODULES_VAR, "").split(",")]
    return frozenset(m for m in [*extra, *listed] if m)


@contextmanager
def only_modules(allowed: Iterable[str]) -> Iterator[None]:
    """While inside, importing a task's module other than wqe's and ``allowed`` is an EnvError (a worker:
    the module names come from the database, which is not the worker's to trust)."""
    global _allowed
    before, _allowed = _allowed, frozenset(allowed)
    try:
        yield
    finally:
        _allowed = before


def check_allowed(modules: Sequence[str]) -> None:
    """EnvError (one line) naming the first module that :func:`only_modules` does not allow; nothing imported."""
    if _allowed is None:
        return
    for name in modules:
        if not internal(name) and name not in _allowed:
            raise EnvError(f"env module {name!r} is not allowed on this worker: start it with --env-module {name} "
                           f"(or {ENV_MODULES_VAR}={name}) if you trust that module")


def import_env_modules(modules: Sequence[str]) -> None:
    """Import the modules that register a user's tasks (each one allowed: :func:`check_allowed`). A module not
    found on ``sys.path`` is looked for in the working folder, as ``python -m`` would (the ``platform``
    command does not put it on ``sys.path``); the folder is on ``sys.path`` only during that import."""
    check_allowed(modules)
    for name in modules:
        try:
            try:
                importlib.import_module(name)
            except ModuleNotFoundError as err:
                if err.name != name.split(".")[0] or os.getcwd() in sys.path:
                    raise EnvError(f"env module {name!r} could not be imported: {err}") from None
                with _cwd_on_path():
                    importlib.import_module(name)
        except ModuleNotFoundError as err:
            raise EnvError(f"env module {name!r} could not be imported: {err}") from None
        except EnvError:
            raise
        except Exception as err:  # noqa: BLE001 - a user's module may raise anything at import
            raise EnvError(f"env module {name!r} raised on import: {type(err).__name__}: {first_line(err)}") from None


@contextmanager
def _cwd_on_path() -> Iterator[None]:
    # The working folder on sys.path for one import only: it stays off the search path of everything else.
    cwd = os.getcwd()
    sys.path.append(cwd)
    try:
        yield
    finally:
        if cwd in sys.path:
            sys.path.remove(cwd)


def first_line(err: BaseException) -> str:
    """An exception's message in one line (its type's name if it has none)."""
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def resolve_env(name: str, modules: Sequence[str] = ()) -> EnvInfo:
    """Map an alias, a gymnasium id or ``module:EnvId`` to its EnvInfo, importing ``modules`` first."""
    env_id = RENAMED.get(name, ALIASES.get(name, name))
    if env_id in ENVS:
        return ENVS[env_id]
    bare = env_id.rpartition(":")[2]
    import_env_modules(named_modules([env_id], modules))
    spec = gym.registry.get(bare)
    if spec is None:
        close = difflib.get_close_matches(bare, list(gym.registry) + list(ALIASES), n=3, cutoff=0.5)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise EnvError(f"unknown env {name!r}: not a paper task ({', '.join(ALIASES)}) nor a registered gymnasium "
                       f"id{hint}; a task of your own: module:EnvId, or name its module in env_modules")
    return EnvInfo(env_id, env_id, spec.max_episode_steps)


def check_spaces(env: gym.Env, name: str) -> None:
    """Raise EnvError unless the task has a Box observation and a bounded Box action space (what DDPG needs)."""
    obs, act = env.observation_space, env.action_space
    if not isinstance(obs, spaces.Box):
        raise EnvError(f"env {name!r} has a {type(obs).__name__} observation space: wqe supports Box observations "
                       "(flatten a Dict observation with gymnasium.wrappers.FlattenObservation)")
    if not isinstance(act, spaces.Box):
        raise EnvError(f"env {name!r} has a {type(act).__name__} action space: wqe's members are continuous-control "
                       "agents and need a Box action space")
    if len(act.shape) != 1:
        raise EnvError(f"env {name!r} has a {act.shape}-shaped action space: wqe needs a flat Box action space "
                       "(wrap the task to flatten it)")
    if not (np.isfinite(act.low).all() and np.isfinite(act.high).all()):
        raise EnvError(f"env {name!r} has an unbounded action space (low {act.low}, high {act.high}): wqe needs "
                       "finite action bounds (wrap the task with gymnasium.wrappers.RescaleAction)")
    if not (act.high > act.low).all():
        raise EnvError(f"env {name!r} has an empty action range (low {act.low}, high {act.high})")


_mujoco_routed = False


def _mujoco_warning(message: str) -> None:
    text = f"MuJoCo: {message.strip()}"
    try:
        warnings.warn(text, RuntimeWarning, stacklevel=2)
    except Exception:  # noqa: BLE001 - warnings made errors: raising in MuJoCo's C callback aborts it
        sys.stderr.write(f"warning: {text}\n")


def route_mujoco_warnings(load: bool = False) -> None:
    """Send MuJoCo's C-level warnings through Python's ``warnings`` (the default filter shows a message once,
    again only after a filter change; filterable) instead of MuJoCo's own print to stderr at every model load:
    gymnasium's HalfCheetah XML alone prints a deprecation line for each env a pack builds. Installs once;
    imports mujoco only if ``load``."""
    global _mujoco_routed
    if _mujoco_routed or ("mujoco" not in sys.modules and not load):
        return
    try:
        import mujoco
    except ImportError:
        return
    if mujoco.get_mju_user_warning() is None:  # a hook someone else installed stays theirs
        mujoco.set_mju_user_warning(_mujoco_warning)
    _mujoco_routed = True


def _is_mujoco_task(env_id: str) -> bool:
    """Whether a registered id's entry point is one of gymnasium's MuJoCo tasks (so mujoco loads with it)."""
    try:
        entry = gym.spec(env_id.rpartition(":")[2]).entry_point  # module:EnvId: the id its module registers
    except Exception:  # noqa: BLE001 - an unregistered id: gym.make reports it
        return False
    return isinstance(entry, str) and ".mujoco." in entry


def make_env(name: str, modules: Sequence[str] = (), **kwargs: object) -> gym.Env:
    """Create a task by alias, id or ``module:EnvId``; extra kwargs go to the environment. Raises EnvError
    (one line) for an unknown task, a task that fails to construct, or unsupported spaces."""
    info = resolve_env(name, modules)
    if "dynamics" in kwargs and info.paper:  # the physics is part of the task's name, so results never mix
        raise EnvError("the cart-pole dynamics is chosen by the env, not an option: use cartpole (GRL's, "
                       "as the paper ran it) or cartpole-corrected")
    route_mujoco_warnings(load=_is_mujoco_task(info.env_id))
    try:
        env = gym.make(info.env_id, **kwargs)
    except Exception as err:  # noqa: BLE001 - the task's own error, in one line
        raise EnvError(f"env {name!r} failed to construct: {type(err).__name__}: {first_line(err)}") from None
    route_mujoco_warnings()  # a task that loaded mujoco without naming it: its later loads are routed
    try:
        check_spaces(env, name)
        if env.spec is not None and env.spec.max_episode_steps is None:
            # A greedy test episode must end: a task that may never terminate needs a time limit.
            raise EnvError(f"env {name!r} has no time limit: register it with max_episode_steps, or give the env "
                           "option max_episode_steps (a spec: env_options = { TASK = { max_episode_steps = 1000 } })")
    except EnvError:
        env.close()
        raise
    return env


def half_range(space: spaces.Box) -> float:
    """A Box's mean half-range ``mean((high - low) / 2)``: what scales a generic group's noise."""
    return float(np.mean((space.high.astype(np.float64) - space.low) / 2))


def action_half_range(name: str, modules: Sequence[str] = (), **kwargs: object) -> float:
    """The task's mean action half-range (:func:`half_range` of its action space)."""
    env = make_env(name, modules, **kwargs)
    try:
        return half_range(env.action_space)
    finally:
        env.close()


#: Options that only shape training episodes; test episodes run without them (GRL randomises the pendulum's
#: start only when not testing: ``PendulumSwingupTask::start``).
TRAIN_ONLY_OPTIONS = frozenset({"random_start"})


def eval_options(options: dict[str, Any]) -> dict[str, Any]:
    """The env options of test episodes: the training options less :data:`TRAIN_ONLY_OPTIONS`."""
    return {k: v for k, v in options.items() if k not in TRAIN_ONLY_OPTIONS}
