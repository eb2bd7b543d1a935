"""Random mixtures (hmp-random) and the named experiments: their variants and trials."""

import dataclasses
import json
import re

import jax
import numpy as np
import pytest

from hmp import experiments, random_mixture
from hmp.activations import ACTIVATIONS
from hmp.config import AgentConfig, HeadConfig, RunConfig, from_dict, to_dict
from hmp.learner import Learner
from hmp.networks import build_networks
from hmp.overrides import apply_overrides
from hmp.presets import preset

# ----- random mixtures --------------------------------------------------------------------------


def test_sampler_is_deterministic_per_seed_and_seeds_differ():
    assert random_mixture.sample_components(7) == random_mixture.sample_components(7)
    assert len(random_mixture.sample_components(7)) == 10
    assert len({random_mixture.sample_components(s, k=3) for s in range(5)}) == 5


def test_sampled_components_cover_the_space_and_validate():
    heads = [h for s in range(10) for h in random_mixture.sample_components(s)]
    assert {h.kind for h in heads} == set(random_mixture.KINDS)
    assert {h.activation for h in heads} == set(ACTIVATIONS)
    assert {h.layers for h in heads} == set(random_mixture.LAYERS)
    default = HeadConfig()
    for h in heads:
        h.validate()
        assert h.learning_rate == default.learning_rate
        scaled = h.kind in ("gaussian", "discrete_gaussian")
        binned = h.kind in ("categorical", "discrete_gaussian")
        low, high = random_mixture.SIGMA_RANGE
        assert low <= h.sigma_ini <= high if scaled else h.sigma_ini == default.sigma_ini
        low, high = random_mixture.C_RANGE
        assert low <= h.c_ini <= high if h.kind == "kumaraswamy" else h.c_ini == default.c_ini
        assert h.n_bins in random_mixture.N_BINS if binned else h.n_bins == default.n_bins


def test_random_preset_round_trips_through_config_json():
    config = RunConfig(preset="hmp-random:seed=4", agent=preset("hmp-random:seed=4"))
    assert from_dict(RunConfig, json.loads(json.dumps(to_dict(config)))) == config
    assert apply_overrides(config, []) == config


def test_random_preset_names():
    assert preset("hmp-random:seed=3,k=5").components == random_mixture.sample_components(3, 5)
    assert preset("hmp-random: k = 5 , seed = 3").components == random_mixture.sample_components(3, 5)
    assert preset("hmp-random").components == random_mixture.sample_components(0, 10)
    assert preset("hmp-random:k=4").components == random_mixture.sample_components(0, 4)


