"""Typed, frozen configuration of an agent and a run, and the ``--set`` overrides that change it.

The named presets and the ``--mixture`` parser are in hmp/presets.py.

Where the paper is silent the values are the reference MPO defaults (docs/DESIGN.md lists them);
each deviation says why next to the field. ``docs/CONFIG.md`` lists the choices in one place.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from typing import ClassVar, Optional

from hmp.heads import BOUNDED_SUPPORTS, DISCRETE_DENSITIES, make_head

ACTIVATIONS = ("elu", "leaky_relu", "tanh", "relu")
POLICY_LOSSES = ("mpo", "ddpg")
# How the M-step credits the mixture's components (AgentConfig.credit, docs/ALGORITHM.md).
CREDITS = ("component", "mixture")
# The deterministic evaluation action: "mode", the mode of the most probable component (one component
# acts at a time, the paper's Figure 2 view), "median", that component's per-dimension median (inside
# the range where a bounded head's mode is at an end), or "mean", the mixture's expected action
# sum_i piH(i|s) E_i[a].
EVAL_ACTIONS = ("mode", "median", "mean")
LOGGERS = ("tensorboard", "wandb")  # RunConfig.log; hmp/loggers.py writes them
# The largest run seed: JAX's PRNGKey and the environments take 32-bit seeds, and the evaluation
# environments' seeds (train.evaluation_seed) are drawn from [2^31, 2^32), above every run seed.
MAX_SEED = 2**31 - 1


@dataclasses.dataclass(frozen=True)
class Range:
    """The values a numeric config field allows: ``low`` to ``high`` (``high`` included, ``low``
    unless ``low_open``), and finite. Each config class declares one per numeric field (RANGES)."""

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


@dataclasses.dataclass(frozen=True)
class HeadConfig:
    """One low-level component: its distribution family, hyperparameters, network and optimiser."""

    kind: str = "gaussian"  # a kind of hmp.heads.HEADS
    sigma_ini: float = 1.0  # gaussian, discrete_gaussian: initial scale; deterministic: exploration noise
    c_ini: float = 1.0  # kumaraswamy: initial value of both shape parameters
    n_bins: int = 5  # categorical, discrete_gaussian: bins per action dimension
    layers: tuple[int, ...] = (200,)  # paper standard [200]
    activation: str = "elu"  # paper standard ELU
    learning_rate: float = 2e-4  # paper standard 2e-4
    RANGES: ClassVar[dict] = {"sigma_ini": POSITIVE, "c_ini": POSITIVE, "n_bins": Range(2), "layers": COUNT,
                              "learning_rate": POSITIVE}

    def validate(self) -> None:
        # The heads check their own hyperparameters: building one is the validation.
        make_head(self.kind, 1, sigma_ini=self.sigma_ini, c_ini=self.c_ini, n_bins=self.n_bins)
        _check_activation(f"{self.kind} head", self.activation)


@dataclasses.dataclass(frozen=True)
class SelectorConfig:
    """The high-level selector piH(i|s)."""

    conditional: bool = True  # False: free logits, state-independent selection
    layers: tuple[int, ...] = (200,)
    activation: str = "elu"
    learning_rate: float = 2e-4
    epsilon: float = 1e-3  # KL bound of the selector's categorical (total, not per dimension)
    RANGES: ClassVar[dict] = {"layers": COUNT, "learning_rate": POSITIVE, "epsilon": POSITIVE}

    def validate(self) -> None:
        _check_activation("selector", self.activation)


@dataclasses.dataclass(frozen=True)
class MPOConfig:
    """E-step and decoupled M-step. Bounds marked 'per dim' hold for each action dimension's KL
    separately, each with its own multiplier (the reference's per-dimension constraining)."""

    num_samples: int = 20  # N_s actions per state from the target mixture
    epsilon: float = 0.1  # E-step KL bound (Eq. 3)
    epsilon_mean: float = 2.5e-3  # per dim: gaussian and discrete-gaussian means
    epsilon_scale: float = 1e-6  # per dim: gaussian scale (reference epsilon_stddev)
    epsilon_discrete_scale: float = 1e-4  # per dim: discrete-gaussian scale (bins are coarse)
    epsilon_logits: float = 2.5e-3  # per dim: categorical logits
    epsilon_shape: float = 1e-3  # per dim: each kumaraswamy shape parameter
    init_temperature: float = 10.0
    init_multiplier: float = 10.0
    init_scale_multiplier: float = 1000.0  # groups named "scale"
    dual_learning_rate: float = 1e-2
    action_penalization: bool = True  # MPO's second E-step on the out-of-bounds cost (reference default)
    epsilon_penalty: float = 1e-3
    RANGES: ClassVar[dict] = {"num_samples": COUNT, "epsilon": POSITIVE, "epsilon_mean": POSITIVE,
                              "epsilon_scale": POSITIVE, "epsilon_discrete_scale": POSITIVE,
                              "epsilon_logits": POSITIVE, "epsilon_shape": POSITIVE, "init_temperature": POSITIVE,
                              "init_multiplier": POSITIVE, "init_scale_multiplier": POSITIVE,
                              "dual_learning_rate": POSITIVE, "epsilon_penalty": POSITIVE}


@dataclasses.dataclass(frozen=True)
class CriticConfig:
    layers: tuple[int, ...] = (256, 256)  # reference (512, 512, 256); smaller to fit the CPU budget
    learning_rate: float = 3e-4
    retrace_steps: int = 10  # Retrace series truncated after 10 steps (sequences of 11 states)
    retrace_lambda: float = 0.95
    discount: float = 0.99  # per agent step (one agent step = action_repeat env steps)
    RANGES: ClassVar[dict] = {"layers": COUNT, "learning_rate": POSITIVE, "retrace_steps": COUNT,
                              "retrace_lambda": Range(0, 1), "discount": Range(0, 1, low_open=True)}


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    batch_size: int = 32  # sequences per update (x T steps x N samples: sized for a 2-core CPU)
    target_update_period: int = 100  # updates between copies of policy and critic to the targets
    grad_clip: float = 40.0
    updates_per_call: int = 8  # updates scanned inside one jitted call
    steps_per_update: int = 2  # agent steps collected per learner update
    replay_capacity: int = 1_000_000  # transitions
    min_replay: int = 1000  # agent steps before learning starts
    # Learner calls by which the actor's parameters trail: 1 lets the actor step the environments
    # while a call runs (its parameters are the target policy that call began with, as distributed
    # actors see a learner's); 0 waits for every call and acts with its result.
    actor_lag: int = 1
    RANGES: ClassVar[dict] = {"batch_size": COUNT, "target_update_period": COUNT, "grad_clip": POSITIVE,
                              "updates_per_call": COUNT, "steps_per_update": COUNT, "replay_capacity": COUNT,
                              "min_replay": COUNT, "actor_lag": Range(0, 1)}


@dataclasses.dataclass(frozen=True)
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

    def validate(self) -> None:
        if self.bounded_support not in BOUNDED_SUPPORTS:
            raise ValueError(f"unknown bounded_support {self.bounded_support!r}; "
                             f"choose from {', '.join(BOUNDED_SUPPORTS)}")
        if self.credit not in CREDITS:
            raise ValueError(f"unknown credit {self.credit!r}; choose from {', '.join(CREDITS)}")
        if self.discrete_density not in DISCRETE_DENSITIES:
            raise ValueError(f"unknown discrete_density {self.discrete_density!r}; "
                             f"choose from {', '.join(DISCRETE_DENSITIES)}")
        if not self.components:
            raise ValueError("the mixture is empty: give at least one component")
        if self.policy_loss not in POLICY_LOSSES:
            raise ValueError(f"unknown policy_loss {self.policy_loss!r}; choose from {', '.join(POLICY_LOSSES)}")
        if self.policy_loss == "ddpg" and len(self.components) != 1:
            raise ValueError(f"policy_loss ddpg trains one actor, got {len(self.components)} components")
        for head in self.components:
            head.validate()
        self.selector.validate()


@dataclasses.dataclass(frozen=True)
class RunConfig:
    env: str = "dmc:cartpole-swingup"
    preset: str = "hmp-nkcd"
    seed: int = 0
    steps: int = 100_000  # environment steps, action repeat included
    action_repeat: int = 2
    eval_every: int = 10_000  # environment steps between evaluations
    eval_episodes: int = 5  # per rule: deterministic (eval_return) and sampled (eval_return_sample)
    eval_action: str = "mode"  # EVAL_ACTIONS: the deterministic action of every evaluation
    # Agent steps after which an evaluation episode ends, on an environment without a time limit
    # of its own (its episodes end only when it says so); a note says when it applies.
    eval_max_steps: int = 1000
    checkpoint_every: int = 20_000  # environment steps between checkpoints (each at the next episode end; ANYmal: at once)
    agent: AgentConfig = AgentConfig()
    out: Optional[str] = None
    log: tuple[str, ...] = ()  # sinks beside metrics.csv: "tensorboard", "wandb" (hmp/loggers.py)
    # Upper bounds: what a run on one machine can reach (10^10 env steps take a year at 300 a second);
    # action_repeat is bounded by steps (validate).
    RANGES: ClassVar[dict] = {"seed": Range(0, MAX_SEED), "steps": Range(1, 10**10), "action_repeat": COUNT,
                              "eval_every": COUNT, "eval_episodes": Range(1, 10_000), "checkpoint_every": COUNT,
                              "eval_max_steps": Range(1, 10**7)}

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
            raise ValueError(f"action_repeat must be in [1, {self.steps}] (steps: one agent step is action_repeat "
                             f"env steps), got {self.action_repeat}")
        # A Retrace sequence is retrace_steps stored agent steps; sampling starts at min_replay of them.
        learner, agent_steps = self.agent.learner, math.ceil(self.steps / self.action_repeat)
        limits = {"learner.min_replay": learner.min_replay, "learner.replay_capacity": learner.replay_capacity,
                  "the run's agent steps, steps / action_repeat": agent_steps}
        name, bound = min(limits.items(), key=lambda item: item[1])
        if self.agent.critic.retrace_steps > bound:
            raise ValueError(f"agent.critic.retrace_steps must be in [1, {bound}] (at most {name}: a Retrace "
                             f"sequence is that many stored agent steps), got {self.agent.critic.retrace_steps}")


def check_ranges(node, where: str = "") -> None:
    """Every number of the config dataclass ``node`` (nested configs, component lists and layer
    sizes included) in the Range its class declares for the field; ValueError naming the first
    that is not. A numeric field without a declared range is a KeyError: every one has one."""
    for field in dataclasses.fields(node):
        value, path = getattr(node, field.name), where + field.name
        if dataclasses.is_dataclass(value):
            check_ranges(value, path + ".")
        elif isinstance(value, tuple) and value and dataclasses.is_dataclass(value[0]):
            for i, item in enumerate(value):
                check_ranges(item, f"{path}.{i}.")
        else:
            for number in (value if isinstance(value, tuple) else (value,)):
                if isinstance(number, numbers.Real) and not isinstance(number, bool):
                    allowed = type(node).RANGES[field.name]
                    if number not in allowed:
                        kind = "an integer" if isinstance(number, numbers.Integral) else "a finite number"
                        raise ValueError(f"{path} must be {kind} {allowed}, got {value!r}")


def _check_activation(what: str, activation: str) -> None:
    if activation not in ACTIVATIONS:
        raise ValueError(f"{what}: unknown activation {activation!r}; choose from {', '.join(ACTIVATIONS)}")


# Seeds in one process (--seeds): each holds its own environments and replay buffer in this process's
# memory, and the vectorised learner's time grows linearly with them (docs/BENCHMARKS.md). More: more processes.
MAX_SEEDS = 32


def parse_seeds(spec: str) -> list[int]:
    """``"0-4"`` -> [0, 1, 2, 3, 4]; ``"0,3,7"`` -> [0, 3, 7]; ranges and lists combine: ``"0-2,9"``.
    At most MAX_SEEDS seeds, counted before any list is built (``0-10**12`` is refused at once)."""
    ranges = []
    for part in spec.split(","):
        low, dash, high = part.strip().partition("-")
        try:
            ranges.append((int(low), int(high) if dash else int(low)))
        except ValueError:
            raise ValueError(f"--seeds {spec!r}: expected ranges and numbers like 0-4 or 0,3,7") from None
    count = sum(max(0, high - low + 1) for low, high in ranges)
    if count > MAX_SEEDS:
        raise ValueError(f"--seeds {spec!r}: {count} seeds, at most {MAX_SEEDS} train in one process (each keeps "
                         "its environments and replay buffer in memory, and the learner's time grows with them); "
                         "split them over several runs")
    seeds = [seed for low, high in ranges for seed in range(low, high + 1)]
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0 or max(seeds) > MAX_SEED:
        raise ValueError(f"--seeds {spec!r}: expected distinct seeds in [0, {MAX_SEED}], at least one")
    return seeds


# ----- (de)serialisation and command-line overrides ---------------------------------------------

def to_dict(config) -> dict:
    """Plain JSON-ready data (tuples become lists)."""
    import json
    return json.loads(json.dumps(dataclasses.asdict(config)))


def from_dict(cls, data: dict):
    """Rebuild a (nested) config dataclass from plain data; unknown keys are an error."""
    return _coerce(cls, data, cls.__name__)


# Agent fields added after runs were first saved, with the value that reproduces how a run saved
# without them trained: such a run resumes (and reads back) as it ran, not under today's defaults.
_SAVED_BEFORE = {"credit": "mixture", "bounded_support": "clip"}


def from_saved(data: dict) -> RunConfig:
    """A RunConfig from a run's saved config (config.json's "run", a checkpoint's config), the
    fields it predates set as that run trained (_SAVED_BEFORE)."""
    agent = data.get("agent") if isinstance(data, dict) else None
    if isinstance(agent, dict):
        data = dict(data, agent={**{k: v for k, v in _SAVED_BEFORE.items() if k not in agent}, **agent})
    return from_dict(RunConfig, data)


def _coerce(tp, value, where: str):
    import typing
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected a mapping, got {value!r}")
        types = typing.get_type_hints(tp)
        hints = {field.name: types[field.name] for field in dataclasses.fields(tp)}  # not the RANGES
        unknown = set(value) - set(hints)
        if unknown:
            raise ValueError(f"unknown config key {where}.{sorted(unknown)[0]}")
        return tp(**{k: _coerce(hints[k], v, f"{where}.{k}") for k, v in value.items()})
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        return tuple(_coerce(args[0], v, f"{where}.{i}") for i, v in enumerate(value))
    if origin is typing.Union:  # Optional[x]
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


def parse_value(text: str):
    import ast
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


# Named sets of overrides, applied by ``profile=<name>`` among the overrides (``--set profile=paper``)
# where it stands, so later items win. "paper": the reference MPO's sizes (critic (512, 512, 256),
# batch 256), for a GPU; the defaults are sized for a 2-core CPU.
PROFILES = {"paper": ("critic.layers=[512,512,256]", "learner.batch_size=256")}


def expand_profiles(overrides: list[str]) -> list[str]:
    """The overrides with each ``profile=<name>`` replaced by that profile's items."""
    out = []
    for item in overrides:
        key, sep, name = item.partition("=")
        if key.strip() != "profile":
            out.append(item)
        elif name.strip() in PROFILES:
            out.extend(PROFILES[name.strip()])
        else:
            raise ValueError(f"unknown profile {name.strip()!r}; choose from {', '.join(PROFILES)}")
    return out


def apply_overrides(config: RunConfig, overrides: list[str]) -> RunConfig:
    """Apply ``key=value`` overrides, e.g. ``agent.critic.learning_rate=1e-4`` or
    ``components.0.sigma_ini=0.5`` (paths not found on the run resolve under ``agent``), and
    ``profile=<name>`` (PROFILES)."""
    data = to_dict(config)
    for item in expand_profiles(overrides):
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"override {item!r} is not of the form key=value")
        path = key.strip().split(".")
        if path[0] not in data:
            path = ["agent"] + path
        node = data
        for part in path[:-1]:
            if isinstance(node, list) and part.isdigit() and int(part) < len(node):
                node = node[int(part)]
            elif isinstance(node, dict) and part in node:
                node = node[part]
            else:
                raise ValueError(f"unknown config key {key.strip()}")
        last = path[-1]
        if isinstance(node, list) and last.isdigit() and int(last) < len(node):
            node[int(last)] = parse_value(text)
        elif isinstance(node, dict) and last in node:
            node[last] = parse_value(text)
        else:
            raise ValueError(f"unknown config key {key.strip()}")
    return from_dict(RunConfig, data)
