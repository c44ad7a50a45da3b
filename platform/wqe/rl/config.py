"""Configuration types: one member's hyperparameters (paper Table 1) and one training run.

Both are pydantic models, validated on construction. :func:`member_from_dict` and :func:`train_config` turn
pydantic's multi-line report into one line that names the field, the value and what is allowed.
"""

from __future__ import annotations

from typing import Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_serializer, model_validator

from wqe.vocab import Mode, PrecisionName, Strategy


class ConfigError(ValueError):
    """A configuration value is outside what is allowed; the message is one line."""


def describe_validation_error(err: ValidationError, where: str) -> str:
    """One line per pydantic error: ``where: field 'x' = value: what is allowed``."""
    parts = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(config)"
        if e["type"] == "literal_error":  # an unknown name from a vocabulary: say which names exist
            noun = next((str(x) for x in reversed(e["loc"]) if isinstance(x, str)), "value").removesuffix("s")
            parts.append(f"unknown {noun} {e.get('input')!r}: choose one of {e['ctx']['expected']}")
        elif e["type"] == "extra_forbidden":
            parts.append(f"unknown field {loc!r}")
        elif e["type"] == "value_error" and not e["loc"]:  # a check across fields: its own message says it all
            parts.append(str(e["msg"]).removeprefix("Value error, "))
        elif e["type"] == "missing":
            parts.append(f"field {loc!r} is required")
        else:
            parts.append(f"field {loc!r} = {e.get('input')!r}: {e['msg']}")
    return f"{where}: " + "; ".join(parts)


