"""The critic against a numpy forward pass: one Linear on [observation, clipped action], LayerNorm,
ELU (numpy's expm1), then ELU layers and a linear output; observations broadcast over samples."""

import jax
import jax.numpy as jnp
import numpy as np

from hmp.activations import elu
from hmp.networks import Critic


def numpy_critic(params: dict, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params["params"])
    torso = p["MLP_0"]
    x = np.concatenate([np.broadcast_to(obs, action.shape[:-1] + obs.shape[-1:]), np.clip(action, -1, 1)], -1)
    h = x @ torso["Dense_0"]["kernel"] + torso["Dense_0"]["bias"]
    mean, var = h.mean(-1, keepdims=True), h.var(-1, keepdims=True)
    h = (h - mean) / np.sqrt(var + 1e-6) * torso["LayerNorm_0"]["scale"] + torso["LayerNorm_0"]["bias"]

    def act(v):
        return np.where(v > 0, v, np.expm1(np.minimum(v, 0)))

    h = act(h)
    for i in range(1, len([k for k in torso if k.startswith("Dense_")])):
        h = act(h @ torso[f"Dense_{i}"]["kernel"] + torso[f"Dense_{i}"]["bias"])
    return (h @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"])[..., 0]


def test_critic_matches_numpy_with_observations_broadcast_over_samples():
    rng = np.random.default_rng(0)
    for seed, (O, D) in enumerate([(5, 1), (17, 6)]):
        critic = Critic((32, 24))
        params = critic.init(jax.random.PRNGKey(seed), jnp.zeros((1, O)), jnp.zeros((1, D)))
        params = jax.tree.map(lambda x: x + 0.3 * rng.normal(size=x.shape).astype(np.float32), params)
        obs = rng.normal(size=(3, 4, O)).astype(np.float32)  # [T, B, O]
        actions = rng.uniform(-2, 2, (7, 3, 4, D)).astype(np.float32)  # [N, T, B, D], some beyond the bounds
        got = critic.apply(params, obs, actions)
        assert got.shape == (7, 3, 4)
        np.testing.assert_allclose(got, numpy_critic(params, obs, actions), rtol=1e-4, atol=1e-4)
        # Same shapes on both inputs: the plain case.
        np.testing.assert_allclose(
            critic.apply(params, obs, actions[0]), numpy_critic(params, obs, actions[0]), rtol=1e-4, atol=1e-4
        )


def test_elu_matches_expm1_form():
    x = np.random.default_rng(1).normal(scale=4, size=10_000).astype(np.float32)
    np.testing.assert_allclose(elu(jnp.asarray(x)), np.where(x > 0, x, np.expm1(np.minimum(x, 0.0))), atol=2e-7)
    grad = jax.grad(lambda v: elu(v).sum())(jnp.asarray(x))
    np.testing.assert_allclose(grad, np.where(x > 0, 1.0, np.exp(np.minimum(x, 0.0))), rtol=1e-6)
