"""The mixture pi(a|s) = sum_i w_i p_i(a|s) against direct float64 computations (paper Eq. 1).

Each mixture is evaluated through two jitted functions at fixed shapes (densities and modes; samples),
one XLA compilation each; parameters come from random raw network outputs through ``head.params``.
The sampler runs on RBG keys, which compile several times faster on CPU than threefry (10 s for
these mixtures on a loaded 2-core machine); the mixture only hands keys to jax.random, and the
learner's end-to-end tests run it on the default threefry keys.

Discrete components score by Eq. 9 as printed (the bin's mass, "paper") in the first mixture and by
the "ball" normalisation (mass / 2 DELTA per dimension) in the second; Gaussian components sample
unbounded actions, so mixture samples may lie outside [-1, 1] when a Gaussian component is drawn.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special, stats

from hmp.heads import DELTA, make_head
from hmp.mixture import Mixture

LN2 = np.log(2.0)
KUMA_EPS = 1e-6
N, B, REPEAT = 5, 6, 128  # actions per state, states, sample copies per state

MIXTURES = {
    "gauss-kuma-cat2-dgauss5-D2": (
        (
            ("gaussian", {"sigma_ini": 0.5}),
            ("kumaraswamy", {"c_ini": 1.0}),
            ("categorical", {"n_bins": 2}),
            ("discrete_gaussian", {"n_bins": 5, "sigma_ini": 1.0}),
        ),
        2,
    ),
    "cat13ball-gauss-kuma-D3": (
        (
            ("categorical", {"n_bins": 13, "discrete_density": "ball"}),
            ("gaussian", {"sigma_ini": 0.2}),
            ("kumaraswamy", {"c_ini": 2.0}),
        ),
        3,
    ),
}


def build(name):
    specs, dim = MIXTURES[name]
    return Mixture(tuple(make_head(kind, dim, **kw) for kind, kw in specs)), specs, dim


def params_from_raw(mixture, raw_selector, raws):
    return {
        "selector": jax.nn.log_softmax(raw_selector, axis=-1),
        "components": tuple(h.params(r) for h, r in zip(mixture.heads, raws)),
    }


@functools.partial(jax.jit, static_argnums=0)
def evaluate(mixture, raw_selector, raws, actions):
    """raw_selector [B, M], raws per head [B, R_i], actions [N, B, D] -> values the tests check."""
    params = params_from_raw(mixture, raw_selector, raws)
    mode, mode_component = mixture.mode(params)
    return {
        "params": params,
        "log_prob": mixture.log_prob(params, actions),
        "components": mixture.component_log_probs(params, actions),
        "mode": mode,
        "mode_component": mode_component,
        "head_modes": tuple(h.mode(p) for h, p in zip(mixture.heads, params["components"])),
    }


@functools.partial(jax.jit, static_argnums=0)
def sample(mixture, raw_selector, raws, key):
    """REPEAT draws per state: actions [REPEAT, B, D], component indices [REPEAT, B]."""
    params = params_from_raw(mixture, raw_selector, raws)
    return mixture.sample(key, jax.tree.map(lambda x: jnp.broadcast_to(x, (REPEAT,) + x.shape), params))


def draw(mixture, rng, selector_scale=1.0):
    raw_selector = rng.normal(0.0, selector_scale, (B, mixture.num_components)).astype(np.float32)
    raws = tuple(rng.normal(0.0, 1.0, (B, h.raw_size())).astype(np.float32) for h in mixture.heads)
    return raw_selector, raws


def run(mixture, raw_selector, raws, actions=None):
    dim = mixture.heads[0].action_dim
    actions = np.zeros((N, B, dim), np.float32) if actions is None else actions
    out = evaluate(mixture, jnp.asarray(raw_selector), tuple(map(jnp.asarray, raws)), jnp.asarray(actions))
    return jax.tree.map(lambda x: np.asarray(x, np.float64), out)


def draws(mixture, raw_selector, raws, seed):
    key = jax.random.key(seed, impl="rbg")
    action, component = sample(mixture, jnp.asarray(raw_selector), tuple(map(jnp.asarray, raws)), key)
    return np.asarray(action, np.float64), np.asarray(component)


# ----- independent float64 component densities -----------------------------------------------------
def centres(n_bins):
    return -1.0 + 2.0 * np.arange(n_bins) / (n_bins - 1)


def ref_component_log_prob(kind, kw, raw, action):
    """log p_i(a) [N, B] from the raw output [B, R] (float64), per each head's documented choice
    (discrete heads: the nearest bin's log-mass per dimension, less log 2 DELTA for "ball")."""
    raw, action = np.float64(raw), np.float64(action)
    dim = action.shape[-1]

    def sp(x):
        return np.logaddexp(0.0, x)

    if kind == "gaussian":
        scale = sp(raw[:, dim:]) * kw["sigma_ini"] / LN2 + 1e-6
        return stats.norm.logpdf(action, raw[:, :dim], scale).sum(-1)
    if kind == "kumaraswamy":
        a, b = (sp(raw[:, :dim]) * kw["c_ini"] / LN2 + 1e-2, sp(raw[:, dim:]) * kw["c_ini"] / LN2 + 1e-2)
        # The value the float32 head scores: (a + 1) / 2 clipped to [1e-6, 1 - 1e-6] in float32 (at
        # the clip points float32 and float64 differ by 1% in 1 - x).
        x32 = np.clip(
            ((np.float32(action) + np.float32(1)) / np.float32(2)), np.float32(KUMA_EPS), np.float32(1 - KUMA_EPS)
        )
        x = np.float64(x32)
        log_density = (np.log(a * b) + (a - 1) * np.log(x) + (b - 1) * np.log1p(-(x**a)) - LN2).sum(-1)
        # Density 0 outside [-1, 1]^D (beyond the 1e-6 tolerance at the ends) in any dimension.
        return np.where(np.all(np.abs(action) <= 1.0 + KUMA_EPS, axis=-1), log_density, -np.inf)
    c = centres(kw["n_bins"])
    if kind == "categorical":
        log_p = special.log_softmax(raw.reshape(raw.shape[0], dim, kw["n_bins"]), -1)
    else:
        scale = sp(raw[:, dim:]) * kw["sigma_ini"] / LN2 + 1e-3
        log_p = special.log_softmax(-0.5 * ((c - raw[:, :dim, None]) / scale[..., None]) ** 2, -1)
    nearest = np.argmin(np.abs(action[..., None] - c), -1)  # [N, B, D]
    picked = np.take_along_axis(np.broadcast_to(log_p, nearest.shape + c.shape), nearest[..., None], -1)[..., 0]
    density = kw.get("discrete_density", "paper")
    return (picked - (np.log(2 * DELTA) if density == "ball" else 0.0)).sum(-1)


def test_group_names():
    mixture, _, _ = build("gauss-kuma-cat2-dgauss5-D2")
    assert mixture.num_components == 4
    assert mixture.group_names() == [
        "selector",
        "c0.mean",
        "c0.scale",
        "c1.a",
        "c1.b",
        "c2.logits",
        "c3.mean",
        "c3.scale",
    ]


@pytest.mark.parametrize("name", list(MIXTURES))
def test_log_prob_is_log_of_weighted_sum_of_component_densities(name):
    mixture, specs, dim = build(name)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        raw_selector, raws = draw(mixture, rng, selector_scale=2.0)
        # Actions from every source: the mixture's own samples (unbounded where a Gaussian drew
        # them), uniform draws past the bounds, the bounds themselves, and bin values.
        own = draws(mixture, raw_selector, raws, seed)[0][:2]  # [2, B, D]
        actions = np.concatenate(
            [own, rng.uniform(-2.0, 2.0, (2, B, dim)), rng.choice([-1.0, 1.0, 0.0, 0.5], (N - 4, B, dim))]
        ).astype(np.float32)
        out = run(mixture, raw_selector, raws, actions)
        comp = np.stack([ref_component_log_prob(k, kw, r, actions) for (k, kw), r in zip(specs, raws)], -1)
        np.testing.assert_allclose(out["components"], comp, rtol=2e-6, atol=2e-5)
        weights = special.softmax(np.float64(raw_selector), -1)  # [B, M]
        # The plain weighted sum in float64. Where every density underflows (a narrow Gaussian far
        # from its mean), fall back to the same sum scaled by the largest term.
        with np.errstate(divide="ignore"):
            direct = np.log(np.sum(weights * np.exp(comp), axis=-1))
        assert np.mean(np.isfinite(direct)) > 0.8
        top = comp.max(-1)
        scaled = np.log(np.sum(weights * np.exp(comp - top[..., None]), axis=-1)) + top
        want = np.where(np.isfinite(direct), direct, scaled)
        np.testing.assert_allclose(out["log_prob"], want, rtol=2e-6, atol=2e-5)


@pytest.mark.parametrize("name", ["gauss-kuma-cat2-dgauss5-D2", "cat13ball-gauss-kuma-D3"])
def test_sample_draws_components_by_selector_weight_and_actions_from_that_component(name):
    mixture, specs, dim = build(name)
    rng = np.random.default_rng(10)
    raw_selector, raws = draw(mixture, rng)
    calls = 40
    runs = [draws(mixture, raw_selector, raws, 100 + i) for i in range(calls)]
    comp = np.concatenate([c for _, c in runs]).astype(int)  # [n, B]
    act = np.concatenate([a for a, _ in runs])  # [n, B, D]
    n = comp.shape[0]
    assert act.shape == (n, B, dim) and np.all(np.isfinite(act))
    # Only the Gaussian component's draws leave the action box (they are not clipped), and they do.
    gaussian = np.isin(comp, [i for i, (kind, _) in enumerate(specs) if kind == "gaussian"])
    assert np.all(np.abs(act[~gaussian]) <= 1.0)
    assert np.any(np.abs(act[gaussian]) > 1.0)
    weights = special.softmax(np.float64(raw_selector), -1)  # [B, M]
    freq = (comp[..., None] == np.arange(mixture.num_components)).mean(0)
    assert np.all(np.abs(freq - weights) <= 5 * np.sqrt(weights * (1 - weights) / n) + 1e-4)
    # Conditional on the drawn index, the action has that component's distribution: compare the
    # conditional means with closed forms (5 standard errors), and discrete values with the bins.
    params = run(mixture, raw_selector, raws)["params"]["components"]
    checked = 0
    for i, ((kind, kw), p) in enumerate(zip(specs, params)):
        for s in range(B):
            x = act[comp[:, s] == i, s]  # [n_i, D]
            if len(x) < 200:
                continue
            checked += 1
            if kind == "gaussian":  # unclipped N(m, sd^2): mean and standard deviation
                m, sd = p["mean"][s], p["scale"][s]
                mean = m
                assert np.all(np.abs(x.std(0) / sd - 1.0) < 5 / np.sqrt(2 * len(x))), (s, x.std(0), sd)
            elif kind == "kumaraswamy":
                a, b = p["a"][s], p["b"][s]
                mean = 2 * b * special.beta(1 + 1 / a, b) - 1
            else:
                c = centres(kw["n_bins"])
                assert np.all(np.min(np.abs(x[..., None] - c), -1) < 1e-6)
                log_p = np.float64(
                    mixture.heads[i].bin_log_probs(jax.tree.map(lambda v: v[s], p))  # noqa: B023
                    if kind == "discrete_gaussian"
                    else p["logits"][s]
                )
                mean = np.exp(log_p) @ c
            se = np.maximum(x.std(0), 1e-3) / np.sqrt(len(x))
            assert np.all(np.abs(x.mean(0) - mean) < 5 * se), (kind, s, x.mean(0), mean)
    assert checked >= B  # most (component, state) pairs had enough draws


@pytest.mark.parametrize("name", list(MIXTURES))
def test_mode_is_mode_of_most_probable_component(name):
    mixture, specs, dim = build(name)
    chosen = set()
    for seed in range(3):
        raw_selector, raws = draw(mixture, np.random.default_rng(20 + seed), selector_scale=2.0)
        out = run(mixture, raw_selector, raws)
        best = np.argmax(raw_selector, -1)
        np.testing.assert_array_equal(out["mode_component"], best)
        want = np.stack(out["head_modes"], 1)[np.arange(B), best]  # [B, D]
        np.testing.assert_array_equal(out["mode"], want)
        assert out["mode"].shape == (B, dim)
        chosen |= set(best.tolist())
    assert len(chosen) == mixture.num_components  # every component was the argmax somewhere


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_head_and_mixture_means_match_monte_carlo(seed):
    """Every head's closed-form mean equals the average of many samples as the environment executes
    them (clipped to [-1, 1]: only Gaussian samples leave the box); the mixture mean is the
    selector-weighted sum of the head means (and so the average of clipped mixture samples)."""
    import jax
    import jax.numpy as jnp

    from hmp.heads import GaussianHead, make_head
    from hmp.mixture import Mixture

    rng = np.random.default_rng(seed)
    dim = 2
    heads = tuple(
        make_head(k, dim, sigma_ini=0.7, c_ini=float(rng.uniform(0.5, 3.0)), n_bins=5)
        for k in ("gaussian", "kumaraswamy", "categorical", "discrete_gaussian")
    )
    params = {
        "selector": jax.nn.log_softmax(jnp.asarray(rng.normal(size=(3, 4)), jnp.float32)),
        "components": tuple(h.params(jnp.asarray(rng.normal(0, 1.0, (3, h.raw_size())), jnp.float32)) for h in heads),
    }
    keys = jax.random.split(jax.random.PRNGKey(seed), 40_000)
    for head, p in zip(heads, params["components"]):
        raw_samples = np.asarray(jax.vmap(lambda k: head.sample(k, p))(keys))  # noqa: B023 (called here); [S, 3, D]
        samples = np.clip(raw_samples, -1.0, 1.0)
        stderr = samples.std(0) / np.sqrt(len(keys)) + 1e-6
        assert np.all(np.abs(np.asarray(head.mean(p)) - samples.mean(0)) < 5 * stderr + 1e-4), type(head).__name__
        if isinstance(head, GaussianHead):  # unclipped N(mean, scale^2) samples, some beyond the box
            assert np.any(np.abs(raw_samples) > 1.0)
            raw_stderr = np.asarray(p["scale"]) / np.sqrt(len(keys))
            assert np.all(np.abs(raw_samples.mean(0) - np.asarray(p["mean"])) < 5 * raw_stderr)
        else:
            np.testing.assert_array_equal(raw_samples, samples)  # the other heads stay in the box
    mixture = Mixture(heads)
    expected = sum(
        np.exp(np.asarray(params["selector"]))[:, i, None] * np.asarray(h.mean(p))
        for i, (h, p) in enumerate(zip(heads, params["components"]))
    )
    np.testing.assert_allclose(np.asarray(mixture.mean(params)), expected, rtol=1e-5, atol=1e-6)
    samples = np.clip(np.asarray(jax.vmap(lambda k: mixture.sample(k, params)[0])(keys)), -1.0, 1.0)
    assert np.all(np.abs(expected - samples.mean(0)) < 5 * samples.std(0) / np.sqrt(len(keys)) + 1e-4)
