"""Named experiments of the paper's Section 5: which agents to compare, expanded into trials.

An experiment is an ordered set of variants, each a complete AgentConfig (or a zero-argument
builder, resolved only when a trial needs it). ``Experiment.trials`` expands it over tasks into
one Trial per (task, variant); a trial's seeds train together, vectorised in one process
(``hmp train --config FILE --seeds 0-2 --out DIR`` writes DIR/seed_<s>/).

The comparisons follow the paper: a diverse mixture against the homogeneous RHPO-type mixture
with MPO parameters (four standard Gaussians: the same capacity without the diversity) and
against each of its components alone.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Callable, Mapping, Sequence

from hmp.config import AgentConfig, CriticConfig, HeadConfig, LearnerConfig, MPOConfig, RunConfig, SelectorConfig
from hmp.overrides import apply_overrides
from hmp.presets import PRESETS, preset
from hmp.run_dir import slug

Variant = AgentConfig | Callable[[], AgentConfig]
_TRIAL_FIELDS = ("env", "preset", "seed", "steps", "out")  # set by trials(), so not overridable


@dataclasses.dataclass(frozen=True)
class Trial:
    """One variant on one task; its seeds train together and ``config`` carries the first one."""

    experiment: str
    task: str
    variant: str
    seeds: tuple[int, ...]
    config: RunConfig

    @property
    def relative_dir(self) -> str:
        """``<task>/<variant>`` with every character outside [A-Za-z0-9._-] made a '-'."""
        return f"{slug(self.task)}/{slug(self.variant)}"


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    description: str
    variants: Mapping[str, Variant]

    def agent(self, variant: str) -> AgentConfig:
        if variant not in self.variants:
            raise ValueError(
                f"experiment {self.name}: unknown variant {variant!r}; choose from {', '.join(self.variants)}"
            )
        entry = self.variants[variant]
        return entry if isinstance(entry, AgentConfig) else entry()

    def trials(
        self,
        tasks: str | Sequence[str],
        seeds: Sequence[int],
        steps: int,
        overrides: Sequence[str] = (),
        variants: Sequence[str] | None = None,
    ) -> list[Trial]:
        """One validated Trial per (task, variant), tasks outer; ``variants`` picks a subset.

        ``overrides`` are ``key=value`` strings (overrides.apply_overrides) applied to every trial;
        the fields trials() sets itself (env, preset, seed, steps, out) are refused.
        """
        tasks = (tasks,) if isinstance(tasks, str) else tuple(tasks)
        seeds = tuple(seeds)
        names = tuple(self.variants if variants is None else variants)
        _check_distinct("tasks", tasks)
        _check_distinct("seeds", seeds)
        _check_distinct("variants", names)
        if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds):
            raise ValueError(f"seeds must be integers >= 0, got {seeds}")
        for item in overrides:
            key = item.partition("=")[0].strip()
            if key in _TRIAL_FIELDS:
                raise ValueError(f"override {item!r}: {key} is set by the experiment, not by an override")
        agents = {name: self.agent(name) for name in names}
        trials = []
        for task in tasks:
            for name, agent in agents.items():
                config = RunConfig(env=task, preset=name, seed=seeds[0], steps=steps, agent=agent)
                config = apply_overrides(config, list(overrides))
                config.validate()
                trials.append(Trial(self.name, task, name, seeds, config))
        return trials


def _check_distinct(what: str, items: tuple) -> None:
    if not items:
        raise ValueError(f"give at least one of the {what}")
    if len(set(items)) < len(items):
        raise ValueError(f"{what} repeat: {', '.join(map(str, items))}")


# ----- building blocks --------------------------------------------------------------------------


def _agent(*components: HeadConfig) -> AgentConfig:
    return AgentConfig(components=components)


def _alone(heads: Mapping[str, HeadConfig]) -> dict[str, AgentConfig]:
    return {name: _agent(head) for name, head in heads.items()}


def _variation(field: str, values: Sequence, label: Callable[[object], str]) -> dict[str, AgentConfig]:
    """Section 5.3: standard MPO Gaussians differing in one field; their mixture, RHPO, each alone."""
    heads = {label(v): dataclasses.replace(HeadConfig(), **{field: v}) for v in values}
    return {"hmp": _agent(*heads.values()), "rhpo": preset("rhpo"), **_alone(heads)}


def _tiny(*components: HeadConfig) -> AgentConfig:
    """Small networks and batches (like tests/conftest.py TINY): a sweep that runs in seconds."""
    return AgentConfig(
        components=tuple(dataclasses.replace(h, layers=(16,)) for h in components),
        selector=SelectorConfig(layers=(16,)),
        critic=CriticConfig(layers=(32, 32)),
        mpo=MPOConfig(num_samples=4),
        learner=LearnerConfig(batch_size=8, min_replay=200, updates_per_call=4),
    )


_NKCD = preset("hmp-nkcd")
_NARROW, _BANG_BANG, _FINE_BINS = (
    HeadConfig("gaussian", sigma_ini=0.3),
    HeadConfig("categorical", n_bins=2),
    HeadConfig("categorical", n_bins=9),
)

# Poor by construction: the three are frozen at their initial distribution (Adam moves a weight by
# about the learning rate per update, so 1e-7 changes nothing over a run) and each fails differently.
DISTRACTORS = (
    # uniform over the corners {-1, 1}^D: random bang-bang, whatever the state
    HeadConfig("categorical", n_bins=2, learning_rate=1e-7),
    # zero-mean noise with sigma 3, which the environment mostly clips to the bounds: random, near bang-bang
    HeadConfig("gaussian", sigma_ini=3.0, learning_rate=1e-7),
    # mean 0 and scale 0.1 over the bins {-1, -0.5, 0, 0.5, 1}: the zero action, i.e. doing nothing
    HeadConfig("discrete_gaussian", n_bins=5, sigma_ini=0.1, learning_rate=1e-7),
)

# A component that cannot learn (Adam moves a weight by about the learning rate per update, so 1e-12
# changes nothing over a run), left at its initial distribution: uniform on [-1, 1]^D for the
# Kumaraswamy, uniform over five bins for the categorical.
_FROZEN_KUMARASWAMY = HeadConfig("kumaraswamy", c_ini=1.0, learning_rate=1e-12)
_FROZEN_CATEGORICAL = HeadConfig("categorical", n_bins=5, learning_rate=1e-12)


def _with_samples(agent: AgentConfig, num_samples: int) -> AgentConfig:
    return dataclasses.replace(agent, mpo=dataclasses.replace(agent.mpo, num_samples=num_samples))


def _credit(agent: AgentConfig, credit: str, support: str = "exact") -> AgentConfig:
    return dataclasses.replace(agent, credit=credit, bounded_support=support, selector_target="samples")


def _with_selector_epsilon(agent: AgentConfig, epsilon: float) -> AgentConfig:
    """The selector's mode target with a temperature of its own (MPOConfig.epsilon_selector_target)."""
    return dataclasses.replace(agent, mpo=dataclasses.replace(agent.mpo, epsilon_selector_target=epsilon))


