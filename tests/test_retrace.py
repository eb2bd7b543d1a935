"""Retrace targets and the valid-step mask against plain numpy recursions and closed forms.

Definition (hmp/retrace.py docstring), per sequence of T transitions:
    G_t     = r_t + gamma d_t [ V(s'_t) + (1 - end_t) c_{t+1} (G_{t+1} - Q'(s_{t+1}, a_{t+1})) ]
    G_{T-1} = r_{T-1} + gamma d_{T-1} V(s'_{T-1}),      c_t = lambda min(1, exp(log_rho_t)).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hmp.retrace import retrace_targets, valid_mask

T, B = 10, 7
SEEDS = [0, 1, 2, 3, 4]


@jax.jit
def targets(reward, discount, end, next_value, target_q, log_rho, gamma, lam):
    return retrace_targets(reward, discount, end, next_value, target_q, log_rho, gamma, lam)


@jax.jit
def reward_gradient(reward, discount, end, next_value, target_q, log_rho, gamma, lam):
    return jax.grad(lambda *x: jnp.sum(retrace_targets(*x, gamma, lam)), argnums=(0, 3, 4, 5))(
        reward, discount, end, next_value, target_q, log_rho
    )


def call(fn, inputs, gamma, lam):
    out = fn(
        *(
            jnp.asarray(inputs[k], jnp.float32)
            for k in ("reward", "discount", "end", "next_value", "target_q", "log_rho")
        ),
        gamma,
        lam,
    )
    return jax.tree.map(lambda x: np.asarray(x, np.float64), out)


def reference(inputs, gamma, lam):
    """The definition, written out as a loop over t from the back (float64)."""
    r, d, e, v, q, log_rho = (
        np.float64(np.float32(inputs[k])) for k in ("reward", "discount", "end", "next_value", "target_q", "log_rho")
    )
    c = lam * np.minimum(1.0, np.exp(log_rho))
    g = np.zeros((T, B))
    for b in range(B):
        for t in reversed(range(T)):
            bootstrap = v[t, b]
            if t + 1 < T and e[t, b] == 0.0:
                bootstrap += c[t + 1, b] * (g[t + 1, b] - q[t + 1, b])
            g[t, b] = r[t, b] + gamma * d[t, b] * bootstrap
    return g


def random_inputs(rng, ends=True):
    inputs = {
        "reward": rng.normal(0.0, 1.0, (T, B)),
        "next_value": rng.normal(0.0, 5.0, (T, B)),
        "target_q": rng.normal(0.0, 5.0, (T, B)),
        "log_rho": rng.normal(0.0, 1.0, (T, B)),
        "discount": np.ones((T, B)),
        "end": np.zeros((T, B)),
    }
    if ends:
        # Terminations (discount 0, end 1) and truncations (discount 1, end 1) inside the sequences,
        # some columns with two ends, one column without any.
        for b in range(B - 1):
            for t in rng.choice(T, size=1 + b % 2, replace=False):
                inputs["end"][t, b] = 1.0
                inputs["discount"][t, b] = 0.0 if (b + t) % 2 == 0 else 1.0
    return inputs


@pytest.mark.parametrize("seed", SEEDS)
def test_retrace_targets_match_backward_recursion(seed):
    rng = np.random.default_rng(seed)
    inputs = random_inputs(rng)
    assert np.any((inputs["end"] == 1) & (inputs["discount"] == 0))  # terminations ...
    assert np.any((inputs["end"] == 1) & (inputs["discount"] == 1))  # ... and truncations present
    assert np.any(inputs["log_rho"] > 0) and np.any(inputs["log_rho"] < 0)  # both sides of min(1, rho)
    gamma, lam = 0.99, rng.uniform(0.3, 1.0)
    got = call(targets, inputs, gamma, lam)
    want = reference(inputs, gamma, lam)
    # |G| ~ 1e2 after ten float32 steps.
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
    # Episode ends, explicitly: a termination does not bootstrap, a truncation bootstraps V(s').
    term = (inputs["end"] == 1) & (inputs["discount"] == 0)
    trunc = (inputs["end"] == 1) & (inputs["discount"] == 1)
    r32, v32 = np.float32(inputs["reward"]), np.float32(inputs["next_value"])
    np.testing.assert_allclose(got[term], r32[term], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(got[trunc], r32[trunc] + gamma * np.float64(v32[trunc]), rtol=1e-6, atol=1e-5)
    # The last step only bootstraps.
    np.testing.assert_allclose(
        got[-1], r32[-1] + gamma * np.float32(inputs["discount"][-1]) * v32[-1], rtol=1e-6, atol=1e-5
    )


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_targets_carry_no_gradient(seed):
    inputs = random_inputs(np.random.default_rng(seed))
    for g in call(reward_gradient, inputs, 0.99, 0.9):
        assert np.all(g == 0.0)


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_lambda_zero_gives_one_step_td_targets(seed):
    inputs = random_inputs(np.random.default_rng(10 + seed))
    gamma = 0.95
    got = call(targets, inputs, gamma, 0.0)
    r, d, v = (np.float64(np.float32(inputs[k])) for k in ("reward", "discount", "next_value"))
    np.testing.assert_allclose(got, r + gamma * d * v, rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_on_policy_lambda_one_telescopes_to_n_step_return(seed):
    """c = 1 everywhere (rho >= 1, lambda = 1), no ends, d = 1:
        G_t = sum_{k>=t} gamma^(k-t) r_k + sum_{k>=t} gamma^(k-t+1) V_k - sum_{k>t} gamma^(k-t) Q'_k,
    and when V(s'_k) = Q'(s_{k+1}, a_{k+1}) the corrections telescope to the n-step return
        G_t = sum_{k=t}^{T-1} gamma^(k-t) r_k + gamma^(T-t) V(s'_{T-1})."""
    rng = np.random.default_rng(20 + seed)
    inputs = random_inputs(rng, ends=False)
    inputs["log_rho"] = np.abs(inputs["log_rho"])  # rho >= 1: truncated to c = 1
    gamma = 0.9
    r, v, q = (np.float64(np.float32(inputs[k])) for k in ("reward", "next_value", "target_q"))
    k = np.arange(T)
    power = np.where(k[None, :] >= k[:, None], gamma ** np.maximum(k[None, :] - k[:, None], 0), 0.0)  # [t, k]
    later = np.where(k[None, :] > k[:, None], power, 0.0)
    closed = power @ r + gamma * power @ v - later @ q
    np.testing.assert_allclose(call(targets, inputs, gamma, 1.0), closed, rtol=1e-5, atol=1e-4)

    inputs["next_value"][:-1] = inputs["target_q"][1:]  # V(s'_k) = Q'(s_{k+1}, a_{k+1})
    v = np.float64(np.float32(inputs["next_value"]))
    n_step = power @ r + (gamma ** (T - k))[:, None] * v[-1]
    np.testing.assert_allclose(call(targets, inputs, gamma, 1.0), n_step, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("seed", SEEDS)
def test_valid_mask_marks_steps_after_the_first_end_invalid(seed):
    rng = np.random.default_rng(30 + seed)
    end = (rng.random((T, B)) < 0.15).astype(np.float32)
    end[:, 0] = 0.0  # one sequence without an end
    end[[2, 5], 1] = 1.0  # one with two
    got = np.asarray(valid_mask(jnp.asarray(end)))
    assert got.shape == (T, B) and got.dtype == np.float32
    for b in range(B):
        ends = np.flatnonzero(end[:, b])
        first = ends[0] if len(ends) else T
        # The step that ends the episode still belongs to it; everything after does not.
        np.testing.assert_array_equal(got[:, b], (np.arange(T) <= first).astype(np.float32))
