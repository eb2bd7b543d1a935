"""How the agent acts: unclipped Gaussian samples (the environment and the critic clip them, replay
and every density keep them as sampled) and the evaluation rules (mode of the most probable
component, the mixture mean, a sample), each against an independent computation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import hmp.loop
from conftest import TINY
from hmp import checkpoint
from hmp.actor import Actor
from hmp.config import RunConfig
from hmp.envs import make_env
from hmp.learner import Learner
from hmp.loop import train_seed
from hmp.networks import Critic, build_networks
from hmp.overrides import apply_overrides
from hmp.presets import preset


class RecordingEnv:
    """The training environment, passed through, recording every action it is given."""

    def __init__(self, env):
        self.env, self.spec, self.actions = env, env.spec, []

    def step(self, action):
        self.actions.append(np.array(action))
        return self.env.step(action)

    def __getattr__(self, name):  # reset, get_state, set_state, close
        return getattr(self.env, name)


def test_wide_gaussian_samples_enter_replay_unclipped_and_are_scored_unclipped(tmp_path, monkeypatch):
    """mpo with sigma_ini 3: many samples fall outside [-1, 1]. Replay stores exactly what the
    actor sampled, and the behaviour log-density is the Gaussian density of that value (before
    learning starts the acting parameters are the initial ones, so it can be recomputed)."""
    config = apply_overrides(
        RunConfig(env="dmc:cartpole-swingup", preset="mpo", steps=600, agent=preset("mpo")),
        TINY + ["components.0.sigma_ini=3.0", "eval_every=100000", "eval_episodes=1"],
    )
    made = []

    def make(name, seed=0, action_repeat=1):
        env = make_env(name, seed, action_repeat)
        made.append(RecordingEnv(env) if not made else env)
        return made[-1]

    monkeypatch.setattr(hmp.loop, "make_env", make)
    train_seed(config, tmp_path / "run", progress=False)
    given = np.stack(made[0].actions)  # [T, D] what the environment wrapper was handed
    replay = checkpoint.load(tmp_path / "run").replay
    stored = replay["action"][: int(replay["size"])]
    np.testing.assert_array_equal(stored, given)
    outside = np.abs(stored) > 1.0
    assert outside.mean() > 0.4  # N(0, 3^2): P(|a| > 1) = 0.74

    env = make_env(config.env, 0, config.action_repeat)
    mixture, policy_net, critic_net = build_networks(config.agent, env.spec.action_dim)
    state = Learner(config.agent, mixture, policy_net, critic_net).init(
        jax.random.PRNGKey(config.seed), env.spec.obs_dim
    )
    n = 150  # all before learning starts (min_replay 200)
    dist = policy_net.apply(state.target_policy, jnp.asarray(replay["obs"][:n]))
    mean, scale = (np.asarray(dist["components"][0][k], np.float64) for k in ("mean", "scale"))
    want = stats.norm.logpdf(np.float64(stored[:n]), mean, scale).sum(-1)
    np.testing.assert_allclose(replay["behaviour_log_prob"][:n], want, rtol=1e-5, atol=1e-4)
    clipped = stats.norm.logpdf(np.clip(np.float64(stored[:n]), -1, 1), mean, scale).sum(-1)
    assert np.abs(replay["behaviour_log_prob"][:n] - clipped)[outside[:n].any(-1)].min() > 1e-3


def test_training_under_the_critic_behaviour_replays_the_picked_components_density(tmp_path, monkeypatch):
    """hmp-nc (a sigma-0.3 Gaussian and bang-bang) training under agent.behaviour=critic: before
    learning starts the actors act with the initial target policy and target critic, so every
    replayed step can be checked. The component that acted is the one whose mode the critic values
    highest (its action a bin value exactly when it is bang-bang), and the behaviour log-density
    is that component's own: scipy's normal density for the Gaussian, the log-softmax of the bin
    drawn for bang-bang, never the mixture's."""
    config = apply_overrides(
        RunConfig(env="dmc:cartpole-swingup", preset="hmp-nc", steps=600, agent=preset("hmp-nc")),
        TINY + ["agent.behaviour=critic", "eval_every=100000", "eval_episodes=1"],
    )
    train_seed(config, tmp_path / "run", progress=False)
    replay = checkpoint.load(tmp_path / "run").replay
    n = 150  # all before learning starts (min_replay 200)
    obs, stored = jnp.asarray(replay["obs"][:n]), np.float64(replay["action"][:n])
    env = make_env(config.env, 0, config.action_repeat)
    mixture, policy_net, critic_net = build_networks(config.agent, env.spec.action_dim)
    state = Learner(config.agent, mixture, policy_net, critic_net).init(
        jax.random.PRNGKey(config.seed), env.spec.obs_dim
    )
    actor = Actor(mixture, policy_net, critic_net)
    best, _ = critics_pick(actor, critic_net, state.target_policy, state.target_critic, obs)
    assert 0 < best.mean() < 1  # the critic picks either component, by state
    bang_bang = np.isclose(np.abs(stored), 1.0, atol=1e-6).all(-1)
    np.testing.assert_array_equal(bang_bang, best == 1)
    gaussian, categorical = policy_net.apply(state.target_policy, obs)["components"]
    mean, scale = (np.asarray(gaussian[k], np.float64) for k in ("mean", "scale"))
    logits = np.asarray(categorical["logits"], np.float64)  # [n, D, 2] over the bins -1, +1
    log_softmax = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    drawn = np.take_along_axis(log_softmax, (stored > 0).astype(int)[..., None], -1)[..., 0].sum(-1)
    want = np.where(best == 0, stats.norm.logpdf(stored, mean, scale).sum(-1), drawn)
    np.testing.assert_allclose(replay["behaviour_log_prob"][:n], want, rtol=1e-5, atol=1e-4)
    mixture_log_prob = np.asarray(mixture.log_prob(policy_net.apply(state.target_policy, obs), jnp.asarray(stored)))
    assert np.abs(mixture_log_prob - want).min() > 1e-3


