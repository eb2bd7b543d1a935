"""Typed, frozen configuration of an agent and a run: the fields, their defaults and ranges, the
checks of a whole config, and its JSON form (config.json, checkpoints, ``--config`` files).

Each numeric field declares the values it allows where it is declared: ``ranged(default, Range)``
puts the Range in the field's metadata, and ``config_class`` refuses, when the module is imported,
a class with a numeric field that has none. Dataclass metadata rather than a validator library
(pydantic, attrs validators): the configs stay plain frozen dataclasses that JAX code reads without
a dependency, and one walk (``check_ranges``) reports the first bad value with its full path
(``agent.components.0.sigma_ini``), which the command line prints as its one line.

The ``--set`` overrides and profiles are in hmp/overrides.py; the named presets and the
``--mixture`` parser in hmp/presets.py.

Where the paper is silent the values are the reference MPO defaults (docs/DESIGN.md lists them);
each deviation says why next to the field. ``docs/CONFIG.md`` lists the choices in one place.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import types
import typing

from hmp.activations import ACTIVATIONS
from hmp.heads import make_head
from hmp.heads.base import check_density, check_support
from hmp.loggers import LOGGERS

POLICY_LOSSES = ("mpo", "ddpg")
# How the M-step credits the mixture's components (AgentConfig.credit, docs/ALGORITHM.md).
CREDITS = ("component", "mixture")
# What the selector's target scores each component by under component credit
# (AgentConfig.selector_target, docs/ALGORITHM.md): "mode", the critic at its mode action; "samples",
# the critic over its own stochastic samples (the joint E-step's marginal).
SELECTOR_TARGETS = ("mode", "samples")
# How the behaviour policy chooses the component that acts on a training step (AgentConfig.behaviour,
# docs/ALGORITHM.md): "selector", i ~ piH(i|s) (the paper's); "critic" (the default), the component
# whose mode the critic values highest, as the default evaluation rule chooses it, then a sample of it.
BEHAVIOURS = ("selector", "critic")
# The deterministic evaluation action: "mode", the mode of the most probable component (one component
# acts at a time, the paper's Figure 2 view), "median", that component's per-dimension median (inside
# the range where a bounded head's mode is at an end), "mean", the mixture's expected action
# sum_i piH(i|s) E_i[a], or "critic", the mode of the component whose mode the critic values highest
# (hmp.actor.Actor.make_policy).
EVAL_ACTIONS = ("mode", "median", "mean", "critic")
# The largest run seed: JAX's PRNGKey and the environments take 32-bit seeds, and the evaluation
# environments' seeds (loop.evaluation_seed) are drawn from [2^31, 2^32), above every run seed.
MAX_SEED = 2**31 - 1


@dataclasses.dataclass(frozen=True)
class Range:
    """The values a numeric config field allows: ``low`` to ``high`` (``high`` included, ``low``
    unless ``low_open``), and finite. Every numeric field declares one (``ranged``)."""

    low: float
    high: float = math.inf
    low_open: bool = False

    def __contains__(self, value) -> bool:
        above = self.low < value if self.low_open else self.low <= value
        return math.isfinite(value) and above and value <= self.high

    def __str__(self) -> str:
        if self.high == math.inf:
            return f"{'>' if self.low_open else '>='} {_number(self.low)}"
        return f"in {'(' if self.low_open else '['}{_number(self.low)}, {_number(self.high)}]"


def _number(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


COUNT, POSITIVE = Range(1), Range(0, low_open=True)  # integers >= 1; rates, scales, epsilons > 0


def ranged(default, allowed: Range):
    """A numeric config field with its default and the Range its values must lie in (each number
    of a tuple field, such as a layer list)."""
    return dataclasses.field(default=default, metadata={"range": allowed})


def is_numeric(tp) -> bool:
    """Whether a config field of type ``tp`` holds numbers (an int, a float, a tuple of ints, or
    one of these or None)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return any(is_numeric(arg) for arg in typing.get_args(tp) if arg is not type(None))
    if typing.get_origin(tp) is tuple:
        return typing.get_args(tp)[0] in (int, float)
    return tp in (int, float)


