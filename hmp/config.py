"""Typed, frozen configuration of an agent and a run, and the named presets.

Where the paper is silent the values are the reference MPO defaults (../shared/REFERENCE.md §2);
each deviation says why next to the field. ``docs/CONFIG.md`` lists the choices in one place.
"""
from __future__ import annotations

import dataclasses
from typing import Optional

from hmp.heads import HEAD_KINDS

ACTIVATIONS = ("elu", "leaky_relu", "tanh", "relu")


@dataclasses.dataclass(frozen=True)
class HeadConfig:
    """One low-level component: its distribution family, hyperparameters, network and optimiser."""

    kind: str = "gaussian"  # one of HEAD_KINDS
    sigma_ini: float = 1.0  # gaussian, discrete_gaussian: initial scale
    c_ini: float = 1.0  # kumaraswamy: initial value of both shape parameters
    n_bins: int = 5  # categorical, discrete_gaussian: bins per action dimension
    layers: tuple[int, ...] = (200,)  # paper standard [200]
    activation: str = "elu"  # paper standard ELU
    learning_rate: float = 2e-4  # paper standard 2e-4

    def validate(self) -> None:
        if self.kind not in HEAD_KINDS:
            raise ValueError(f"unknown head kind {self.kind!r}; choose from {', '.join(HEAD_KINDS)}")
        if self.kind in ("gaussian", "discrete_gaussian") and not self.sigma_ini > 0:
            raise ValueError(f"{self.kind} sigma_ini must be > 0, got {self.sigma_ini}")
        if self.kind == "kumaraswamy" and not self.c_ini > 0:
            raise ValueError(f"kumaraswamy c_ini must be > 0, got {self.c_ini}")
        if self.kind in ("categorical", "discrete_gaussian") and not (
                isinstance(self.n_bins, int) and self.n_bins >= 2):
            raise ValueError(f"{self.kind} n_bins must be an integer >= 2, got {self.n_bins}")
        _check_network(f"{self.kind} head", self.layers, self.activation, self.learning_rate)


@dataclasses.dataclass(frozen=True)
class SelectorConfig:
    """The high-level selector piH(i|s)."""

    conditional: bool = True  # False: free logits, state-independent selection
    layers: tuple[int, ...] = (200,)
    activation: str = "elu"
    learning_rate: float = 2e-4
    epsilon: float = 1e-3  # KL bound of the selector's categorical (total, not per dimension)

    def validate(self) -> None:
        _check_network("selector", self.layers, self.activation, self.learning_rate)


@dataclasses.dataclass(frozen=True)
class MPOConfig:
    """E-step and decoupled M-step. Bounds marked 'per dim' are multiplied by the action dimension,
    because each group's KL is summed over dimensions."""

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
    action_penalization: bool = False  # MPO's second E-step on the out-of-bounds cost
    epsilon_penalty: float = 1e-3


@dataclasses.dataclass(frozen=True)
class CriticConfig:
    layers: tuple[int, ...] = (256, 256)  # reference (512, 512, 256); smaller to fit the CPU budget
    learning_rate: float = 3e-4
    retrace_steps: int = 10  # Retrace series truncated after 10 steps (sequences of 11 states)
    retrace_lambda: float = 0.95
    discount: float = 0.99  # per agent step (one agent step = action_repeat env steps)


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    batch_size: int = 64  # sequences per update
    target_update_period: int = 100  # updates between copies of policy and critic to the targets
    grad_clip: float = 40.0
    updates_per_call: int = 8  # updates scanned inside one jitted call
    steps_per_update: int = 2  # agent steps collected per learner update
    replay_capacity: int = 1_000_000  # transitions
    min_replay: int = 1000  # agent steps before learning starts


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    components: tuple[HeadConfig, ...] = (HeadConfig(),)
    selector: SelectorConfig = SelectorConfig()
    mpo: MPOConfig = MPOConfig()
    critic: CriticConfig = CriticConfig()
    learner: LearnerConfig = LearnerConfig()

    def validate(self) -> None:
        if not self.components:
            raise ValueError("the mixture is empty: give at least one component")
        for head in self.components:
            head.validate()
        self.selector.validate()
        if self.mpo.num_samples < 1 or self.learner.batch_size < 1 or self.critic.retrace_steps < 1:
            raise ValueError("num_samples, batch_size and retrace_steps must be >= 1")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    env: str = "dmc:cartpole-swingup"
    preset: str = "hmp-nkcd"
    seed: int = 0
    steps: int = 100_000  # environment steps, action repeat included
    action_repeat: int = 2
    eval_every: int = 10_000  # environment steps between evaluations
    eval_episodes: int = 5
    agent: AgentConfig = AgentConfig()
    out: Optional[str] = None

    def validate(self) -> None:
        self.agent.validate()
        if self.steps < 1 or self.action_repeat < 1 or self.eval_every < 1 or self.eval_episodes < 1:
            raise ValueError("steps, action_repeat, eval_every and eval_episodes must be >= 1")


def _check_network(what: str, layers, activation: str, learning_rate: float) -> None:
    if activation not in ACTIVATIONS:
        raise ValueError(f"{what}: unknown activation {activation!r}; choose from {', '.join(ACTIVATIONS)}")
    if not all(isinstance(w, int) and w > 0 for w in layers):
        raise ValueError(f"{what}: layer sizes must be positive integers, got {layers}")
    if not learning_rate > 0:
        raise ValueError(f"{what}: learning rate must be > 0, got {learning_rate}")


PRESETS: dict[str, tuple[HeadConfig, ...]] = {
    "mpo": (HeadConfig("gaussian", sigma_ini=1.0),),
    "rhpo": tuple(HeadConfig("gaussian", sigma_ini=1.0) for _ in range(4)),
    "hmp-nc": (HeadConfig("gaussian", sigma_ini=0.3), HeadConfig("categorical", n_bins=2)),
    "hmp-nkcd": (HeadConfig("gaussian", sigma_ini=1.0), HeadConfig("kumaraswamy", c_ini=1.0),
                 HeadConfig("categorical", n_bins=5), HeadConfig("discrete_gaussian", n_bins=5)),
}


def preset(name: str) -> AgentConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    return AgentConfig(components=PRESETS[name])