@pytest.mark.parametrize(
    "name, message",
    [
        ("hmp-random:", "options must be seed=INT,k=INT"),
        ("hmp-random:seed=3,", "options must be seed=INT,k=INT"),
        ("hmp-random:seed", "options must be seed=INT,k=INT"),
        ("hmp-random:bins=3", "options must be seed=INT,k=INT"),
        ("hmp-random:seed=-1", "options must be seed=INT,k=INT"),
        ("hmp-random:seed=1.5", "options must be seed=INT,k=INT"),
        ("hmp-random:seed=1,seed=2", "each at most once"),
        ("hmp-random:k=0", "k must be an integer >= 1"),
        ("hmp-randomx", "unknown preset"),
        ("mpo:seed=1", "unknown preset"),
    ],
)
def test_malformed_random_preset_names_raise(name, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        preset(name)


def test_learner_initialises_on_a_random_mixture():
    agent = preset("hmp-random:seed=1,k=5")
    assert {h.kind for h in agent.components} == set(random_mixture.KINDS)
    mixture, policy_net, critic_net = build_networks(agent, 2)
    state = Learner(agent, mixture, policy_net, critic_net).init(jax.random.PRNGKey(0), 3)
    assert set(state.policy["params"]) == {"selector"} | {f"component_{i}" for i in range(5)}
    params = policy_net.apply(state.policy, np.ones((64, 3), np.float32))
    action, component = mixture.sample(jax.random.PRNGKey(1), params)
    assert action.shape == (64, 2) and np.isfinite(action).all()
    assert set(np.asarray(component)) <= set(range(5))
    bounded = np.array([agent.components[c].kind != "gaussian" for c in np.asarray(component)])
    assert np.all(np.abs(np.asarray(action)[bounded]) <= 1.0)  # only Gaussian samples are unbounded


def test_distractors_start_as_documented():
    """Random corners, wide noise that the environment clips to the bounds and the zero action (and
    they are frozen: learning rate 1e-7)."""
    agent = AgentConfig(components=experiments.DISTRACTORS)
    mixture, policy_net, _ = build_networks(agent, 3)
    params = policy_net.apply(
        policy_net.init(jax.random.PRNGKey(0), np.zeros((1, 4))), jax.random.normal(jax.random.PRNGKey(1), (500, 4))
    )
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    corners, noise, zero = (np.asarray(h.sample(k, p)) for h, k, p in zip(mixture.heads, keys, params["components"]))
    assert set(np.unique(corners)) == {-1.0, 1.0} and abs(corners.mean()) < 0.1
    assert 0.65 < np.mean(np.abs(noise) > 1.0) < 0.85  # P(|N(0, 3^2)| > 1) = 0.74: executed at a bound
    assert np.all(zero == 0.0)
    assert all(h.learning_rate <= 1e-7 for h in experiments.DISTRACTORS)


# ----- experiments ------------------------------------------------------------------------------


def _buildable(experiment):
    """All variants but ddpg, whose preset may not exist yet (its builder is lazy for that reason)."""
    return [name for name in experiment.variants if name != "ddpg"]


@pytest.mark.parametrize("name", list(experiments.EXPERIMENTS))
def test_every_experiment_expands_into_valid_trials(name):
    experiment = experiments.get(name)
    variants = _buildable(experiment)
    tasks = ["dmc:cartpole-swingup", "gym:HalfCheetah-v5"]
    trials = experiment.trials(
        tasks,
        seeds=[0, 2],
        steps=1500,
        variants=variants,
        overrides=["critic.learning_rate=1e-4", "agent.selector.epsilon=0.01"],
    )
    assert len(trials) == len(tasks) * len(variants)
    assert len({t.relative_dir for t in trials}) == len(trials)
    assert [(t.task, t.variant) for t in trials] == [(task, v) for task in tasks for v in variants]
    for trial in trials:
        assert re.fullmatch(r"[A-Za-z0-9._-]+/[A-Za-z0-9._-]+", trial.relative_dir)
        assert trial.experiment == name and trial.seeds == (0, 2)
        config = trial.config
        assert (config.env, config.preset, config.seed, config.steps) == (trial.task, trial.variant, 0, 1500)
        assert config.agent.critic.learning_rate == 1e-4 and config.agent.selector.epsilon == 0.01
        assert config.agent.components == experiment.agent(trial.variant).components


def test_every_comparison_has_a_mixture_rhpo_and_single_components():
    for experiment in experiments.EXPERIMENTS.values():
        agents = [experiment.agent(v) for v in _buildable(experiment)]
        assert len(agents) >= 2
        assert any(len(a.components) > 1 for a in agents), experiment.name
    for name in ("nc", "nkcd", "sigma", "layers", "activations", "learning_rates", "random", "unconditional"):
        assert experiments.get(name).agent("rhpo") == preset("rhpo")


@pytest.mark.parametrize(
    "name, field, values",
    [
        ("sigma", "sigma_ini", (0.3, 1.0, 3.0)),
        ("layers", "layers", ((20,), (200,), (200, 200))),
        ("activations", "activation", ("elu", "leaky_relu", "tanh")),
        ("learning_rates", "learning_rate", (2e-5, 2e-4, 2e-3)),
    ],
)
def test_hyperparameter_variations_differ_in_one_field(name, field, values):
    experiment = experiments.get(name)
    mixture = experiment.agent("hmp").components
    assert tuple(getattr(h, field) for h in mixture) == values
    singles = [experiment.agent(v).components for v in experiment.variants if v not in ("hmp", "rhpo", "lr-pair")]
    assert [c for (c,) in singles] == list(mixture)
    standard = HeadConfig()
    for head in mixture:  # everything else at the MPO standard
        assert {k: v for k, v in vars(head).items() if k != field} == {
            k: v for k, v in vars(standard).items() if k != field
        }


def test_learning_rate_pair_is_the_slowest_with_the_fastest_standard_gaussian():
    pair = experiments.get("learning_rates").agent("lr-pair").components
    assert [h.learning_rate for h in pair] == [2e-5, 2e-3]
    assert [dataclasses.replace(h, learning_rate=HeadConfig().learning_rate) for h in pair] == [HeadConfig()] * 2


def test_mixture_experiments_hold_the_papers_components():
    nc = experiments.get("nc")
    assert nc.agent("hmp-nc") == preset("hmp-nc")
    assert [(h.kind, h.n_bins) for h in nc.agent("hmp-cc").components] == [("categorical", 9), ("categorical", 2)]
    nkcd = experiments.get("nkcd")
    assert nkcd.agent("hmp-nkcd") == preset("hmp-nkcd")
    assert [nkcd.agent(h.kind).components for h in preset("hmp-nkcd").components] == [
        (h,) for h in preset("hmp-nkcd").components
    ]
    assert callable(nkcd.variants["ddpg"])  # resolved only when a trial asks for it
    random = experiments.get("random")
    assert [random.agent(f"random-s{s}") for s in range(10)] == [preset(f"hmp-random:seed={s}") for s in range(10)]
    unconditional = experiments.get("unconditional").agent("hmp-nkcd-unconditional")
    assert not unconditional.selector.conditional
    assert unconditional.components == preset("hmp-nkcd").components
    distracted = experiments.get("distractors").agent("hmp-nkcd-distractors")
    assert distracted.components == preset("hmp-nkcd").components + experiments.DISTRACTORS


def test_trials_default_to_every_variant():
    experiment = experiments.get("smoke")
    assert [t.variant for t in experiment.trials("dmc:cartpole-swingup", [1], 1000)] == list(experiment.variants)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(tasks=[]), "at least one of the tasks"),
        (dict(seeds=[]), "at least one of the seeds"),
        (dict(seeds=[0, 0]), "seeds repeat"),
        (dict(seeds=[-1]), "seeds must be integers >= 0"),
        (dict(tasks=["dmc:cartpole-swingup", "dmc:cartpole-swingup"]), "tasks repeat"),
        (dict(variants=["mpo", "nope"]), "unknown variant 'nope'"),
        (dict(steps=0), "steps"),
        (dict(steps=1.5), "expected an integer"),
        (dict(overrides=["seed=3"]), "seed is set by the experiment"),
        (dict(overrides=["critic.nope=1"]), "unknown config key"),
        (
            dict(overrides=["components.0.sigma_ini=0"]),
            "agent.components.0.sigma_ini must be a finite number > 0, got 0.0",
        ),
    ],
)
def test_bad_trial_arguments_raise(kwargs, message):
    arguments = dict(tasks=["dmc:cartpole-swingup"], seeds=[0], steps=1000) | kwargs
    with pytest.raises(ValueError, match=re.escape(message)):
        experiments.get("smoke").trials(**arguments)