class MemberConfig(BaseModel):
    """One member of an ensemble: its learner (DDPG, the paper's; TD3 or SAC) and every hyperparameter.

    The shared fields are paper Table 1's; their defaults are the paper's for DDPG. A TD3 or SAC member takes
    its own algorithm's defaults (:data:`ALGO_DEFAULTS`, as in the TD3 and SAC papers and CleanRL/SB3) for
    every field it does not set.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    algo: Literal["ddpg", "td3", "sac"] = Field("ddpg", description="the member's learner")
    discount: float = Field(0.99, gt=0.0, le=1.0, description="discount factor gamma")
    reward_scale: float = Field(0.01, gt=0.0, description="environment reward multiplier at update time")
    tau: float = Field(0.01, gt=0.0, le=1.0, description="soft target update rate")
    interval: int = Field(10, ge=1, description="gradient updates between soft target updates")
    lr_actor: float = Field(1e-4, gt=0.0, description="actor Adam learning rate")
    lr_critic: float = Field(1e-3, gt=0.0, description="critic Adam learning rate")
    replay_steps: int = Field(64, ge=1, description="training samples per environment step")
    minibatch: int = Field(16, ge=1, description="samples per gradient update")
    hidden1: int = Field(400, ge=1, le=4096, description="units of the first hidden layer")
    hidden2: int = Field(300, ge=1, le=4096, description="units of the second hidden layer")
    activation: Literal["relu", "softmax"] = Field("relu", description="hidden activation")
    memory_size: int = Field(1_000_000, ge=1, description="replay memory capacity (transitions)")
    observation_steps: int = Field(1000, ge=0, description="random-policy transitions before training")
    ou_theta: float = Field(0.15, ge=0.0, le=1.0, description="OU mean reversion per step")
    ou_sigma: float = Field(1.0, ge=0.0, description="OU noise scale, in the units of noise_units")
    noise_units: Literal["action", "half_range"] = Field(
        "action", description="ou_sigma's units: action units (the paper's, DDPG's default), or the action "
        "half-range per dimension (TD3's and SAC's default); a member that sets ou_sigma without noise_units "
        "is in action units")
    policy_delay: int = Field(2, ge=1, description="td3: critic updates per actor update")
    target_noise: float = Field(0.2, ge=0.0, description="td3: std of the target policy smoothing noise, in action "
                                "half-ranges")
    noise_clip: float = Field(0.5, ge=0.0, description="td3: clip of the smoothing noise, in action half-ranges")
    alpha: float = Field(1.0, gt=0.0, description="sac: the (initial) entropy coefficient")
    autotune: bool = Field(True, description="sac: learn the entropy coefficient toward target_entropy")
    target_entropy: Optional[float] = Field(None, description="sac: the entropy target (default -action dims)")
    lr_alpha: float = Field(3e-4, gt=0.0, description="sac: Adam learning rate of log(alpha)")
    label: str = Field("", max_length=200, description="free-text name shown in plots")
    role: Literal["", "good", "bad"] = Field("", description="good/bad role where a preset group defines it")

    @model_validator(mode="before")
    @classmethod
    def _single_learning_rate(cls, data: Any) -> Any:
        # Table 1 has one "learning rate"; the authors' configs set actor and critic separately. Accept both.
        if isinstance(data, dict) and "learning_rate" in data:
            data = dict(data)
            lr = data.pop("learning_rate")
            data.setdefault("lr_actor", lr)
            data.setdefault("lr_critic", lr)
        if isinstance(data, dict) and data.get("algo") in ALGO_DEFAULTS:  # the algorithm's own defaults
            defaults = ALGO_DEFAULTS[data["algo"]]
            if "ou_sigma" in data:  # a sigma given without its units is in action units, as it always was
                defaults = {k: v for k, v in defaults.items() if k != "noise_units"}
            data = {**defaults, **data}
        return data

    @model_serializer(mode="wrap")
    def _dump(self, handler: Any) -> dict[str, Any]:
        # noise_units is written only when it is not action units, so every member dumped before the field
        # existed (stored member rows, run identities, checkpoints) reads back and hashes as it did.
        out = handler(self)
        if out.get("noise_units") == "action":
            del out["noise_units"]
        return out

    @property
    def twin(self) -> bool:
        """Whether the member has two critics (TD3, SAC)."""
        return self.algo != "ddpg"

    def exploration_sigma(self, half_range: Any) -> Any:
        """``ou_sigma`` in action units for a box of ``half_range`` (per dimension): unchanged in action units,
        times the half-range in half-range units."""
        return self.ou_sigma * half_range if self.noise_units == "half_range" else self.ou_sigma

    @property
    def architecture(self) -> tuple[int, int, str]:
        """The part of the config that decides the network shapes."""
        return (self.hidden1, self.hidden2, self.activation)

    def short(self) -> str:
        """Compact label in the authors' notation, e.g. ``1e-4/1e-3 relu 400-300 i10 g0.99 rs0.1``."""
        prefix = "" if self.algo == "ddpg" else f"{self.algo} "
        return (f"{prefix}{self.lr_actor:g}/{self.lr_critic:g} {self.activation} {self.hidden1}-{self.hidden2} "
                f"i{self.interval} g{self.discount:g} rs{self.reward_scale:g} b{self.minibatch}/{self.replay_steps}")


#: The defaults a TD3 or SAC member takes for the fields it does not set: the values of the TD3 paper
#: (Fujimoto et al. 2018) and the SAC paper (Haarnoja et al. 2018, with the automatic entropy coefficient of its
#: second version) as CleanRL's td3/sac_continuous_action.py and SB3 set them: 256-256 ReLU layers, Adam 3e-4,
#: tau 0.005, batch 256, one gradient update per environment step, reward scale 1. TD3 updates its targets with
#: its delayed actor (interval = policy_delay = 2); SAC after every update. Exploration: TD3's Gaussian noise
#: 0.1 of the action half-range (the paper's 0.1 on a +-1 box, CleanRL's ``exploration_noise * action_scale``)
#: is OU with theta 1 (``x <- sigma N(0, 1)``, independent per step) with sigma 0.1 in half-range units; SAC
#: acting alone samples its policy and adds none, and the same Gaussian is what it brings to an ensemble's mean
#: noise in online mode (docs/method.md, "Exploration noise and its units"). The pair ou_sigma / noise_units
#: is taken together: a member that sets ou_sigma alone has it in action units. ``observation_steps`` stays
#: wqe's 1000.
ALGO_DEFAULTS: dict[str, dict[str, Any]] = {
    "td3": dict(hidden1=256, hidden2=256, lr_actor=3e-4, lr_critic=3e-4, tau=0.005, interval=2, policy_delay=2,
                minibatch=256, replay_steps=256, reward_scale=1.0, ou_theta=1.0, ou_sigma=0.1,
                noise_units="half_range"),
    "sac": dict(hidden1=256, hidden2=256, lr_actor=3e-4, lr_critic=3e-4, lr_alpha=3e-4, tau=0.005, interval=1,
                minibatch=256, replay_steps=256, reward_scale=1.0, ou_theta=1.0, ou_sigma=0.1,
                noise_units="half_range"),
}


