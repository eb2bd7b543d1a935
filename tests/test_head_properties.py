"""Property-based checks (hypothesis) of every head on extreme but valid parameters: log-densities
finite on every action any head can produce, per-dimension KLs finite and non-negative, samples in
bounds (all but the Gaussian's, which are unbounded), means and modes in bounds."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from hmp.heads import make_head

DIM, BATCH = 2, 3
HEADS = {
    "gaussian": make_head("gaussian", DIM, sigma_ini=1.0),
    "kumaraswamy": make_head("kumaraswamy", DIM, c_ini=1.0),
    "categorical": make_head("categorical", DIM, n_bins=5),
    "bang_bang": make_head("categorical", DIM, n_bins=2),
    "discrete_gaussian": make_head("discrete_gaussian", DIM, n_bins=5),
    "discrete_gaussian_ball": make_head("discrete_gaussian", DIM, n_bins=21, discrete_density="ball"),
    "deterministic": make_head("deterministic", DIM, sigma_ini=0.2),
}
# Actions every head can meet: exact bounds and bins (bang-bang, categorical), points just inside
# the bounds (Kumaraswamy samples), the centre, arbitrary values, and points far beyond the bounds
# (Gaussian samples are unbounded, and every head scores every component's samples).
EDGE_ACTIONS = np.array(
    [[-1.0, 1.0], [1.0, -1.0], [0.0, 0.5], [-0.999999, 0.999999], [0.1, -0.1], [-3.7, 2.5], [40.0, -1.05]], np.float32
)


def raw_strategy(head):
    # Raw network outputs up to +-12: shapes and scales from their floor to ~17x the initial value,
    # logits with probabilities down to ~1e-10.
    return hnp.arrays(np.float32, (BATCH, head.raw_size()), elements=st.floats(-12, 12, width=32))


@functools.cache
def checks(name):
    head = HEADS[name]

    @jax.jit
    def run(raw_p, raw_q, key):
        p, q = head.params(raw_p), head.params(raw_q)
        samples = head.sample(key, p)  # [B, D]
        actions = jnp.concatenate(
            [jnp.broadcast_to(EDGE_ACTIONS[:, None], (len(EDGE_ACTIONS), BATCH, DIM)), samples[None]]
        )  # [A, B, D]
        return {
            "samples": samples,
            "log_prob": head.log_prob(p, actions),
            "kl": head.kl(p, q),
            "kl_self": head.kl(p, p),
            "mode": head.mode(p),
            "mean": head.mean(p),
        }

    return run


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(sorted(HEADS)), data=st.data(), seed=st.integers(0, 2**31 - 1))
def test_head_outputs_are_finite_and_bounded(name, data, seed):
    head = HEADS[name]
    raw_p = data.draw(raw_strategy(head))
    raw_q = data.draw(raw_strategy(head))
    out = jax.device_get(checks(name)(raw_p, raw_q, jax.random.PRNGKey(seed)))
    # The Gaussian's samples are unbounded (the environment clips); its mean E[clip(a)] and its mode
    # clip(mean) lie in the box like every other head's.
    for key in ("mode", "mean") if name == "gaussian" else ("samples", "mode", "mean"):
        assert np.all(np.abs(out[key]) <= 1.0 + 1e-6), (key, out[key])  # float32 rounding of the closed forms
    assert np.all(np.isfinite(out["samples"])), out["samples"]
    assert out["log_prob"].shape == (len(EDGE_ACTIONS) + 1, BATCH)
    # Finite wherever the head has support; the Kumaraswamy's density is 0 (-inf) outside the box
    # (the two edge actions beyond it, rows 5 and 6; the last row is its own samples).
    outside = np.zeros(len(EDGE_ACTIONS) + 1, bool)
    if name == "kumaraswamy":
        outside[:-1] = np.any(np.abs(EDGE_ACTIONS) > 1.0 + 1e-6, axis=-1)
        assert np.all(out["log_prob"][outside] == -np.inf), out["log_prob"]
    assert np.all(np.isfinite(out["log_prob"][~outside])), out["log_prob"]
    assert out["kl"].shape == out["kl_self"].shape == (BATCH, DIM)  # one KL per action dimension
    assert np.all(np.isfinite(out["kl"])), out["kl"]
    # Exact KLs are >= 0 up to float32 rounding; the Kumaraswamy quadrature estimate is allowed a
    # small absolute error on top (it is checked against Monte Carlo in test_heads.py).
    assert np.all(out["kl"] >= -1e-3), out["kl"]
    np.testing.assert_allclose(out["kl_self"], 0.0, atol=1e-5)
