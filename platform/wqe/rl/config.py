"""Configuration types: one member's hyperparameters (paper Table 1) and one training run.

Both are pydantic models, validated on construction. :func:`member_from_dict` and :func:`train_config` turn
pydantic's multi-line report into one line that names the field, the value and what is allowed.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from wqe.vocab import Mode, Strategy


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
    """Every Table 1 hyperparameter of one DDPG member of an ensemble."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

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
    ou_sigma: float = Field(1.0, ge=0.0, description="OU noise scale, in action units")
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
        return data

    @property
    def architecture(self) -> tuple[int, int, str]:
        """The part of the config that decides the network shapes."""
        return (self.hidden1, self.hidden2, self.activation)

    def short(self) -> str:
        """Compact label in the authors' notation, e.g. ``1e-4/1e-3 relu 400-300 i10 g0.99 rs0.1``."""
        return (f"{self.lr_actor:g}/{self.lr_critic:g} {self.activation} {self.hidden1}-{self.hidden2} "
                f"i{self.interval} g{self.discount:g} rs{self.reward_scale:g} b{self.minibatch}/{self.replay_steps}")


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

