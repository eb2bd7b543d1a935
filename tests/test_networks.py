"""The critic against a numpy forward pass: one Linear on [observation, clipped action], LayerNorm,
ELU (numpy's expm1), then ELU layers and a linear output; observations broadcast over samples."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hmp.activations import elu
from hmp.learner import compiler_options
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


@pytest.mark.parametrize("action_dim", [1, 6, 12])
@pytest.mark.parametrize("options", ["default", "learner"])
def test_jitted_critic_over_the_e_step_samples_matches_numpy(action_dim, options):
    """At the E-step's sizes (width 256, [S, T, B] = [24, 10, 32] actions per observation [T, B]),
    compiled as the learner's program is and with XLA's defaults: the LayerNorm taken from the first
    layer's parts (networks.SumLayerNorm) against the float64 pass on the joined input."""
    rng = np.random.default_rng(action_dim)
    critic = Critic((256, 256))
    params = critic.init(jax.random.PRNGKey(action_dim), jnp.zeros((1, 45)), jnp.zeros((1, action_dim)))
    params = jax.tree.map(lambda x: x + 0.1 * rng.normal(size=x.shape).astype(np.float32), params)
    obs = rng.normal(size=(10, 32, 45)).astype(np.float32)
    actions = rng.uniform(-1.5, 1.5, (24, 10, 32, action_dim)).astype(np.float32)
    apply = jax.jit(critic.apply, compiler_options=compiler_options() if options == "learner" else {})
    want = numpy_critic(params, obs, actions)
    np.testing.assert_allclose(apply(params, obs, actions), want, rtol=1e-4, atol=1e-4 * np.abs(want).max())


def test_the_learners_compiler_options_compute_two_fused_products_right():
    """(u + a W) * sum_d (u W^T)_d a_d, the pattern of SumLayerNorm's statistics written with the
    summed axis dropped and re-added, which XLA:CPU's YNN fusions (jax 0.10) computed wrong: under the
    options the one-seed learner is compiled with (learner.compiler_options) it matches numpy."""
    rng = np.random.default_rng(0)
    u, a, w = (rng.normal(size=s).astype(np.float32) for s in ((10, 32, 256), (24, 10, 32, 12), (12, 256)))

    def product(u, a, w):
        return (u + a @ w) * jnp.sum((u @ w.T) * a, axis=-1)[..., None]

    u64, a64, w64 = (x.astype(np.float64) for x in (u, a, w))
    want = (u64 + a64 @ w64) * np.sum((u64 @ w64.T) * a64, axis=-1)[..., None]
    got = jax.jit(product, compiler_options=compiler_options())(u, a, w)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * np.abs(want).max())


def test_learner_compiler_options_are_cpu_and_one_seed_only_and_can_be_turned_off(monkeypatch):
    compiler_options.cache_clear()
    try:
        got = compiler_options()
        assert got in ({}, {"xla_cpu_experimental_ynn_fusion_type": ""})  # {} where XLA lacks the option
        if jax.default_backend() != "cpu":
            assert got == {}
        assert compiler_options(vectorised=True) == {}
        monkeypatch.setenv("HMP_XLA_YNN", "1")
        compiler_options.cache_clear()
        assert compiler_options() == {}
    finally:
        compiler_options.cache_clear()