def config_class(cls):
    """A frozen dataclass whose numeric fields all declare their Range (``ranged``); TypeError,
    when the class is defined, naming a field that does not."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    hints = typing.get_type_hints(cls)
    for field in dataclasses.fields(cls):
        if is_numeric(hints[field.name]) and not isinstance(field.metadata.get("range"), Range):
            raise TypeError(
                f"{cls.__name__}.{field.name}: a numeric config field declares its range "
                "(= ranged(default, Range(...)))"
            )
    return cls


@config_class
class HeadConfig:
    """One low-level component: its distribution family, hyperparameters, network and optimiser."""

    kind: str = "gaussian"  # a kind of hmp.heads.HEADS
    # gaussian, discrete_gaussian: initial scale; deterministic: exploration noise
    sigma_ini: float = ranged(1.0, POSITIVE)
    c_ini: float = ranged(1.0, POSITIVE)  # kumaraswamy: initial value of both shape parameters
    n_bins: int = ranged(5, Range(2))  # categorical, discrete_gaussian: bins per action dimension
    layers: tuple[int, ...] = ranged((200,), COUNT)  # paper standard [200]
    activation: str = "elu"  # paper standard ELU
    learning_rate: float = ranged(2e-4, POSITIVE)  # paper standard 2e-4

    def validate(self) -> None:
        # The heads check their own hyperparameters: building one is the validation.
        make_head(self.kind, 1, sigma_ini=self.sigma_ini, c_ini=self.c_ini, n_bins=self.n_bins)
        _check_activation(f"{self.kind} head", self.activation)


@config_class
class SelectorConfig:
    """The high-level selector piH(i|s)."""

    conditional: bool = True  # False: free logits, state-independent selection
    layers: tuple[int, ...] = ranged((200,), COUNT)
    activation: str = "elu"
    learning_rate: float = ranged(2e-4, POSITIVE)
    epsilon: float = ranged(1e-3, POSITIVE)  # KL bound of the selector's categorical (total, not per dimension)

    def validate(self) -> None:
        _check_activation("selector", self.activation)


@config_class
class MPOConfig:
    """E-step and decoupled M-step. Bounds marked 'per dim' hold for each action dimension's KL
    separately, each with its own multiplier (the reference's per-dimension constraining)."""

    num_samples: int = ranged(20, COUNT)  # N_s actions per state from the target mixture
    epsilon: float = ranged(0.1, POSITIVE)  # E-step KL bound (Eq. 3)
    epsilon_mean: float = ranged(2.5e-3, POSITIVE)  # per dim: gaussian and discrete-gaussian means
    epsilon_scale: float = ranged(1e-6, POSITIVE)  # per dim: gaussian scale (reference epsilon_stddev)
    epsilon_discrete_scale: float = ranged(1e-4, POSITIVE)  # per dim: discrete-gaussian scale (bins are coarse)
    epsilon_logits: float = ranged(2.5e-3, POSITIVE)  # per dim: categorical logits
    epsilon_shape: float = ranged(1e-3, POSITIVE)  # per dim: each kumaraswamy shape parameter
    init_temperature: float = ranged(10.0, POSITIVE)
    init_multiplier: float = ranged(10.0, POSITIVE)
    init_scale_multiplier: float = ranged(1000.0, POSITIVE)  # groups named "scale"
    dual_learning_rate: float = ranged(1e-2, POSITIVE)
    action_penalization: bool = True  # MPO's second E-step on the out-of-bounds cost (reference default)
    epsilon_penalty: float = ranged(1e-3, POSITIVE)
    # selector_target="mode": None, the selector's target q(i|s) ~ piH(i|s) exp(Q(s, mode_i) / eta)
    # takes the joint E-step's temperature eta; a number, the target has a temperature of its own
    # whose dual holds the state-averaged KL(q(.|s) || piH(.|s)) to this bound (an E-step over
    # the M modes).
    epsilon_selector_target: float | None = ranged(None, POSITIVE)


@config_class
class CriticConfig:
    layers: tuple[int, ...] = ranged((256, 256), COUNT)  # reference (512, 512, 256); smaller to fit the CPU budget
    learning_rate: float = ranged(3e-4, POSITIVE)
    retrace_steps: int = ranged(10, COUNT)  # Retrace series truncated after 10 steps (sequences of 11 states)
    retrace_lambda: float = ranged(0.95, Range(0, 1))
    # Per agent step (one agent step = action_repeat env steps).
    discount: float = ranged(0.99, Range(0, 1, low_open=True))


@config_class
class LearnerConfig:
    # Sequences per update (x T steps x N samples: sized for a 2-core CPU).
    batch_size: int = ranged(32, COUNT)
    target_update_period: int = ranged(100, COUNT)  # updates between copies of policy and critic to the targets
    grad_clip: float = ranged(40.0, POSITIVE)
    updates_per_call: int = ranged(8, COUNT)  # updates scanned inside one jitted call
    steps_per_update: int = ranged(2, COUNT)  # agent steps collected per learner update
    replay_capacity: int = ranged(1_000_000, COUNT)  # transitions
    min_replay: int = ranged(1000, COUNT)  # agent steps before learning starts
    # Learner calls by which the actor's parameters trail: 1 lets the actor step the environments
    # while a call runs (its parameters are the target policy that call began with, as distributed
    # actors see a learner's); 0 waits for every call and acts with its result.
    actor_lag: int = ranged(1, Range(0, 1))


@config_class
class AgentConfig:
    components: tuple[HeadConfig, ...] = (HeadConfig(),)
    selector: SelectorConfig = SelectorConfig()
    mpo: MPOConfig = MPOConfig()
    critic: CriticConfig = CriticConfig()
    learner: LearnerConfig = LearnerConfig()
    # "mpo": E-step + decoupled M-step (HMP, RHPO, MPO). "ddpg": the deterministic policy gradient
    # -Q(s, mu(s)) through the one component's mean action, with the same critic and replay.
    policy_loss: str = "mpo"
    # How discrete heads score an action: "paper" (Eq. 9 as printed, the bin mass) or "ball" (the
    # mass / 2 delta, for the ablation); see docs/ALGORITHM.md.
    discrete_density: str = "paper"
    # How a bounded continuous head (Kumaraswamy) scores an action outside [-1, 1]^D: "exact"
    # (density 0, as it is) or "clip" (the density at the nearest point inside, for the ablation).
    bounded_support: str = "exact"
    # How the M-step credits components: "component", each fits samples of its own head and the
    # selector the E-step's marginal over components; "mixture", every group fits the whole mixture
    # to mixture samples (paper Eq. 8), credit by posterior share. docs/ALGORITHM.md says why.
    credit: str = "component"
    # What the selector's target q(i|s) scores component i by under component credit: "mode",
    # piH(i|s) exp(Q(s, mode_i) / eta), the value of its deterministic action, without its
    # exploration noise; "samples", piH(i|s) E_i[exp(Q / eta)] over its own samples (the joint
    # E-step's marginal). Credit "mixture" fits the selector to Eq. 8's posterior over samples and
    # takes "samples" only. docs/ALGORITHM.md, "Credit assignment".
    selector_target: str = "mode"
    # How the training episodes choose the component that acts: "critic", the component whose mode
    # the target critic values highest (the default evaluation rule's choice), then a sample of that
    # component; "selector", a component drawn from piH(i|s), as the paper's mixture acts.
    # docs/ALGORITHM.md, "Behaviour".
    behaviour: str = "critic"

    def validate(self) -> None:
        check_support(self.bounded_support)  # the heads' own checks (hmp/heads/base.py)
        if self.credit not in CREDITS:
            raise ValueError(f"unknown credit {self.credit!r}; choose from {', '.join(CREDITS)}")
        if self.selector_target not in SELECTOR_TARGETS:
            raise ValueError(
                f"unknown selector_target {self.selector_target!r}; choose from {', '.join(SELECTOR_TARGETS)}"
            )
        by_mode = (self.credit, self.selector_target) == ("component", "mode")
        if self.mpo.epsilon_selector_target is not None and not by_mode:
            raise ValueError(
                "mpo.epsilon_selector_target bounds the selector's mode target: it needs credit=component "
                f"and selector_target=mode, got credit={self.credit} and selector_target={self.selector_target}"
            )
        if self.selector_target != "samples" and self.credit != "component":
            raise ValueError(
                f"selector_target={self.selector_target} is a choice of component credit; credit={self.credit} "
                "fits the selector to the posterior of the mixture's samples: set selector_target=samples with it"
            )
        if self.behaviour not in BEHAVIOURS:
            raise ValueError(f"unknown behaviour {self.behaviour!r}; choose from {', '.join(BEHAVIOURS)}")
        check_density(self.discrete_density)
        if not self.components:
            raise ValueError("the mixture is empty: give at least one component")
        if self.policy_loss not in POLICY_LOSSES:
            raise ValueError(f"unknown policy_loss {self.policy_loss!r}; choose from {', '.join(POLICY_LOSSES)}")
        if self.policy_loss == "ddpg" and len(self.components) != 1:
            raise ValueError(f"policy_loss ddpg trains one actor, got {len(self.components)} components")
        for head in self.components:
            head.validate()
        self.selector.validate()


@config_class
class RunConfig:
    env: str = "dmc:cartpole-swingup"
    preset: str = "hmp-nkcd"
    # Upper bounds: what a run on one machine can reach (10^10 env steps take a year at 300 a second);
    # action_repeat is bounded by steps (validate).
    seed: int = ranged(0, Range(0, MAX_SEED))
    steps: int = ranged(100_000, Range(1, 10**10))  # environment steps, action repeat included
    action_repeat: int = ranged(2, COUNT)
    eval_every: int = ranged(10_000, COUNT)  # environment steps between evaluations
    # Episodes per rule: deterministic (eval_return) and sampled (eval_return_sample).
    eval_episodes: int = ranged(5, Range(1, 10_000))
    # EVAL_ACTIONS: the deterministic action of every evaluation. "critic": the mode of the component
    # whose mode the critic values highest (docs/ALGORITHM.md, "Evaluation action").
    eval_action: str = "critic"
    # Agent steps after which an evaluation episode ends, on an environment without a time limit
    # of its own (its episodes end only when it says so); a note says when it applies.
    eval_max_steps: int = ranged(1000, Range(1, 10**7))
    # Environment steps between checkpoints (each at the next episode end; ANYmal: at once).
    checkpoint_every: int = ranged(20_000, COUNT)
    agent: AgentConfig = AgentConfig()
    out: str | None = None
    log: tuple[str, ...] = ()  # sinks beside metrics.csv: hmp.loggers.LOGGERS

    def validate(self) -> None:
        """The whole config, one pass before anything is written: every number in its field's
        declared range (ValueError naming the field and the range), then the choices and the
        bounds that depend on other fields."""
        check_ranges(self)
        self.agent.validate()
        unknown = [name for name in self.log if name not in LOGGERS]
        if unknown or len(set(self.log)) != len(self.log):
            raise ValueError(f"log: choose each of {', '.join(LOGGERS)} at most once, got {list(self.log)}")
        if self.eval_action not in EVAL_ACTIONS:
            raise ValueError(f"unknown eval_action {self.eval_action!r}; choose from {', '.join(EVAL_ACTIONS)}")
        if self.action_repeat > self.steps:
            raise ValueError(
                f"action_repeat must be in [1, {self.steps}] (steps: one agent step is action_repeat "
                f"env steps), got {self.action_repeat}"
            )
        # A Retrace sequence is retrace_steps stored agent steps; sampling starts at min_replay of them.
        learner, agent_steps = self.agent.learner, math.ceil(self.steps / self.action_repeat)
        limits = {
            "learner.min_replay": learner.min_replay,
            "learner.replay_capacity": learner.replay_capacity,
            "the run's agent steps, steps / action_repeat": agent_steps,
        }
        name, bound = min(limits.items(), key=lambda item: item[1])
        if self.agent.critic.retrace_steps > bound:
            raise ValueError(
                f"agent.critic.retrace_steps must be in [1, {bound}] (at most {name}: a Retrace "
                f"sequence is that many stored agent steps), got {self.agent.critic.retrace_steps}"
            )


def check_ranges(node, where: str = "") -> None:
    """Every number of the config dataclass ``node`` (nested configs, component lists and layer
    sizes included) in the Range its field declares (``ranged``); ValueError naming the first
    that is not."""
    for field in dataclasses.fields(node):
        value, path = getattr(node, field.name), where + field.name
        if dataclasses.is_dataclass(value):
            check_ranges(value, path + ".")
        elif isinstance(value, tuple) and value and dataclasses.is_dataclass(value[0]):
            for i, item in enumerate(value):
                check_ranges(item, f"{path}.{i}.")
        else:
            for number in value if isinstance(value, tuple) else (value,):
                if isinstance(number, numbers.Real) and not isinstance(number, bool):
                    allowed = field.metadata["range"]
                    if number not in allowed:
                        kind = "an integer" if isinstance(number, numbers.Integral) else "a finite number"
                        raise ValueError(f"{path} must be {kind} {allowed}, got {value!r}")


def _check_activation(what: str, activation: str) -> None:
    if activation not in ACTIVATIONS:
        raise ValueError(f"{what}: unknown activation {activation!r}; choose from {', '.join(ACTIVATIONS)}")


# ----- (de)serialisation ------------------------------------------------------------------------


def to_dict(config) -> dict:
    """Plain JSON-ready data (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def from_dict(cls, data: dict):
    """Rebuild a (nested) config dataclass from plain data; unknown keys are an error."""
    return _coerce(cls, data, cls.__name__)


# Agent fields added after runs were first saved, with the value that reproduces how a run saved
# without them trained: such a run resumes (and reads back) as it ran, not under today's defaults.
_SAVED_BEFORE = {"credit": "mixture", "bounded_support": "clip", "selector_target": "samples", "behaviour": "selector"}
# The same for the run's own fields: a run saved before eval_action acted by the mixture's mean.
_RUN_SAVED_BEFORE = {"eval_action": "mean"}


def from_saved(data: dict) -> RunConfig:
    """A RunConfig from a run's saved config (config.json's "run", a checkpoint's config), the
    fields it predates set as that run trained (_SAVED_BEFORE)."""
    if not isinstance(data, dict):
        return from_dict(RunConfig, data)
    data = {**_RUN_SAVED_BEFORE, **data}
    agent = data.get("agent")
    if isinstance(agent, dict):
        data = dict(data, agent={**{k: v for k, v in _SAVED_BEFORE.items() if k not in agent}, **agent})
    return from_dict(RunConfig, data)


def _coerce(tp, value, where: str):
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected a mapping, got {value!r}")
        hints = typing.get_type_hints(tp)
        unknown = set(value) - {field.name for field in dataclasses.fields(tp)}
        if unknown:
            raise ValueError(f"unknown config key {where}.{sorted(unknown)[0]}")
        return tp(**{k: _coerce(hints[k], v, f"{where}.{k}") for k, v in value.items()})
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        return tuple(_coerce(args[0], v, f"{where}.{i}") for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType):  # x | None
        return None if value is None else _coerce(args[0], value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
        return value
    raise TypeError(f"{where}: unsupported config type {tp}")
