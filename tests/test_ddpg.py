"""DDPG in the framework: the deterministic head against numpy/scipy, and the learner's DDPG loss
(critic trained exactly as for MPO, actor pushed up the critic)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from conftest import TINY, uniform_replay
from hmp.config import RunConfig
from hmp.envs import make_env
from hmp.heads import make_head
from hmp.learner import Learner
from hmp.networks import build_networks
from hmp.overrides import apply_overrides
from hmp.presets import preset


@pytest.mark.parametrize("seed", [0, 1])
def test_deterministic_head_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    sigma, dim = float(rng.uniform(0.05, 0.5)), 3
    head = make_head("deterministic", dim, sigma_ini=sigma)
    raw, raw_q = rng.normal(size=(2, 6, dim)).astype(np.float32) * 2
    p, q = head.params(jnp.asarray(raw)), head.params(jnp.asarray(raw_q))
    mu = np.tanh(raw)
    np.testing.assert_allclose(p["mean"], mu, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(head.mean(p), mu, atol=1e-6)
    np.testing.assert_allclose(head.mode(p), mu, atol=1e-6)
    actions = rng.uniform(-1, 1, size=(6, dim)).astype(np.float32)
    expected = stats.norm.logpdf(actions, mu, sigma).sum(-1)
    np.testing.assert_allclose(head.log_prob(p, jnp.asarray(actions)), expected, rtol=1e-4, atol=1e-4)
    # KL per action dimension [6, D]: equal noise scales, so (mu_p - mu_q)^2 / (2 sigma^2).
    kl = (np.tanh(raw) - np.tanh(raw_q)) ** 2 / (2 * sigma**2)
    assert head.kl(p, q).shape == (6, dim)
    np.testing.assert_allclose(head.kl(p, q), kl, rtol=1e-4, atol=1e-5)

    # Samples at mu = 0: clip(mu + sigma * noise); Monte Carlo mean and std against those of the
    # clipped normal (sqrt E[clip(X, -1, 1)^2], by quadrature).
    samples = np.asarray(head.sample(jax.random.PRNGKey(seed), {"mean": jnp.zeros((200_000, dim))}))
    assert samples.min() >= -1 and samples.max() <= 1
    clipped_std = np.sqrt(stats.norm(0.0, sigma).expect(lambda x: np.clip(x, -1.0, 1.0) ** 2))
    assert abs(samples.mean()) < 0.01 and abs(samples.std() - clipped_std) < 0.01
    # The actor still clips (unlike GaussianHead): near the bound, the mass beyond it sits exactly on it.
    near = np.asarray(head.sample(jax.random.PRNGKey(seed + 10), {"mean": jnp.full((200_000, dim), 0.95)}))
    assert near.max() == 1.0 and near.min() >= -1.0
    p_clip = stats.norm.sf(0.05 / sigma)
    assert np.all(np.abs((near == 1.0).mean(0) - p_clip) < 5 * np.sqrt(p_clip * (1 - p_clip) / len(near)))


def test_invalid_exploration_noise_raises():
    with pytest.raises(ValueError, match="exploration noise"):
        make_head("deterministic", 1, sigma_ini=0.0)


def test_ddpg_preset_needs_one_component():
    agent = dataclasses.replace(preset("ddpg"), components=preset("hmp-nc").components)
    with pytest.raises(ValueError, match="one actor"):
        agent.validate()


def learner_and_batches(policy_loss: str, overrides: list[str] = ()):
    config = apply_overrides(RunConfig(agent=preset("ddpg")), TINY + [f"policy_loss={policy_loss}", *overrides])
    env = make_env("dmc:cartpole-swingup", 0, 2)
    mixture, policy_net, critic_net = build_networks(config.agent, env.spec.action_dim)
    learner = Learner(config.agent, mixture, policy_net, critic_net)
    rng = np.random.default_rng(0)
    replay = uniform_replay(env, 400, config.agent.critic.retrace_steps, rng)
    batches = replay.sample(rng, config.agent.learner.batch_size, config.agent.learner.updates_per_call)
    return learner, learner.init(jax.random.PRNGKey(0), env.spec.obs_dim), jax.tree.map(jnp.asarray, batches)


def test_ddpg_critic_gradient_is_the_mpo_critic_gradient():
    """The actor's loss -Q(s, mu(s)) must not train the critic: the critic's gradient is that of
    the same Retrace regression MPO's loss has (same heads, targets and key)."""
    grads = {}
    for loss in ("ddpg", "mpo"):
        learner, state, batches = learner_and_batches(loss)
        batch = jax.tree.map(lambda x: x[0], batches)
        trainable = (state.policy, state.critic, state.duals)
        gradient = jax.jit(jax.grad(learner._loss, has_aux=True))  # compiled: faster than op by op
        grads[loss] = gradient(trainable, state, batch, jax.random.PRNGKey(3))[0]
    for a, b in zip(jax.tree.leaves(grads["ddpg"][1]), jax.tree.leaves(grads["mpo"][1]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    assert any(np.abs(g).max() > 0 for g in jax.tree.leaves(grads["ddpg"][0]))  # the actor does learn


def test_ddpg_actor_climbs_a_fixed_critic():
    """With the critic frozen (learning rate ~0), DDPG updates raise Q(s, mu(s)) on the batch states."""
    learner, state, batches = learner_and_batches("ddpg", ["critic.learning_rate=1e-12"])
    step = learner.make_step()

    def q_of_actor(state):
        obs = batches["next_obs"].reshape(-1, batches["next_obs"].shape[-1])
        action = learner.mixture.mean(learner.policy_net.apply(state.policy, obs))
        return float(learner.critic_net.apply(state.critic, obs, action).mean())

    critic = jax.tree.map(np.asarray, state.critic)
    before = q_of_actor(state)
    for _ in range(20):
        state, metrics = step(state, batches)
    for a, b in zip(jax.tree.leaves(critic), jax.tree.leaves(state.critic)):
        np.testing.assert_allclose(a, b, atol=1e-6)
    assert q_of_actor(state) > before + 1e-3
    assert np.isfinite(float(metrics.policy_loss))