def test_environment_and_critic_see_the_clipped_action():
    env_a, env_b = make_env("dmc:cheetah-run", 3, 2), make_env("dmc:cheetah-run", 3, 2)
    env_a.reset(), env_b.reset()
    rng = np.random.default_rng(0)
    for _ in range(20):
        action = rng.normal(0.0, 3.0, env_a.spec.action_dim)
        a, b = env_a.step(action), env_b.step(np.clip(action, -1.0, 1.0))
        np.testing.assert_array_equal(a.obs, b.obs)
        assert a.reward == b.reward
    critic = Critic((16, 16))
    obs, action = rng.normal(size=(32, 5)), rng.normal(0.0, 3.0, (32, 2))
    params = critic.init(jax.random.PRNGKey(1), obs, action)
    np.testing.assert_array_equal(critic.apply(params, obs, action), critic.apply(params, obs, np.clip(action, -1, 1)))
    assert np.abs(critic.apply(params, obs, action) - critic.apply(params, obs, 0.5 * action)).max() > 1e-4


# ----- evaluation rules -----------------------------------------------------------------------------


def random_policy(seed: int, scale: float = 1.0):
    """hmp-nkcd on a 2-d action, with N(0, scale^2) parameters: large enough that the selector and
    every head are far from their (near-uniform) initialisation."""
    config = preset("hmp-nkcd")
    mixture, policy_net, _ = build_networks(config, 2)
    obs = np.random.default_rng(seed).normal(size=(64, 5)).astype(np.float32)
    params = policy_net.init(jax.random.PRNGKey(seed), obs)
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(seed + 100), len(leaves))
    params = jax.tree.unflatten(tree, [scale * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves)])
    return mixture, policy_net, params, obs


def numpy_dist(policy_net, params, obs):
    dist = policy_net.apply(params, obs)
    return jax.tree.map(lambda x: np.asarray(x, np.float64), dist)