def test_unknown_experiment_suggests_a_close_name():
    with pytest.raises(ValueError, match="unknown experiment 'sigmaa'; did you mean sigma\\?"):
        experiments.get("sigmaa")
    with pytest.raises(ValueError, match="choose from nc, nkcd"):
        experiments.get("zzz")


def test_describe_lists_every_experiment_and_variant():
    text = experiments.describe()
    for experiment in experiments.EXPERIMENTS.values():
        assert f"{experiment.name}: {experiment.description}\n    {', '.join(experiment.variants)}" in text


def test_paper_profile_sets_the_reference_sizes_and_later_overrides_win(capsys):
    config = apply_overrides(RunConfig(agent=preset("hmp-nkcd")), ["profile=paper"])
    assert config.agent.critic.layers == (512, 512, 256) and config.agent.learner.batch_size == 256
    assert config.agent.components == preset("hmp-nkcd").components  # nothing else changes
    later = apply_overrides(RunConfig(agent=preset("hmp-nkcd")), ["profile=paper", "learner.batch_size=64"])
    assert later.agent.learner.batch_size == 64 and later.agent.critic.layers == (512, 512, 256)
    from hmp.cli import main

    assert main(["train", "--env", "dmc:cartpole-swingup", "--set", "profile=cpu", "--steps", "10"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == "hmp: error: unknown profile 'cpu'; choose from paper"