def _by_samples(agent: AgentConfig) -> AgentConfig:
    """The selector scored over each component's own samples, not at its mode (AgentConfig.selector_target)."""
    return dataclasses.replace(agent, selector_target="samples")


def _acting_by(behaviour: str, agent: AgentConfig) -> AgentConfig:
    """Training episodes choose the component that acts by ``behaviour`` (AgentConfig.behaviour):
    "critic", the critic's pick (the default), or "selector", a draw from the selector."""
    return dataclasses.replace(agent, behaviour=behaviour)


_EXPERIMENTS = (
    Experiment(
        "nc",
        "Section 5.2, Figure 3: a narrow Gaussian (sigma 0.3) with a bang-bang categorical "
        "(2 bins) (hmp-nc-samples: its selector scored over the components' samples), and the "
        "Gaussian replaced by a fine categorical (9 bins)",
        {
            "hmp-nc": _agent(_NARROW, _BANG_BANG),
            "hmp-nc-samples": _by_samples(_agent(_NARROW, _BANG_BANG)),
            "hmp-cc": _agent(_FINE_BINS, _BANG_BANG),
            "rhpo": preset("rhpo"),
            **_alone({"gaussian-0.3": _NARROW, "categorical-2": _BANG_BANG, "categorical-9": _FINE_BINS}),
        },
    ),
    Experiment(
        "nkcd",
        "Section 5.2, Figure 4: Gaussian, Kumaraswamy, Categorical and Discrete Gaussian, their mixture, RHPO and DDPG",
        {
            "hmp-nkcd": _NKCD,
            "rhpo": preset("rhpo"),
            "ddpg": lambda: preset("ddpg"),
            **_alone({head.kind: head for head in PRESETS["hmp-nkcd"]}),
        },
    ),
    Experiment(
        "random",
        "Section 5.2, Figure 5: ten mixtures of 10 random components (hmp-random:seed=0..9) against RHPO",
        {**{f"random-s{s}": preset(f"hmp-random:seed={s}") for s in range(10)}, "rhpo": preset("rhpo")},
    ),
    Experiment(
        "sigma",
        "Section 5.3, Figure 7 row 1: Gaussian initial scale sigma_ini in {0.3, 1, 3}",
        _variation("sigma_ini", (0.3, 1.0, 3.0), lambda v: f"sigma-{v}"),
    ),
    Experiment(
        "layers",
        "Section 5.3, Figure 7 row 2: policy layers [20], [200], [200, 200]",
        _variation("layers", ((20,), (200,), (200, 200)), lambda v: "layers-" + "x".join(map(str, v))),
    ),
    Experiment(
        "activations",
        "Section 5.3, Figure 7 row 3: policy activations ELU, Leaky ReLU, tanh",
        _variation("activation", ("elu", "leaky_relu", "tanh"), str),
    ),
    Experiment(
        "learning_rates",
        "Section 5.3, Figure 7 row 4: policy learning rates 2 x {1e-5, 1e-4, 1e-3}, and the pair of the slowest "
        "with the fastest (lr-pair: the fast component should lift the slow one)",
        _variation("learning_rate", (2e-5, 2e-4, 2e-3), lambda v: f"lr-{v:g}")
        | {"lr-pair": _agent(HeadConfig(learning_rate=2e-5), HeadConfig(learning_rate=2e-3))},
    ),
    Experiment(
        "unconditional",
        "beyond the paper: hmp-nkcd with a state-independent selector (free logits) "
        "against the state-conditional one, and RHPO",
        {
            "hmp-nkcd": _NKCD,
            "hmp-nkcd-unconditional": dataclasses.replace(
                _NKCD, selector=dataclasses.replace(_NKCD.selector, conditional=False)
            ),
            "rhpo": preset("rhpo"),
        },
    ),
    Experiment(
        "distractors",
        "beyond the paper: hmp-nkcd with and without three frozen, useless components "
        "(experiments.DISTRACTORS): the selector has to learn to ignore them",
        {
            "hmp-nkcd": _NKCD,
            "hmp-nkcd-distractors": dataclasses.replace(_NKCD, components=_NKCD.components + DISTRACTORS),
        },
    ),
    Experiment(
        "guard",
        "a standard Gaussian beside a component that cannot learn (frozen at its initial, "
        "uniform distribution): the mixture should learn as the Gaussian alone (mpo) does; "
        "under each credit assignment, with the selector scored over the components' samples "
        "(-samples), and so with 20 E-step samples per component (-samples-n40), and with the "
        "training episodes acting by the critic's pick of component (-critic-acts, the default named) or by "
        "a draw from the selector (-selector-acts, the paper's) (docs/ALGORITHM.md)",
        {
            "guard-kumaraswamy": _agent(HeadConfig(), _FROZEN_KUMARASWAMY),
            "guard-categorical": _agent(HeadConfig(), _FROZEN_CATEGORICAL),
            "guard-kumaraswamy-mixture": _credit(_agent(HeadConfig(), _FROZEN_KUMARASWAMY), "mixture"),
            "guard-kumaraswamy-clip": _credit(_agent(HeadConfig(), _FROZEN_KUMARASWAMY), "mixture", "clip"),
            # The selector scored over each component's samples; and so with as many E-step
            # samples per component (20) as MPO alone takes (docs/results/credit/).
            "guard-kumaraswamy-samples": _by_samples(_agent(HeadConfig(), _FROZEN_KUMARASWAMY)),
            "guard-kumaraswamy-samples-n40": _with_samples(_by_samples(_agent(HeadConfig(), _FROZEN_KUMARASWAMY)), 40),
            # The training episodes act by the critic's pick of component (-critic-acts, the
            # default named), or by a draw from the selector (-selector-acts, the paper's).
            "guard-kumaraswamy-critic-acts": _acting_by("critic", _agent(HeadConfig(), _FROZEN_KUMARASWAMY)),
            "guard-categorical-critic-acts": _acting_by("critic", _agent(HeadConfig(), _FROZEN_CATEGORICAL)),
            "guard-kumaraswamy-selector-acts": _acting_by("selector", _agent(HeadConfig(), _FROZEN_KUMARASWAMY)),
            "guard-categorical-selector-acts": _acting_by("selector", _agent(HeadConfig(), _FROZEN_CATEGORICAL)),
            "mpo": preset("mpo"),
        },
    ),
    Experiment(
        "credit",
        "hmp-nkcd under each credit assignment: per component (the default), per component with "
        "the selector scoring each component over its samples (hmp-nkcd-samples), by posterior "
        "share of mixture samples (paper Eq. 8), Eq. 8 with every action clipped into "
        "the Kumaraswamy's support, and the default with 20 E-step samples per component "
        "(hmp-nkcd-n80), as many as MPO alone draws; and MPO alone with the 5 E-step samples each "
        "hmp-nkcd component draws (mpo-n5), and with 10 (mpo-n10); and the default with the "
        "selector's target at a temperature of its own, its KL from the selector held to 0.1 "
        "(hmp-nkcd-sel01); and RHPO (four Gaussians) under the same credit, with 5 E-step samples per "
        "component and with 20 (rhpo, rhpo-n80): the cost of a mixture with no difference of kind; and "
        "the default with its training episodes acting by the critic's pick of component (hmp-nkcd-critic-acts, "
        "the default named) or by a draw from the selector (hmp-nkcd-selector-acts, the paper's)",
        {
            "hmp-nkcd": _NKCD,
            "hmp-nkcd-samples": _by_samples(_NKCD),
            "hmp-nkcd-mixture": _credit(_NKCD, "mixture"),
            "hmp-nkcd-clip": _credit(_NKCD, "mixture", "clip"),
            "hmp-nkcd-n80": _with_samples(_NKCD, 80),
            "mpo-n5": _with_samples(preset("mpo"), 5),
            "mpo-n10": _with_samples(preset("mpo"), 10),
            "hmp-nkcd-sel01": _with_selector_epsilon(_NKCD, 0.1),
            "rhpo": preset("rhpo"),
            "rhpo-n80": _with_samples(preset("rhpo"), 80),
            "hmp-nkcd-critic-acts": _acting_by("critic", _NKCD),
            "hmp-nkcd-selector-acts": _acting_by("selector", _NKCD),
        },
    ),
    Experiment(
        "smoke",
        "mpo and hmp-nc with tiny networks and batches: tries a sweep in seconds",
        {"mpo": _tiny(*PRESETS["mpo"]), "hmp-nc": _tiny(*PRESETS["hmp-nc"])},
    ),
)
EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in _EXPERIMENTS}


def get(name: str) -> Experiment:
    if name not in EXPERIMENTS:
        close = difflib.get_close_matches(name, EXPERIMENTS, n=1)
        hint = f"did you mean {close[0]}? " if close else ""
        raise ValueError(f"unknown experiment {name!r}; {hint}choose from {', '.join(EXPERIMENTS)}")
    return EXPERIMENTS[name]


def describe() -> str:
    """Each experiment's name and description, then its variants (for ``hmp experiments``)."""
    return "\n".join(f"{e.name}: {e.description}\n    {', '.join(e.variants)}" for e in _EXPERIMENTS)