@pytest.mark.parametrize("seed", [0, 1])
def test_mode_rule_acts_with_the_mode_of_the_most_probable_component(seed):
    mixture, policy_net, params, obs = random_policy(seed)
    action, component = Actor(mixture, policy_net).make_policy("mode")(params, obs, None, 0)
    dist = numpy_dist(policy_net, params, obs)
    top = np.argmax(dist["selector"], -1)
    assert len(set(top.tolist())) > 1  # the state decides
    np.testing.assert_array_equal(component, top)
    gaussian, kumaraswamy, categorical, discrete = dist["components"]
    bins = np.linspace(-1, 1, 5)

    def kuma_mode(a, b):  # maximiser of the density on a grid of the clipped support, per element
        x = np.linspace(1e-6, 1 - 1e-6, 200_001)

        def log_f(a_, b_):
            return (a_ - 1) * np.log(x) + (b_ - 1) * np.log1p(-(x**a_))

        return np.array([2 * x[np.argmax(log_f(a_, b_))] - 1 for a_, b_ in zip(a.ravel(), b.ravel())]).reshape(a.shape)

    z = (bins - discrete["mean"][..., None]) / discrete["scale"][..., None]
    modes = [
        np.clip(gaussian["mean"], -1, 1),
        kuma_mode(kumaraswamy["a"], kumaraswamy["b"]),
        bins[np.argmax(categorical["logits"], -1)],
        bins[np.argmax(-0.5 * z**2, -1)],
    ]
    want = np.stack(modes, 1)[np.arange(len(obs)), top]  # [B, D]
    np.testing.assert_allclose(action, want, atol=2e-4)