def member_from_dict(data: dict[str, Any], where: str = "member") -> MemberConfig:
    """Build a MemberConfig, raising ConfigError with a one-line message on bad input."""
    try:
        return MemberConfig(**data)
    except ValidationError as err:
        raise ConfigError(describe_validation_error(err, where)) from None
    except TypeError as err:
        raise ConfigError(f"{where}: {err}") from None


class TrainConfig(BaseModel):
    """One training run of one ensemble (everything except the members themselves)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    env: str = Field("wqe/PendulumSwingup-v0", description="the task: an alias of a paper task (pendulum, cartpole, "
                     "cartpole-corrected, swimmer, halfcheetah), any gymnasium id with a Box action space, or "
                     "module:EnvId")
    env_modules: tuple[str, ...] = Field((), description="modules to import before making the env (they register "
                                         "a user's own tasks with gymnasium)")
    aggregation: Strategy = Field("softmax_tderror", description="action scoring strategy (paper Eqs. 7-9)")
    mode: Mode = Field("online", description="who acts in training episodes: the ensemble, or members in turn")
    steps: int = Field(20_000, ge=1, description="training environment steps (test episodes not counted)")
    seed: int = Field(0, ge=0, lt=2**63, description="seed of every random stream of the run")
    test_interval: int = Field(10, ge=1, description="training episodes between greedy test episodes (per run)")
    test_steps: int | None = Field(None, ge=1, description="if set, a greedy test every this many training steps "
                                   "instead (for tasks whose episodes vary in length)")
    metric_window: int = Field(20, ge=1, description="last test returns averaged into the performance")
    weight_lr: float = Field(1e-4, gt=0.0, description="Adam learning rate of W_raw (Eq. 10)")
    td_units: Literal["scaled", "env"] = Field("scaled", description="TD errors for W in scaled or env reward units")
    member_epsilon: float = Field(0.0, ge=0.0, le=1.0,
                                  description="online mode: chance per training step of acting with a uniformly "
                                              "chosen member's action instead of the ensemble's (authors: 0.05)")
    env_options: dict[str, Any] = Field(default_factory=dict, description="extra kwargs for the environment")
    vector_env: Literal["sync", "async"] = Field("sync", description="how a pack's copies of a gymnasium task "
                                                 "step: in this process, or one subprocess each (slow tasks); "
                                                 "results are the same")
    precision: PrecisionName = Field("fp32", description="the matrix products of the hidden layers: fp32; "
                                     "bf16 (AMX or AVX-512 BF16 CPUs, a GPU's tensor cores; emulated and several "
                                     "times slower elsewhere) with fp32 master weights, Adam state, Q values and "
                                     "TD errors; or auto: bf16 only where a pilot on this machine finds it faster "
                                     "(results then depend on the machine)")

    @model_validator(mode="after")
    def _check(self) -> "TrainConfig":
        from wqe.envs import resolve_env

        resolve_env(self.env, self.env_modules)
        return self


#: TrainConfig fields that may differ between runs trained in one lockstep pack; the others must be equal.
PER_RUN_FIELDS = frozenset({"seed", "aggregation", "mode", "weight_lr", "td_units", "metric_window",
                            "member_epsilon"})


def train_config(**kwargs: Any) -> TrainConfig:
    """Build a TrainConfig, raising ConfigError with a one-line message on bad input."""
    try:
        return TrainConfig(**kwargs)
    except ValidationError as err:
        raise ConfigError(describe_validation_error(err, "run config")) from None