def test_mean_rule_acts_with_the_mixture_mean():
    mixture, policy_net, params, obs = random_policy(2)
    action, component = Actor(mixture, policy_net).make_policy("mean")(params, obs, None, 0)
    dist = numpy_dist(policy_net, params, obs)
    gaussian, kumaraswamy, categorical, discrete = dist["components"]
    bins = np.linspace(-1, 1, 5)
    m, s = gaussian["mean"], gaussian["scale"]
    # E[clip(X, -1, 1)], X ~ N(m, s^2), by quadrature in numpy (independent of the closed form).
    x = np.linspace(-12, 12, 40_001)
    clipped = np.trapezoid(np.clip(m[..., None] + s[..., None] * x, -1, 1) * stats.norm.pdf(x), x, axis=-1)
    a, b = kumaraswamy["a"], kumaraswamy["b"]
    from scipy.special import beta

    kuma = 2 * b * beta(1 + 1 / a, b) - 1
    cat = (special_softmax(categorical["logits"]) * bins).sum(-1)
    z = (bins - discrete["mean"][..., None]) / discrete["scale"][..., None]
    disc = (special_softmax(-0.5 * z**2) * bins).sum(-1)
    means = np.stack([clipped, kuma, cat, disc], 1)  # [B, M, D]
    want = (np.exp(dist["selector"])[..., None] * means).sum(1)
    np.testing.assert_allclose(action, want, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(component, np.argmax(dist["selector"], -1))


def special_softmax(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def test_sample_rule_draws_a_component_from_the_selector_then_an_action_from_it():
    mixture, policy_net, params, obs = random_policy(3, scale=0.3)
    policy = Actor(mixture, policy_net).make_policy("sample")
    selector = np.exp(numpy_dist(policy_net, params, obs)["selector"])  # [B, M]
    most_even = np.argmax(selector.min(-1))
    assert selector[most_even].min() > 0.03  # every component is drawn often enough to be checked
    one = obs[most_even : most_even + 1]
    key = jax.random.PRNGKey(7)
    draws = [policy(params, one, key, t) for t in range(8000)]
    components = np.array([int(c[0]) for _, c in draws])
    actions = np.array([np.asarray(a[0]) for a, _ in draws])
    probs = np.exp(numpy_dist(policy_net, params, one)["selector"][0])
    probs = probs / probs.sum()  # float32 log-softmax: sums to 1 only to ~1e-7
    counts = np.bincount(components, minlength=4)
    assert stats.chisquare(counts, probs * len(draws)).pvalue > 1e-3, (counts, probs)
    # Draws from the categorical head lie on its five bins; the Gaussian's are continuous.
    bins = np.linspace(-1, 1, 5)
    on_bins = np.isclose(actions[..., None], bins, atol=1e-6).any(-1).all(-1)
    assert on_bins[components == 2].all() and not on_bins[components == 0].any()
    # The same key and step give the same draw; the steps give many different ones (the key is folded with t).
    np.testing.assert_array_equal(policy(params, one, key, 5)[0], draws[5][0])
    assert len({tuple(a) for a in actions[components == 0]}) == (components == 0).sum() > 100


@pytest.mark.parametrize("rule", ["mode", "median", "mean"])
def test_a_component_alone_acts_by_its_own_head_whatever_the_selector(rule):
    """``component=i``: every state acts with head i's own action by the rule (the Gaussian's clipped
    mean for mode and median, the Categorical's most probable bin, each head's expected action),
    although the selector prefers other components in most states."""
    mixture, policy_net, params, obs = random_policy(4)
    dist = numpy_dist(policy_net, params, obs)
    gaussian, _, categorical, _ = dist["components"]
    bins = np.linspace(-1, 1, 5)
    cat = {
        "mode": bins[np.argmax(categorical["logits"], -1)],
        "median": None,  # the median of a 5-bin head is checked by the mode rule's test above
        "mean": (special_softmax(categorical["logits"]) * bins).sum(-1),
    }[rule]
    actor = Actor(mixture, policy_net)
    for i, want in ((0, np.clip(gaussian["mean"], -1, 1) if rule != "mean" else None), (2, cat)):
        assert (np.argmax(dist["selector"], -1) != i).mean() > 0.3  # the selector would pick others
        action, component = actor.make_policy(rule, component=i)(params, obs, None, 0)
        np.testing.assert_array_equal(component, i)
        if want is not None:
            np.testing.assert_allclose(action, want, atol=1e-5)
        head_action = getattr(mixture.heads[i], rule)(policy_net.apply(params, obs)["components"][i])
        np.testing.assert_allclose(action, head_action, atol=1e-5)


def test_a_component_outside_the_mixture_is_refused_in_one_line(tiny_run, capsys):
    from hmp.cli import main

    assert main(["eval", str(tiny_run), "--episodes", "1", "--component", "7"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "component must be in [0," in err[0], err
    # Under the default rule (critic) a component alone acts by its mode: there is nothing to choose.
    assert main(["eval", str(tiny_run), "--episodes", "1", "--component", "0"]) == 0
    assert "component 0 (gaussian) alone, by its mode" in capsys.readouterr().out


def test_a_run_saved_before_eval_action_reads_back_by_the_mean():
    """Runs saved before the field were evaluated by the mixture's mean; today's default is critic."""
    from hmp.config import from_saved, to_dict

    data = to_dict(RunConfig())
    assert data.pop("eval_action") == "critic"
    assert from_saved(data).eval_action == "mean"
    data["eval_action"] = "mode"
    assert from_saved(data).eval_action == "mode"


@pytest.mark.parametrize("seed", [0, 1])
def test_critic_rule_acts_with_the_mode_the_critic_values_highest(seed):
    """``critic``: per state, the mode of the component whose mode the critic values highest: each
    component's own mode (the mode rule with that component alone, checked against numpy above),
    the critic applied to each one apart, the argmax taken in numpy. One observation without a
    batch axis acts as the same row of a batch."""
    mixture, policy_net, params, obs = random_policy(seed)
    critic_net = Critic((32, 32))
    critic = critic_net.init(jax.random.PRNGKey(seed + 5), obs, jnp.zeros((len(obs), 2)))
    actor = Actor(mixture, policy_net, critic_net)
    policy = actor.make_policy("critic")
    action, component = policy((params, critic), obs, None, 0)
    modes = np.stack([np.asarray(actor.make_policy("mode", component=i)(params, obs, None, 0)[0]) for i in range(4)], 1)
    q = np.stack([np.asarray(critic_net.apply(critic, obs, modes[:, i]), np.float64) for i in range(4)], 1)  # [B, M]
    best = np.argmax(q, 1)
    assert len(set(best.tolist())) > 1  # the state decides
    assert (best != np.argmax(numpy_dist(policy_net, params, obs)["selector"], -1)).mean() > 0.2  # not the selector
    np.testing.assert_array_equal(component, best)
    np.testing.assert_allclose(action, modes[np.arange(len(obs)), best], atol=1e-6)
    one_action, one_component = policy((params, critic), obs[3], None, 0)
    np.testing.assert_allclose(one_action, action[3], atol=1e-6)
    assert int(one_component) == best[3]


def critics_pick(actor, critic_net, params, critic, obs):
    """[B] index of the component whose mode the critic values highest, and the modes [B, M, D]:
    each component's mode by the mode rule with that component alone, the critic applied to each
    apart, the argmax taken in numpy."""
    M = actor.mixture.num_components
    modes = np.stack([np.asarray(actor.make_policy("mode", component=i)(params, obs, None, 0)[0]) for i in range(M)], 1)
    q = np.stack([np.asarray(critic_net.apply(critic, obs, modes[:, i]), np.float64) for i in range(M)], 1)
    return np.argmax(q, 1), modes


@pytest.mark.parametrize("seed", [1, 2])  # seeds whose critic picks both the Gaussian and the Categorical
def test_critic_behaviour_samples_the_component_the_critic_picks_and_records_its_own_density(seed):
    """behaviour=critic: in every state the component that acts is argmax_i Q(s, mode_i) (numpy
    argmax over the critic at each mode), never the selector's draw, and the log-density recorded
    for Retrace is that component's own: for the Gaussian, scipy's normal log-density at the
    unclipped sample; for the Categorical, the log-softmax of the bin drawn."""
    mixture, policy_net, params, obs = random_policy(seed, scale=0.3)  # Gaussian scales far above float32's rounding
    critic_net = Critic((32, 32))
    critic = critic_net.init(jax.random.PRNGKey(seed + 5), obs, jnp.zeros((len(obs), 2)))
    actor = Actor(mixture, policy_net, critic_net)
    act = jax.vmap(actor.make_act("critic"), in_axes=(None, 0, 0))
    best, _ = critics_pick(actor, critic_net, params, critic, obs)
    assert len(set(best.tolist())) > 1  # the state decides
    dist = numpy_dist(policy_net, params, obs)
    gaussian, _, categorical, _ = dist["components"]
    bins = np.linspace(-1, 1, 5)
    for draw in range(3):
        keys = jax.random.split(jax.random.PRNGKey(100 * seed + draw), len(obs))
        action, log_prob, component = (np.asarray(x, np.float64) for x in act((params, critic), obs, keys))
        np.testing.assert_array_equal(component, best)
        g = best == 0
        want = stats.norm.logpdf(action[g], gaussian["mean"][g], gaussian["scale"][g]).sum(-1)
        np.testing.assert_allclose(log_prob[g], want, rtol=1e-4, atol=1e-3)
        c = np.flatnonzero(best == 2)
        index = np.argmin(np.abs(action[c][..., None] - bins), -1)  # [C, D] the bin drawn
        np.testing.assert_allclose(action[c], bins[index], atol=1e-6)
        logits = categorical["logits"][c] - np.log(np.exp(categorical["logits"][c]).sum(-1, keepdims=True))
        want = np.take_along_axis(logits, index[..., None], -1)[..., 0].sum(-1)
        np.testing.assert_allclose(log_prob[c], want, rtol=1e-4, atol=1e-4)
        # Not the mixture's density, which the selector's draw would record.
        mixture_log_prob = np.asarray(jax.vmap(mixture.log_prob)(policy_net.apply(params, obs), jnp.asarray(action)))
        assert np.abs(mixture_log_prob - log_prob).max() > 0.1
    assert g.any() and len(c)


def test_critic_behaviour_draws_from_the_picked_component_as_its_head_does():
    """Monte-Carlo: 4000 behaviour steps in one state where the critic picks the Gaussian have the
    Gaussian's mean and scale (sampled unclipped); the component never changes with the key."""
    mixture, policy_net, params, obs = random_policy(3, scale=0.3)
    critic_net = Critic((32, 32))
    critic = critic_net.init(jax.random.PRNGKey(8), obs, jnp.zeros((len(obs), 2)))
    actor = Actor(mixture, policy_net, critic_net)
    best, _ = critics_pick(actor, critic_net, params, critic, obs)
    scale = numpy_dist(policy_net, params, obs)["components"][0]["scale"].min(-1)
    states = np.flatnonzero((best == 0) & (scale > 0.01))
    assert len(states), best
    state = obs[states[0]]
    act = jax.vmap(actor.make_act("critic"), in_axes=(None, None, 0))
    action, _, component = act((params, critic), state, jax.random.split(jax.random.PRNGKey(1), 4000))
    assert (np.asarray(component) == 0).all()
    gaussian = numpy_dist(policy_net, params, state[None])["components"][0]
    action = np.asarray(action, np.float64)
    assert (np.abs(action.mean(0) - gaussian["mean"][0]) < 4 * gaussian["scale"][0] / np.sqrt(4000)).all()
    np.testing.assert_allclose(action.std(0), gaussian["scale"][0], rtol=0.05)


def test_critic_behaviour_of_one_component_acts_as_the_selector_does():
    """With one component the critic's pick is that component: the same actions, densities and
    component from the same keys as behaviour "selector" (so mpo and ddpg runs do not change)."""
    config = preset("mpo")
    mixture, policy_net, critic_net = build_networks(config, 3)
    obs = np.random.default_rng(0).normal(size=(16, 5)).astype(np.float32)
    params = policy_net.init(jax.random.PRNGKey(0), obs)
    critic = critic_net.init(jax.random.PRNGKey(1), obs, jnp.zeros((16, 3)))
    actor = Actor(mixture, policy_net, critic_net)
    keys = jax.random.split(jax.random.PRNGKey(2), 16)
    by_critic = jax.vmap(actor.make_act("critic"), in_axes=(None, 0, 0))((params, critic), obs, keys)
    by_selector = jax.vmap(actor.make_act("selector"), in_axes=(None, 0, 0))(params, obs, keys)
    for a, b in zip(by_critic, by_selector):
        np.testing.assert_array_equal(a, b)


def test_behaviour_is_checked():
    mixture, policy_net, _, _ = random_policy(0)
    with pytest.raises(ValueError, match="needs the critic"):
        Actor(mixture, policy_net).make_act("critic")
    with pytest.raises(ValueError, match="unknown behaviour 'greedy'; choose from selector, critic"):
        Actor(mixture, policy_net, Critic((8,))).make_act("greedy")


def test_critic_rule_needs_the_critic_and_no_component():
    mixture, policy_net, _, _ = random_policy(0)
    with pytest.raises(ValueError, match="needs the critic, and no component"):
        Actor(mixture, policy_net).make_policy("critic")
    with pytest.raises(ValueError, match="needs the critic, and no component"):
        Actor(mixture, policy_net, Critic((8,))).make_policy("critic", component=0)


def test_training_evaluates_the_critic_rule_with_the_target_critic(tmp_path, monkeypatch):
    """eval_action=critic: every evaluation's deterministic episodes act with the target policy and
    the target critic together (the last evaluation's: the parameters saved at the end), the
    sampled episodes with the policy alone."""
    from hmp import run_dir
    from hmp.cli import main

    calls, real = [], hmp.loop.run_episodes

    def spy(env, policy, params, *args, **kwargs):
        calls.append(params)
        return real(env, policy, params, *args, **kwargs)

    monkeypatch.setattr(hmp.loop, "run_episodes", spy)
    run = tmp_path / "run"
    args = ["train", "--env", "dmc:cartpole-swingup", "--steps", "1200", "--out", str(run), "--no-progress"]
    for item in TINY + ["eval_every=1200", "eval_episodes=1", "eval_action=critic"]:
        args += ["--set", item]
    assert main(args) == 0
    assert len(calls) == 4  # at 0 and 1200 env steps: deterministic, then sampled
    (policy, critic), sampled = calls[-2], calls[-1]
    saved = run_dir.load_params(run)
    for got, want in ((policy, saved["policy"]), (critic, saved["critic"]), (sampled, saved["policy"])):
        got, want = jax.tree.leaves(got), jax.tree.leaves(want)
        assert len(got) == len(want) and all(np.array_equal(a, b) for a, b in zip(got, want))
    row = list(csv_rows(run))[-1]
    assert abs(sum(float(row[f"eval_usage_{i}"]) for i in range(4)) - 1.0) < 1e-6


def csv_rows(run):
    import csv

    return csv.DictReader(open(run / "metrics.csv"))
