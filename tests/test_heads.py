"""Low-level heads against independent float64 references (numpy / scipy, quadrature, Monte-Carlo).

Every check draws fresh parameters through ``head.params(raw)`` from random raw network outputs
over several seeds, action dims 1..3 and 2 / 5 / 11 (balls touch) / 13 (balls overlap) bins.
Discrete heads score an action by Eq. 9 as printed, the mass of its bin ("paper", the default);
the pseudo-density checks also run the "ball" normalisation (that mass / 2 DELTA per dimension).
Gaussian samples are unbounded; ``kl`` is per action dimension, [..., D], for every head.
The heads compute in float32: tolerances are stated next to each check (float32 relative precision
is 6e-8, so a log-density of size L carries ~1e-7 L absolute error).

Speed: on CPU every new array shape costs an XLA compilation, so each head is driven through one
jitted ``evaluate`` (and one jitted ``sample``) at fixed shapes, shared by all tests and seeds.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, special, stats

from hmp.heads import (
    DELTA,
    DISCRETE_DENSITIES,
    CategoricalHead,
    DiscreteGaussianHead,
    GaussianHead,
    KumaraswamyHead,
    make_head,
)
from hmp.heads.base import pseudo_log_density, sample_categorical

LN2 = np.log(2.0)
KUMA_EPS = 1e-6  # the documented clip of the Kumaraswamy into the open interval (kumaraswamy._EPS)
SEEDS = [0, 1, 2]
N_ACT, N_STATE, N_POOL, N_SAMPLE = 7, 8, 512, 256  # the fixed shapes

# (kind, hyperparameters, action_dim): every family; each family at several action dims.
CASES = [
    ("gaussian", {"sigma_ini": 1.0}, 1),
    ("gaussian", {"sigma_ini": 0.3}, 3),
    ("kumaraswamy", {"c_ini": 1.0}, 1),
    ("kumaraswamy", {"c_ini": 2.0}, 3),
    ("categorical", {"n_bins": 2}, 3),
    ("categorical", {"n_bins": 5}, 1),
    ("categorical", {"n_bins": 11}, 2),
    ("categorical", {"n_bins": 13}, 3),
    ("discrete_gaussian", {"n_bins": 2, "sigma_ini": 1.0}, 1),
    ("discrete_gaussian", {"n_bins": 5, "sigma_ini": 0.5}, 3),
    ("discrete_gaussian", {"n_bins": 11, "sigma_ini": 1.0}, 2),
    ("discrete_gaussian", {"n_bins": 13, "sigma_ini": 0.3}, 1),
]
IDS = [f"{k}-{'-'.join(f'{n}={v}' for n, v in kw.items())}-D{d}" for k, kw, d in CASES]


def cases(*kinds, min_bins=0):
    chosen = [(c, i) for c, i in zip(CASES, IDS) if c[0] in kinds and c[1].get("n_bins", 0) >= min_bins]
    return pytest.mark.parametrize("kind,kw,dim", [c for c, _ in chosen], ids=[i for _, i in chosen])


ALL = cases("gaussian", "kumaraswamy", "categorical", "discrete_gaussian")
DISCRETE = cases("categorical", "discrete_gaussian")
DENSITIES = pytest.mark.parametrize("density", ["paper", "ball"])
# What each discrete density subtracts from a bin's log-mass, per action dimension.
LOG_NORMALISER = {"paper": 0.0, "ball": np.log(2.0 * DELTA)}


def discrete_head(kind, dim, kw, density):
    """A discrete head scored by ``density``, built the way the networks build it (make_head)."""
    head = make_head(kind, dim, discrete_density=density, **kw)
    assert head.discrete_density == density
    return head


# ----- the heads, jitted at fixed shapes -----------------------------------------------------------
@functools.partial(jax.jit, static_argnums=0)
def evaluate(head, raw, raw_q, actions, pool, key, raw_sample):
    """raw, raw_q [8, R]; actions [7, 8, D]; pool [512, 8, D]; raw_sample [256, R] -> everything the
    tests look at (one compilation per head: sampling compiles slowly on CPU)."""
    p, q = head.params(raw), head.params(raw_q)
    mode = head.mode(p)
    out = {
        "p": p,
        "log_prob": head.log_prob(p, actions),
        "kl": head.kl(p, q),
        "kl_self": head.kl(p, p),
        "mode": mode,
        "mean": head.mean(p),
        "log_prob_mode": head.log_prob(p, mode),
        "pool": head.log_prob(p, pool),
        "pool_grad": jax.grad(lambda p_: jnp.sum(head.log_prob(p_, pool)))(p),
        "sample": head.sample(key, head.params(raw_sample)),
    }
    if hasattr(head, "bin_log_probs"):
        out["bins"] = head.bin_log_probs(p)
    return out


def key(seed):
    """RBG keys: the heads only hand keys to jax.random, and on CPU the RBG generator compiles in
    half the time of threefry. (test_mixture samples every head through the default threefry keys.)"""
    return jax.random.key(seed, impl="rbg")


def run(head, raw=None, raw_q=None, actions=None, pool=None, rng_key=None, raw_sample=None):
    dim, size = head.action_dim, head.raw_size()
    raw = np.zeros((N_STATE, size)) if raw is None else raw
    raw_q = raw if raw_q is None else raw_q
    actions = np.zeros((N_ACT, N_STATE, dim)) if actions is None else actions
    pool = np.zeros((N_POOL, N_STATE, dim)) if pool is None else np.broadcast_to(pool, (N_POOL, N_STATE, dim))
    raw_sample = np.zeros((N_SAMPLE, size)) if raw_sample is None else raw_sample
    out = evaluate(
        head,
        *(jnp.asarray(x, jnp.float32) for x in (raw, raw_q, actions, pool)),
        key(0) if rng_key is None else rng_key,
        jnp.asarray(raw_sample, jnp.float32),
    )
    return jax.tree.map(lambda x: np.asarray(x, np.float64), out)


def sample(head, rng_key, raw):
    """raw [256, R] -> one action [256, D] per state."""
    return run(head, rng_key=rng_key, raw_sample=raw)["sample"]


def many_samples(head, raw_one, n_calls, seed):
    """n_calls * 256 samples [n, D] of the one-state distribution with raw output raw_one [R]."""
    raw = np.broadcast_to(raw_one, (N_SAMPLE, raw_one.shape[-1]))
    base = key(seed)
    return np.concatenate([sample(head, jax.random.fold_in(base, i), raw) for i in range(n_calls)])


# ----- independent float64 references -------------------------------------------------------------
def softplus(x):
    return np.logaddexp(0.0, x)


def inverse_scaled_softplus(value, initial, minimum):
    """raw such that softplus(raw) * initial / log 2 + minimum = value."""
    return np.log(np.expm1((np.asarray(value) - minimum) * LN2 / initial))


def centres(n_bins):
    return -1.0 + 2.0 * np.arange(n_bins) / (n_bins - 1)


def ref_params(kind, kw, raw, dim):
    """Distribution parameters in float64 from the raw network output, as the heads document them."""
    raw = np.asarray(raw, np.float64)
    if kind == "gaussian":
        return {"mean": raw[..., :dim], "scale": softplus(raw[..., dim:]) * kw["sigma_ini"] / LN2 + 1e-6}
    if kind == "kumaraswamy":
        return {
            "a": softplus(raw[..., :dim]) * kw["c_ini"] / LN2 + 1e-2,
            "b": softplus(raw[..., dim:]) * kw["c_ini"] / LN2 + 1e-2,
        }
    if kind == "categorical":
        log_probs = special.log_softmax(raw.reshape(raw.shape[:-1] + (dim, kw["n_bins"])), axis=-1)
        return {"probs": np.exp(log_probs), "log_probs": log_probs}
    mean, scale = raw[..., :dim], softplus(raw[..., dim:]) * kw["sigma_ini"] / LN2 + 1e-3
    z = (centres(kw["n_bins"]) - mean[..., None]) / scale[..., None]
    log_probs = special.log_softmax(-0.5 * z**2, axis=-1)
    return {"mean": mean, "scale": scale, "probs": np.exp(log_probs), "log_probs": log_probs}


def kuma_log_unit(a, b, x):
    return np.log(a) + np.log(b) + (a - 1.0) * np.log(x) + (b - 1.0) * np.log1p(-(x**a))


def pick(table, index):
    """table [..., K] at index [...] (leading dims of table broadcast against index)."""
    table = np.broadcast_to(table, index.shape + table.shape[-1:])
    return np.take_along_axis(table, index[..., None], axis=-1)[..., 0]


def ref_log_prob(kind, ref, action):
    """log (pseudo-)density of action [..., D] in float64, per the documented choice of each head
    (discrete heads, default "paper" density: the nearest bin's log-mass per dimension)."""
    action = np.asarray(action, np.float64)
    if kind == "gaussian":
        return stats.norm.logpdf(action, ref["mean"], ref["scale"]).sum(-1)
    if kind == "kumaraswamy":
        x = np.clip((action + 1.0) / 2.0, KUMA_EPS, 1.0 - KUMA_EPS)
        return (kuma_log_unit(ref["a"], ref["b"], x) - LN2).sum(-1)
    nearest = np.argmin(np.abs(action[..., None] - centres(ref["log_probs"].shape[-1])), axis=-1)  # [..., D]
    return pick(ref["log_probs"], nearest).sum(-1)


def draw_raw(kind, head, rng, batch=N_STATE, scale=1.0):
    if kind == "kumaraswamy":
        # Shapes in ~[0.55 c_ini, 3 c_ini]: the range where the KL estimate is sound (see
        # test_kumaraswamy_kl_small_shapes for below it).
        return rng.uniform(-0.8, 2.0, (batch, head.raw_size())).astype(np.float32)
    return rng.normal(0.0, scale, (batch, head.raw_size())).astype(np.float32)


# ----- construction --------------------------------------------------------------------------------
@ALL
def test_params_match_reference_and_start_at_initial_distribution(kind, kw, dim):
    head = make_head(kind, dim, **kw)
    assert head.raw_size() == (dim * kw["n_bins"] if kind == "categorical" else 2 * dim)
    rng = np.random.default_rng(7)
    raw = draw_raw(kind, head, rng, scale=2.0)
    out, ref = run(head, raw), ref_params(kind, kw, raw, dim)
    assert set(out["p"]) == set(head.groups)
    for name in set(out["p"]) & set(ref):
        np.testing.assert_allclose(out["p"][name], ref[name], rtol=1e-6, atol=1e-7)
    if kind == "categorical":
        np.testing.assert_allclose(out["p"]["logits"], ref["log_probs"], rtol=1e-5, atol=1e-5)
    if kind == "discrete_gaussian":
        np.testing.assert_allclose(out["bins"], ref["log_probs"], rtol=1e-5, atol=1e-5)
    # raw = 0 (the networks' output at initialisation) gives the configured initial distribution.
    zero = run(head, np.zeros((N_STATE, head.raw_size())))["p"]
    if kind == "gaussian":
        np.testing.assert_allclose(zero["scale"], kw["sigma_ini"], rtol=1e-5)
        np.testing.assert_array_equal(zero["mean"], 0.0)
    elif kind == "kumaraswamy":
        np.testing.assert_allclose(zero["a"], kw["c_ini"] + 1e-2, rtol=1e-5)
        np.testing.assert_allclose(zero["b"], kw["c_ini"] + 1e-2, rtol=1e-5)
    elif kind == "categorical":
        np.testing.assert_allclose(np.exp(zero["logits"]), 1.0 / kw["n_bins"], rtol=1e-5)
    else:
        np.testing.assert_allclose(zero["scale"], kw["sigma_ini"] + 1e-3, rtol=1e-5)


@pytest.mark.parametrize(
    "bad",
    [
        lambda: make_head("categorical", 2, n_bins=1),
        lambda: make_head("categorical", 2, n_bins=0),
        lambda: make_head("categorical", 2, n_bins=2.5),
        lambda: make_head("discrete_gaussian", 2, n_bins=1),
        lambda: make_head("discrete_gaussian", 2, sigma_ini=0.0),
        lambda: make_head("discrete_gaussian", 2, sigma_ini=-0.3),
        lambda: make_head("gaussian", 2, sigma_ini=0.0),
        lambda: make_head("gaussian", 2, sigma_ini=-1.0),
        lambda: make_head("gaussian", 2, sigma_ini=float("nan")),
        lambda: make_head("kumaraswamy", 2, c_ini=0.0),
        lambda: make_head("kumaraswamy", 2, c_ini=-2.0),
        lambda: KumaraswamyHead(1, c_ini=float("nan")),
        lambda: CategoricalHead(3, n_bins=-4),
        lambda: DiscreteGaussianHead(1, n_bins=5, sigma_ini=-1e-9),
        lambda: GaussianHead(1, sigma_ini=-1e-9),
        lambda: make_head("beta", 2),
        lambda: make_head("categorical", 2, discrete_density="mass"),
        lambda: make_head("discrete_gaussian", 2, discrete_density="Paper"),
        lambda: CategoricalHead(3, n_bins=5, discrete_density="density"),
        lambda: DiscreteGaussianHead(1, n_bins=5, discrete_density=""),
    ],
)
def test_invalid_hyperparameters_raise(bad):
    with pytest.raises(ValueError):
        bad()


def test_smallest_valid_hyperparameters_build():
    # Guards the checks above against being too strict.
    assert make_head("categorical", 1, n_bins=2).n_bins == 2
    assert make_head("discrete_gaussian", 1, n_bins=2, sigma_ini=1e-6).n_bins == 2
    assert make_head("gaussian", 1, sigma_ini=1e-6).sigma_ini == 1e-6
    assert make_head("kumaraswamy", 1, c_ini=1e-6).c_ini == 1e-6


def test_discrete_density_options_and_gaussian_has_no_clipping_switch():
    assert DISCRETE_DENSITIES == ("paper", "ball")
    for kind in ("categorical", "discrete_gaussian"):
        assert make_head(kind, 2).discrete_density == "paper"  # Eq. 9 as printed is the default
        for density in DISCRETE_DENSITIES:
            assert make_head(kind, 2, discrete_density=density).discrete_density == density
    # Gaussian samples are always unbounded now: neither the head nor make_head take clip_samples.
    assert "clip_samples" not in {f.name for f in dataclasses.fields(GaussianHead)}
    with pytest.raises(TypeError):
        make_head("gaussian", 2, clip_samples=True)


# ----- sampling ------------------------------------------------------------------------------------
def extreme_samples(kind, kw, dim, seed):
    """(raw, samples [N_SAMPLE, D]) of raw outputs drawn at scale 3: extreme shapes / logits /
    means far outside [-1, 1]; the samples checked finite and of the right shape."""
    head = make_head(kind, dim, **kw)
    raw = draw_raw(kind, head, np.random.default_rng(seed), N_SAMPLE, scale=3.0)
    action = sample(head, key(seed), raw)
    assert action.shape == (N_SAMPLE, dim) and np.all(np.isfinite(action))
    return raw, action


@cases("kumaraswamy", "categorical", "discrete_gaussian")
def test_samples_lie_inside_action_box(kind, kw, dim):
    for seed in SEEDS:
        _, action = extreme_samples(kind, kw, dim, seed)
        assert np.all(np.abs(action) <= 1.0)
        if kind in ("categorical", "discrete_gaussian"):
            # Discrete samples are exactly bin values.
            assert np.all(np.min(np.abs(action[..., None] - centres(kw["n_bins"])), axis=-1) < 1e-6)


@cases("gaussian")
def test_gaussian_samples_are_unclipped(kind, kw, dim):
    """Samples are mean + scale * noise exactly as drawn: no clipping to the action box (only the
    environment and the critic clip), so means far outside [-1, 1] give samples far outside."""
    for seed in SEEDS:
        raw, action = extreme_samples(kind, kw, dim, seed)
        assert np.mean(np.abs(action) > 1.0) > 0.2  # means ~ N(0, 3): most draws end up outside
        assert np.all(np.abs(action) != 1.0)  # no point mass on the bounds
        ref = ref_params(kind, kw, raw, dim)
        # Standardised, every sample is an ordinary normal draw (nothing piled up at a bound).
        z = (action - ref["mean"]) / ref["scale"]
        assert np.all(np.abs(z) < 6.0)
        assert np.abs(z.mean()) < 5 / np.sqrt(z.size) and np.abs(z.std() - 1.0) < 5 / np.sqrt(2 * z.size)


@cases("gaussian")
def test_gaussian_sample_distribution_and_executed_mean(kind, kw, dim):
    """Samples are N(m, s^2): mean, variance, the mass beyond the bounds and a Kolmogorov-Smirnov
    test per dimension. mean() is E[clip(X, -1, 1)], the action the environment executes on average:
    it matches the closed form and the Monte-Carlo average of clipped samples, not the plain mean."""
    head = make_head(kind, dim, **kw)
    for seed in (0, 1):
        raw = draw_raw(kind, head, np.random.default_rng(11 + seed))[0]
        if seed == 1:
            # One wide distribution straddling a bound: mean 0.6, scale 1.5 in the first dimension.
            raw[0], raw[dim] = 0.6, inverse_scaled_softplus(1.5, kw["sigma_ini"], 1e-6)
        x = many_samples(head, raw, 150, seed)  # [38400, D]
        n = x.shape[0]
        ref = ref_params(kind, kw, raw, dim)
        m, s = ref["mean"], ref["scale"]
        assert np.all(np.abs(x.mean(0) - m) < 5 * s / np.sqrt(n))
        assert np.all(np.abs(x.var(0) / s**2 - 1.0) < 5 * np.sqrt(2.0 / n))
        for d in range(dim):
            ks = stats.kstest(x[:, d], stats.norm(m[d], s[d]).cdf).statistic
            assert ks < 1.95 / np.sqrt(n), (d, ks)  # 0.1% critical value
        alpha, beta = (-1.0 - m) / s, (1.0 - m) / s
        p_low, p_high = stats.norm.cdf(alpha), stats.norm.sf(beta)
        for frac, p in (((x < -1.0).mean(0), p_low), ((x > 1.0).mean(0), p_high)):
            assert np.all(np.abs(frac - p) < 5 * np.sqrt(p * (1 - p) / n) + 1e-5)
        if seed == 1:
            assert p_low[0] + p_high[0] > 0.4 and (x[:, 0] > 1.0).mean() > 0.3  # beyond the bounds occur
        # E[clip(X, -1, 1)] in closed form, against head.mean() and the average of clipped samples.
        executed = (
            -p_low + p_high + m * (stats.norm.cdf(beta) - p_low) + s * (stats.norm.pdf(alpha) - stats.norm.pdf(beta))
        )
        got = run(head, np.broadcast_to(raw, (N_STATE, raw.size)))["mean"]  # [8, D], every row the same
        np.testing.assert_allclose(got, np.broadcast_to(executed, got.shape), rtol=1e-5, atol=1e-6)
        clipped = np.clip(x, -1.0, 1.0)
        assert np.all(np.abs(got[0] - clipped.mean(0)) < 5 * clipped.std(0) / np.sqrt(n) + 1e-6)
        if seed == 1:  # ... which the unclipped mean 0.6 is not: E[clip] = 0.29 here
            assert abs(got[0, 0] - 0.6) > 0.1 and abs(x[:, 0].mean() - 0.6) < 5 * 1.5 / np.sqrt(n)


@cases("kumaraswamy")
def test_kumaraswamy_sample_distribution(kind, kw, dim):
    # Inverse-CDF sampler vs the closed-form mean b B(1 + 1/a, b) and a Kolmogorov-Smirnov test
    # against F(x) = 1 - (1 - x^a)^b, per dimension.
    head = make_head(kind, dim, **kw)
    for seed in (0, 1):
        raw = draw_raw(kind, head, np.random.default_rng(20 + seed))[0]
        x = (many_samples(head, raw, 100, seed) + 1.0) / 2.0  # [25600, D] on (0, 1)
        n = x.shape[0]
        ref = ref_params(kind, kw, raw, dim)
        a, b = ref["a"], ref["b"]
        mean = b * special.beta(1.0 + 1.0 / a, b)
        # The reference mean itself against quadrature of x f(x).
        quad_mean = integrate.quad(lambda u: u * np.exp(kuma_log_unit(a[0], b[0], u)), 0, 1, limit=200)[0]
        assert abs(quad_mean - mean[0]) < 1e-5
        assert np.all(np.abs(x.mean(0) - mean) < 5 * x.std(0) / np.sqrt(n))
        for d in range(dim):
            cdf = lambda v, a=a[d], b=b[d]: -np.expm1(b * np.log1p(-(v**a)))
            ks = stats.kstest(x[:, d], cdf).statistic
            assert ks < 1.95 / np.sqrt(n), (d, ks)  # 0.1% critical value


@DISCRETE
def test_discrete_sample_frequencies_match_bin_probabilities(kind, kw, dim):
    head = make_head(kind, dim, **kw)
    for seed in (0, 1):
        raw = draw_raw(kind, head, np.random.default_rng(30 + seed))[0]
        x = many_samples(head, raw, 40, seed)  # [10240, D]
        n = x.shape[0]
        index = np.argmin(np.abs(x[..., None] - centres(kw["n_bins"])), axis=-1)
        freq = (index[..., None] == np.arange(kw["n_bins"])).mean(0)  # [D, K]
        p = ref_params(kind, kw, raw, dim)["probs"]
        assert np.all(np.abs(freq - p) <= 5 * np.sqrt(p * (1 - p) / n) + 1e-4)


def test_sample_categorical_draws_each_index_with_its_probability():
    """The inverse-CDF sampler (selector and discrete heads) against fresh random probabilities, one
    of them zero; chi-square over 100k draws per row."""
    for seed in SEEDS:
        rng = np.random.default_rng(200 + seed)
        probs = rng.dirichlet(np.ones(6), size=3)
        probs[0, rng.integers(6)] = 0.0
        probs /= probs.sum(-1, keepdims=True)
        with np.errstate(divide="ignore"):
            log_probs = jnp.asarray(np.log(probs), jnp.float32)  # [3, K], -inf where a probability is 0
        n = 100_000
        index = np.asarray(sample_categorical(jax.random.PRNGKey(seed), jnp.broadcast_to(log_probs, (n, 3, 6))))
        for row in range(3):
            counts = np.bincount(index[:, row], minlength=6)  # [K]
            seen = probs[row] > 0
            assert counts[~seen].sum() == 0
            expected = probs[row][seen] / probs[row][seen].sum() * n
            assert stats.chisquare(counts[seen], expected).pvalue > 1e-4, (seed, row, counts, probs[row])


# ----- densities -----------------------------------------------------------------------------------
@ALL
def test_log_prob_matches_reference(kind, kw, dim):
    """Pointwise against the float64 reference, sample dims in front of the state dims."""
    head = make_head(kind, dim, **kw)
    for seed in SEEDS:
        rng = np.random.default_rng(100 + seed)
        raw = draw_raw(kind, head, rng)
        # Interior points (away from the Kumaraswamy clip) and, for the others, points outside.
        actions = rng.uniform(-1.0 + 1e-3, 1.0 - 1e-3, (N_ACT, N_STATE, dim))
        if kind != "kumaraswamy":
            actions[:2] = rng.uniform(-2.0, 2.0, (2, N_STATE, dim))
        actions = actions.astype(np.float32)
        got = run(head, raw, actions=actions)["log_prob"]
        assert got.shape == (N_ACT, N_STATE)
        # Gaussian: z^2 / 2 reaches ~1e4 for the narrowest draws; float32 relative error 6e-8.
        np.testing.assert_allclose(
            got, ref_log_prob(kind, ref_params(kind, kw, raw, dim), actions), rtol=2e-6, atol=2e-5
        )


@functools.cache
def legendre(n):
    return np.polynomial.legendre.leggauss(n)  # seconds for n = 512: compute once


def gauss_legendre(lo, hi, n):
    t, w = legendre(n)
    return (t + 1.0) / 2.0 * (hi - lo) + lo, w / 2.0 * (hi - lo)


@cases("gaussian")
def test_gaussian_density_integrates_to_one(kind, kw, dim):
    """Per state and dimension over the real line: Gauss-Legendre with 512 nodes on mean +- 12 scale
    (the rest of R holds < 1e-32 of the mass; the rule is exact to ~1e-15 for this integrand). For
    D > 1 the other coordinates sit at their means, so the integral is prod_{j != d} p_j(m_j)."""
    head = make_head(kind, dim, **kw)
    for seed in SEEDS:
        raw = draw_raw(kind, head, np.random.default_rng(200 + seed), scale=1.5)
        ref = ref_params(kind, kw, raw, dim)
        m, s = ref["mean"], ref["scale"]  # [8, D]
        for d in range(dim):
            t, w = gauss_legendre(-12.0, 12.0, N_POOL)
            pool = np.broadcast_to(m, (N_POOL, N_STATE, dim)).copy()
            pool[..., d] = m[:, d] + s[:, d] * t[:, None]
            dens = np.exp(run(head, raw, pool=pool)["pool"])  # [512, 8]
            others = np.prod(1.0 / (np.sqrt(2 * np.pi) * np.delete(s, d, axis=1)), axis=1)
            mass = np.sum(w[:, None] * s[:, d] * dens, axis=0) / others
            np.testing.assert_allclose(mass, 1.0, atol=2e-5)  # float32 pool points and density


@cases("kumaraswamy")
def test_kumaraswamy_density_integrates_to_one(kind, kw, dim):
    """int_lo^{1-lo} f by quadrature after the substitutions s = log x on [lo, 1/2] and
    s = log(1 - x) on [1/2, 1 - lo], which turn the x^(a-1) and (1 - x^a)^(b-1) end singularities
    into smooth ~x^a, ~(1-x)^b integrands in s; plus the end pieces [0, lo], [1 - lo, 1] from the
    CDF F(x) = 1 - (1 - x^a)^b. Raw of scale 1.5 gives shapes on both sides of 1."""
    head = make_head(kind, dim, **kw)
    lo, half = 1e-4, N_POOL // 2
    s_nodes, s_weights = gauss_legendre(np.log(lo), np.log(0.5), half)
    y = np.exp(s_nodes)  # x on the left half, 1 - x on the right half
    x = np.concatenate([y, 1.0 - y])
    jac = np.concatenate([s_weights * y, s_weights * y])  # dx = x ds, resp. (1 - x) ds
    shapes = []
    for seed in SEEDS:
        raw = np.random.default_rng(300 + seed).normal(0.0, 1.5, (N_STATE, head.raw_size())).astype(np.float32)
        ref = ref_params(kind, kw, raw, dim)
        a, b = ref["a"], ref["b"]
        shapes.append(np.concatenate([a, b]))
        # Dimension d runs over the nodes, the other dimensions sit at x = 1/2.
        for d in range(dim):
            pool = np.zeros((N_POOL, N_STATE, dim))
            pool[..., d] = (2.0 * x - 1.0)[:, None]
            dens = np.exp(run(head, raw, pool=pool)["pool"])  # p(action) in action space [512, 8]
            others = np.exp(np.delete(kuma_log_unit(a, b, 0.5) - LN2, d, axis=1).sum(1))
            body = np.sum(jac[:, None] * 2.0 * dens, axis=0) / others  # da = 2 dx
            cdf = lambda v: -np.expm1(b[:, d] * np.log1p(-(v ** a[:, d])))
            tails = cdf(lo) + (1.0 - cdf(1.0 - lo))
            np.testing.assert_allclose(body + tails, 1.0, atol=3e-5)
    shapes = np.concatenate(shapes)
    assert shapes.min() < 0.5 and shapes.max() > 2.0  # both singular and vanishing ends were covered


@DENSITIES
@DISCRETE
def test_pseudo_density_inside_a_ball_is_eq9(kind, kw, dim, density):
    """Eq. 9 literally: sum_k p_k 1[a in B_delta(c_k)] per dim ("paper"; divided by 2 delta for
    "ball"), product over dims. Up to 11 bins the balls are disjoint (at 11 they touch), so the sum
    has exactly one term; from 12 on, points are kept to the part of the ball no other ball covers."""
    head = discrete_head(kind, dim, kw, density)
    c = centres(kw["n_bins"])
    reach = min(DELTA, (c[1] - c[0]) - DELTA)  # own-ball-only half-width
    for seed in SEEDS:
        rng = np.random.default_rng(400 + seed)
        raw = draw_raw(kind, head, rng)
        k = rng.integers(0, kw["n_bins"], (N_ACT, N_STATE, dim))
        actions = (c[k] + rng.uniform(-0.999, 0.999, k.shape) * reach).astype(np.float32)
        inside = np.abs(np.float64(actions)[..., None] - c) < DELTA  # [7, 8, D, K]
        assert np.all(inside.sum(-1) == 1)
        ref = ref_params(kind, kw, raw, dim)
        # log sum_k p_k 1[inside], in log space (bin masses of narrow discrete Gaussians underflow).
        per_dim = special.logsumexp(np.where(inside, np.broadcast_to(ref["log_probs"], inside.shape), -np.inf), -1)
        got = run(head, raw, actions=actions)["log_prob"]
        np.testing.assert_allclose(got, (per_dim - LOG_NORMALISER[density]).sum(-1), rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(
            got, (pick(ref["log_probs"], k) - LOG_NORMALISER[density]).sum(-1), rtol=1e-6, atol=1e-5
        )
        if density == "paper":  # a bin's mass: never above 1
            assert np.all(got <= 1e-6)


@DENSITIES
@DISCRETE
def test_pseudo_density_outside_every_ball_takes_the_nearest_ball(kind, kw, dim, density):
    head = discrete_head(kind, dim, kw, density)
    c = centres(kw["n_bins"])
    for seed in SEEDS:
        rng = np.random.default_rng(500 + seed)
        raw = draw_raw(kind, head, rng)
        # Coordinates in no ball (from 11 bins on only |a| > 1 + delta qualifies).
        pool = rng.uniform(-2.0, 2.0, 20000)
        pool = pool[np.min(np.abs(pool[:, None] - c), axis=1) > DELTA + 1e-4]
        actions = rng.choice(pool, (N_ACT, N_STATE, dim)).astype(np.float32)
        nearest = np.argmin(np.abs(np.float64(actions)[..., None] - c), axis=-1)
        ref = ref_params(kind, kw, raw, dim)
        got = run(head, raw, actions=actions)["log_prob"]
        np.testing.assert_allclose(
            got, (pick(ref["log_probs"], nearest) - LOG_NORMALISER[density]).sum(-1), rtol=1e-6, atol=1e-5
        )
        # Out-of-bounds actions score as their bound's ball (mapped into the support).
        inside_box = np.where(np.abs(actions) > 1, np.sign(actions), actions).astype(np.float32)
        np.testing.assert_allclose(got, run(head, raw, actions=inside_box)["log_prob"], rtol=1e-6, atol=1e-6)


@DENSITIES
@cases("categorical", "discrete_gaussian", min_bins=11)
def test_pseudo_density_overlapping_balls_nearest_centre_decides(kind, kw, dim, density):
    """Where balls overlap (12+ bins) or touch (11), the documented choice is the nearest centre's mass
    alone: no mass is counted twice (Eq. 9 taken literally would add both bins)."""
    c = centres(kw["n_bins"])
    spacing = c[1] - c[0]
    assert spacing <= 2 * DELTA + 1e-9
    head = discrete_head(kind, dim, kw, density)
    for seed in SEEDS:
        rng = np.random.default_rng(600 + seed)
        raw = draw_raw(kind, head, rng)
        k = rng.integers(0, kw["n_bins"] - 1, (N_ACT, N_STATE, dim))
        # Points inside (or, at 11 bins, on the boundary of) both B(c_k) and B(c_{k+1}).
        width = max(2 * DELTA - spacing, 0.0)
        actions = (c[k] + spacing - DELTA + rng.uniform(0.001, 0.999, k.shape) * width).astype(np.float32)
        a64 = np.float64(actions)
        near = np.abs(a64[..., None] - c) <= DELTA + 1e-6
        assert np.all(near.sum(-1) >= 2)
        ref = ref_params(kind, kw, raw, dim)
        nearest = np.argmin(np.abs(a64[..., None] - c), axis=-1)
        got = run(head, raw, actions=actions)["log_prob"]
        want = (pick(ref["log_probs"], nearest) - LOG_NORMALISER[density]).sum(-1)
        if width > 1e-9:  # at 11 bins the points sit on the cell boundary: either bin is acceptable
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-5)
        both = np.where(near, np.broadcast_to(ref["log_probs"], near.shape), -np.inf)
        literal = (special.logsumexp(both, axis=-1) - LOG_NORMALISER[density]).sum(-1)
        assert np.all(got <= literal + 1e-5 + 1e-6 * np.abs(literal))
        assert np.mean(got < literal - 1e-3) > 0.5


@DENSITIES
@DISCRETE
def test_bang_bang_and_bounds_score_the_end_bins(kind, kw, dim, density):
    head = discrete_head(kind, dim, kw, density)
    raw = draw_raw(kind, head, np.random.default_rng(9))
    ref = ref_params(kind, kw, raw, dim)
    actions = np.empty((N_ACT, N_STATE, dim), np.float32)
    actions[:3], actions[3:] = -1.0, 1.0  # exactly the bounds (bang-bang bins when n_bins = 2)
    got = run(head, raw, actions=actions)["log_prob"]
    for rows, k in ((slice(0, 3), 0), (slice(3, None), kw["n_bins"] - 1)):
        want = (ref["log_probs"][..., k] - LOG_NORMALISER[density]).sum(-1)
        np.testing.assert_allclose(got[rows], np.broadcast_to(want, got[rows].shape), rtol=1e-6, atol=1e-5)


def eq9_bin(a, c):
    """The bin whose mass Eq. 9 gives the coordinate a (a float), straight from the printed
    definition: the bins whose ball |a - c_k| <= DELTA holds a; that bin if there is exactly one;
    otherwise (no ball, or overlapping balls) the nearest centre. Returns (bin, number of balls)."""
    holding = [k for k, centre in enumerate(c) if abs(a - centre) <= DELTA]
    if len(holding) == 1:
        return holding[0], 1
    nearest = min(range(len(c)), key=lambda k: abs(a - c[k]))
    if abs(a) > 1.0:  # beyond the bounds the nearest centre is the end bin
        assert nearest == (0 if a < 0 else len(c) - 1)
    return nearest, len(holding)


def eq9_coordinates(rng, n_bins, size):
    """``size`` action coordinates covering every case of Eq. 9, shuffled: inside a ball, between
    balls (in no ball; from 11 bins the balls cover [-1, 1], so anywhere in the box there, in two
    or three balls at 21), exactly on the bounds, beyond them, and a few fixed outside points
    (-1.05 and 1.05 lie in the end balls)."""
    c = centres(n_bins)
    spacing = c[1] - c[0]
    n = size // 10
    k = rng.integers(0, n_bins, 4 * n)
    inside = c[k] + rng.uniform(-0.95, 0.95, 4 * n) * DELTA
    if spacing > 2 * DELTA:
        gap = rng.integers(0, n_bins - 1, 2 * n)
        between = c[gap] + DELTA + (spacing - 2 * DELTA) * rng.uniform(0.01, 0.99, 2 * n)
    else:
        between = rng.uniform(-1.0, 1.0, 2 * n)
    bounds = rng.choice([-1.0, 1.0], n)
    beyond = rng.choice([-1.0, 1.0], 2 * n) * rng.uniform(1.0, 4.0, 2 * n)
    fixed = np.resize([-3.7, 2.5, -1.05, 1.05], size - 9 * n)
    return rng.permutation(np.concatenate([inside, between, bounds, beyond, fixed])).astype(np.float32)


@functools.partial(jax.jit, static_argnums=(0, 1))
def eq9_scores(kind, n_bins, params, actions):
    """log_prob of actions [A, S, D] under both densities of one discrete head: {density: [A, S]}."""
    heads = [make_head(kind, actions.shape[-1], n_bins=n_bins, discrete_density=d) for d in DISCRETE_DENSITIES]
    return {head.discrete_density: head.log_prob(params, actions) for head in heads}


@pytest.mark.parametrize("dim", [1, 3])
@pytest.mark.parametrize("n_bins", [2, 5, 9, 11, 21])
@pytest.mark.parametrize("kind", ["categorical", "discrete_gaussian"])
def test_eq9_pseudo_density_brute_force(kind, n_bins, dim):
    """Eq. 9 as printed, by brute force in float64, one coordinate at a time: per dimension the mass
    of the bin whose ball holds the action (the nearest centre's if none or several do), product
    over dimensions. "paper" is that product, "ball" the product / (2 DELTA)^D. Bin masses come from
    fresh distribution parameters, turned into probabilities here in numpy."""
    c = centres(n_bins)
    n_states, n_actions = 4, 32
    for seed in (0, 1):
        rng = np.random.default_rng([n_bins, dim, seed, kind == "categorical"])
        if kind == "categorical":
            # Unnormalised logits: the head normalises them itself.
            params = {"logits": rng.normal(0.0, 2.0, (n_states, dim, n_bins)).astype(np.float32)}
            logits = np.float64(params["logits"])
            probs = np.exp(logits - logits.max(-1, keepdims=True))
        else:
            params = {
                "mean": rng.uniform(-1.5, 1.5, (n_states, dim)).astype(np.float32),
                "scale": rng.uniform(0.25, 2.0, (n_states, dim)).astype(np.float32),
            }
            energy = -((c - np.float64(params["mean"])[..., None]) ** 2) / (
                2 * np.float64(params["scale"])[..., None] ** 2
            )
            probs = np.exp(energy - energy.max(-1, keepdims=True))
        probs /= probs.sum(-1, keepdims=True)  # [S, D, K]
        actions = eq9_coordinates(rng, n_bins, n_actions * n_states * dim).reshape(n_actions, n_states, dim)

        mass = np.ones((n_actions, n_states))
        balls = np.zeros(actions.shape, int)
        for a, s, d in np.ndindex(*actions.shape):
            k, balls[a, s, d] = eq9_bin(float(actions[a, s, d]), c)
            mass[a, s] *= probs[s, d, k]
        got = jax.tree.map(lambda x: np.asarray(x, np.float64), eq9_scores(kind, n_bins, params, actions))
        np.testing.assert_allclose(got["paper"], np.log(mass), rtol=2e-6, atol=2e-5)
        np.testing.assert_allclose(got["ball"], np.log(mass / (2 * DELTA) ** dim), rtol=2e-6, atol=2e-5)

        # Every case of the definition was met.
        in_box = np.abs(actions) <= 1.0
        assert np.any(balls == 1) and np.any(actions == -1.0) and np.any(actions == 1.0)
        assert np.any(actions < -1.1) and np.any(actions > 1.1)  # beyond the bounds and every ball
        if c[1] - c[0] > 2 * DELTA:
            assert np.any((balls == 0) & in_box)  # between balls
        if n_bins == 21:
            assert np.any(balls >= 2)  # overlapping balls


@pytest.mark.parametrize("n_bins", [2, 5, 21])
def test_eq9_gradient_counts_the_picked_bins(n_bins):
    """The M-step differentiates Eq. 9 through the bin log-probabilities: with E-step samples
    [N, S, D] scored against parameters [S, D, K], d sum_n log p(a_n) / d log p[s, d, k] is the
    number of samples whose coordinate d falls to bin k (brute force, one coordinate at a time)."""
    c = centres(n_bins)
    rng = np.random.default_rng([n_bins, 7])
    n_samples, n_states, dim = 16, 5, 3
    log_probs = rng.normal(0.0, 1.0, (n_states, dim, n_bins)).astype(np.float32)
    actions = eq9_coordinates(rng, n_bins, n_samples * n_states * dim).reshape(n_samples, n_states, dim)
    counts = np.zeros(log_probs.shape)
    for n, s, d in np.ndindex(*actions.shape):
        counts[s, d, eq9_bin(float(actions[n, s, d]), c)[0]] += 1
    grad = jax.grad(lambda lp: pseudo_log_density(lp, jnp.asarray(actions, jnp.float32)).sum())(log_probs)
    np.testing.assert_array_equal(np.asarray(grad), counts)


@functools.cache
def producible_coordinates():
    """Action coordinates any head can produce: samples of every case with extreme and ordinary
    parameters (unbounded Gaussians, Kumaraswamy at the clip points, bin values), plus the bounds."""
    values = [np.array([-1.0, 1.0, -0.99999994, 0.99999994, -1.0 + 2e-6, 1.0 - 2e-6, 0.0])]
    for i, (kind, kw, dim) in enumerate(CASES):
        head = make_head(kind, dim, **kw)
        raw = np.random.default_rng(i).normal(0.0, 4.0, (N_SAMPLE, head.raw_size())).astype(np.float32)
        raw[:32], raw[32:64] = -30.0, 30.0  # the smallest and largest scales / shapes allowed
        values.append(sample(head, key(i), raw).ravel())
    values = np.concatenate(values).astype(np.float64)
    assert np.any(values == 1.0) and np.any(values == -1.0)
    assert np.any((np.abs(values) > 0.9999) & (np.abs(values) < 1.0))  # Kumaraswamy near the ends
    assert np.any(values > 10.0) and np.any(values < -10.0)  # Gaussians far beyond the bounds
    return values


@ALL
def test_every_head_scores_every_producible_action_safely(kind, kw, dim):
    """E-step samples, replayed actions and Retrace ratios come from the whole mixture: every head
    scores every action any head can produce, with finite gradients. The log-density is finite
    wherever the head has support: everywhere for the Gaussian and (by Eq. 9's mapping) the
    discrete heads; inside [-1, 1]^D, the ends included, for the Kumaraswamy, which gives exactly
    -inf (density 0) to an action further outside in any dimension."""
    coords = producible_coordinates()
    rng = np.random.default_rng(13)
    ends = coords[np.abs(coords) > 0.999]
    pool = np.concatenate(
        [rng.choice(coords, (N_POOL // 2, N_STATE, dim)), rng.choice(ends, (N_POOL - N_POOL // 2, N_STATE, dim))]
    )
    head = make_head(kind, dim, **kw)
    raw = rng.normal(0.0, 4.0, (N_STATE, head.raw_size()))
    raw[:2], raw[2:4] = -30.0, 30.0
    out = run(head, raw, pool=pool)
    inside = np.all(np.abs(pool) <= 1.0 + KUMA_EPS, axis=-1)  # [N_POOL, N_STATE]
    assert inside.any() and not inside.all()
    if kind == "kumaraswamy":
        assert np.all(np.isfinite(out["pool"][inside]))
        assert np.all(out["pool"][~inside] == -np.inf)
    else:
        assert np.all(np.isfinite(out["pool"]))
    for group, g in out["pool_grad"].items():
        assert np.all(np.isfinite(g)), group


@pytest.mark.parametrize("dim", [1, 3])
def test_kumaraswamy_outside_its_support_against_the_exact_value(dim):
    """log f at fresh random actions: the float64 density inside the box (the ends moved in by
    1e-6), -inf outside it by more than 1e-6 in any one dimension; with support "clip", every
    action is scored at its clipped point (the ablation's former behaviour)."""
    rng = np.random.default_rng(dim)
    head, clipped = make_head("kumaraswamy", dim), make_head("kumaraswamy", dim, bounded_support="clip")
    raw = rng.normal(0.0, 1.0, (N_STATE, head.raw_size()))
    actions = rng.uniform(-0.999, 0.999, (N_POOL, N_STATE, dim))
    out_dim = rng.integers(0, dim, (N_POOL // 2, N_STATE))
    beyond = rng.choice([-1.0, 1.0], (N_POOL // 2, N_STATE)) * rng.uniform(1.0 + 1e-5, 3.0, (N_POOL // 2, N_STATE))
    np.put_along_axis(actions[: N_POOL // 2], out_dim[..., None], beyond[..., None], axis=-1)
    actions[-8:] = rng.choice([-1.0, 1.0], (8, N_STATE, dim))  # bang-bang ends: inside, moved in
    a, b = (softplus(raw[:, :dim]) / LN2 + 1e-2, softplus(raw[:, dim:]) / LN2 + 1e-2)

    def density(action):  # x as the float32 head clips it (at 1 - 1e-6 float32 and float64 differ by 1%)
        x = np.float64(
            np.clip(
                (np.float32(action) + np.float32(1)) / np.float32(2), np.float32(KUMA_EPS), np.float32(1 - KUMA_EPS)
            )
        )
        return (np.log(a * b) + (a - 1) * np.log(x) + (b - 1) * np.log1p(-(x**a)) - LN2).sum(-1)

    got = run(head, raw, pool=actions)["pool"]
    assert np.all(got[: N_POOL // 2] == -np.inf)
    np.testing.assert_allclose(got[N_POOL // 2 :], density(actions[N_POOL // 2 :]), rtol=1e-4, atol=1e-3)
    got_clip = run(clipped, raw, pool=actions)["pool"]
    np.testing.assert_allclose(got_clip, density(actions), rtol=1e-4, atol=1e-3)


# ----- KL ------------------------------------------------------------------------------------------
@ALL
def test_kl_zero_for_equal_and_positive_for_different_params(kind, kw, dim):
    head = make_head(kind, dim, **kw)
    for seed in SEEDS:
        rng = np.random.default_rng(700 + seed)
        raw = draw_raw(kind, head, rng)
        raw_q = raw + rng.normal(0.0, 0.25 if kind == "kumaraswamy" else 0.7, raw.shape)
        out = run(head, raw, raw_q)
        # One KL per action dimension (the M-step constrains each dimension on its own).
        assert out["kl_self"].shape == out["kl"].shape == (N_STATE, dim)
        np.testing.assert_allclose(out["kl_self"], 0.0, atol=1e-6)
        assert np.all(np.isfinite(out["kl"]))
        # Saturated discrete Gaussians (tiny scale, mean beyond the bins) may be one-hot under both.
        assert np.all(out["kl"] >= -1e-7), out["kl"]
        assert np.mean(out["kl"] > 1e-5) >= 0.75, out["kl"]


@ALL
def test_kl_of_one_group_equals_the_full_kl(kind, kw, dim):
    """kl(p, q, group): q is p with one group changed (the decoupled M-step's terms); a head may
    skip what cancels (the Kumaraswamy's b alone is closed form), but not change the value. Its
    gradient in q's changed group is the full KL's too."""
    head = make_head(kind, dim, **kw)
    for seed in SEEDS:
        rng = np.random.default_rng(900 + seed)
        p = head.params(jnp.asarray(draw_raw(kind, head, rng)))
        other = head.params(jnp.asarray(draw_raw(kind, head, rng)))
        for group in head.groups:

            def kl(value, group_hint):
                return head.kl(p, dict(p, **{group: value}), group_hint)

            got, want = kl(other[group], group), kl(other[group], None)
            assert got.shape == want.shape == (N_STATE, dim)
            np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-6)
            grad = lambda hint: jax.grad(lambda v: jnp.sum(kl(v, hint)))(other[group])
            np.testing.assert_allclose(grad(group), grad(None), rtol=2e-4, atol=1e-5)


def test_kumaraswamy_kl_of_b_alone_keeps_its_precision_for_small_changes():
    """The KL of a change in b alone, against the same quadrature rule in float64: a change of 1%
    (a KL of ~5e-5) keeps 3 significant digits where the difference of two logs keeps none."""
    from hmp.heads.kumaraswamy import _NODES, _WEIGHTS

    rng = np.random.default_rng(5)
    head = make_head("kumaraswamy", 1)
    a, b_p = rng.uniform(0.5, 3.0, (2, 500, 1))
    b_q = b_p * np.exp(rng.normal(0.0, 0.01, b_p.shape))
    p = {"a": jnp.asarray(a, jnp.float32), "b": jnp.asarray(b_p, jnp.float32)}
    got = np.asarray(head.kl(p, dict(p, b=jnp.asarray(b_q, jnp.float32)), "b"), np.float64)
    b_p, b_q = np.asarray(b_p, np.float32).astype(np.float64), np.asarray(b_q, np.float32).astype(np.float64)
    mean_y = np.log1p(-(_NODES + 1.0) / 2.0) @ (_WEIGHTS / 2.0) / b_p  # the rule's E[log(1 - x^a)]
    want = np.log(b_p / b_q) + (b_p - b_q) * mean_y
    np.testing.assert_allclose(got, want, rtol=2e-3, atol=1e-12)


@cases("gaussian")
def test_gaussian_kl_matches_closed_form_and_monte_carlo(kind, kw, dim):
    head = make_head(kind, dim, **kw)
    for seed in SEEDS:
        rng = np.random.default_rng(800 + seed)
        raw = draw_raw(kind, head, rng)
        raw_q = (raw + rng.normal(0.0, 0.5, raw.shape)).astype(np.float32)
        got = run(head, raw, raw_q)["kl"]
        assert got.shape == (N_STATE, dim)
        rp, rq = ref_params(kind, kw, raw, dim), ref_params(kind, kw, raw_q, dim)
        closed = (
            np.log(rq["scale"] / rp["scale"])
            + (rp["scale"] ** 2 + (rp["mean"] - rq["mean"]) ** 2) / (2 * rq["scale"] ** 2)
            - 0.5
        )  # [8, D]
        np.testing.assert_allclose(got, closed, rtol=1e-4, atol=1e-6)
        # Monte-Carlo with samples from p (the unclipped normal): the direction is KL(p || q), per
        # dimension, and the dimensions' sum is the KL of the whole (factorised) distribution.
        n = 100_000
        x = rp["mean"] + rp["scale"] * rng.standard_normal((n,) + rp["mean"].shape)
        ratio = stats.norm.logpdf(x, rp["mean"], rp["scale"]) - stats.norm.logpdf(
            x, rq["mean"], rq["scale"]
        )  # [n, 8, D]
        se = ratio.std(0) / np.sqrt(n)
        assert np.all(np.abs(got - ratio.mean(0)) < 5 * se), (got, ratio.mean(0), se)
        total = ref_log_prob(kind, rp, x) - ref_log_prob(kind, rq, x)  # [n, 8]
        assert np.all(np.abs(got.sum(-1) - total.mean(0)) < 5 * total.std(0) / np.sqrt(n))


@DISCRETE
def test_discrete_kl_is_exact_categorical_kl_over_bins(kind, kw, dim):
    head = make_head(kind, dim, **kw)
    for seed in SEEDS:
        rng = np.random.default_rng(900 + seed)
        raw = draw_raw(kind, head, rng)
        raw_q = (raw + rng.normal(0.0, 0.7, raw.shape)).astype(np.float32)
        got = run(head, raw, raw_q)["kl"]
        assert got.shape == (N_STATE, dim)
        rp, rq = ref_params(kind, kw, raw, dim), ref_params(kind, kw, raw_q, dim)
        exact = np.sum(rp["probs"] * (rp["log_probs"] - rq["log_probs"]), axis=-1)  # [8, D]
        np.testing.assert_allclose(got, exact, rtol=1e-4, atol=1e-6)
        # Monte-Carlo over the categorical: bins drawn (numpy, inverse CDF) from p's bin masses and
        # scored by bin log-masses -- an estimate of the KL over bins, not of a pseudo-density.
        n = 40_000
        u = rng.random((n,) + rp["probs"].shape[:-1])  # [n, 8, D]
        k = np.minimum((u[..., None] > np.cumsum(rp["probs"], -1)).sum(-1), kw["n_bins"] - 1)
        ratio = pick(rp["log_probs"], k) - pick(rq["log_probs"], k)  # [n, 8, D]
        se = ratio.std(0) / np.sqrt(n)
        # Per dimension some bin masses are near one-hot: every draw is the same bin (se ~ 0), bins
        # of mass < 1e-6 are never drawn, and the KL is float32: 1e-5 (relative from 1) covers that.
        assert np.all(np.abs(got - ratio.mean(0)) < 5 * se + 1e-5 * (1.0 + np.abs(got)))


def kuma_monte_carlo_kl(rng, rp, rq, n):
    """KL(p || q) per dimension [..., D] by exact inverse-CDF sampling from p, evaluated in log space
    in float64 (log x = log(1 - (1 - u)^(1/b)) / a), so that no sample is clipped or underflows."""
    u = rng.uniform(size=(n,) + rp["a"].shape)
    y = np.log1p(-u) / rp["b"]  # log (1 - u)^(1/b) = log(1 - x^a) < 0

    def log1mexp(v):  # log(1 - e^v) for v < 0, each branch where it is accurate
        with np.errstate(divide="ignore"):
            return np.where(v > -LN2, np.log(-np.expm1(v)), np.log1p(-np.exp(v)))

    log_x = log1mexp(y) / rp["a"]
    log_f = lambda a, b, log_one_minus_xa: np.log(a) + np.log(b) + (a - 1.0) * log_x + (b - 1.0) * log_one_minus_xa
    ratio = log_f(rp["a"], rp["b"], y) - log_f(rq["a"], rq["b"], log1mexp(rq["a"] * log_x))  # [n, ..., D]
    return ratio.mean(0), ratio.std(0) / np.sqrt(n)


@cases("kumaraswamy")
def test_kumaraswamy_kl_matches_large_monte_carlo(kind, kw, dim):
    head = make_head(kind, dim, **kw)
    for seed in (0, 1):
        rng = np.random.default_rng(1000 + seed)
        raw = draw_raw(kind, head, rng)
        raw_q = (raw + rng.normal(0.0, 0.3, raw.shape)).astype(np.float32)
        got = run(head, raw, raw_q)["kl"]
        assert got.shape == (N_STATE, dim)
        mc, se = kuma_monte_carlo_kl(rng, ref_params(kind, kw, raw, dim), ref_params(kind, kw, raw_q, dim), 200_000)
        # 5 MC standard errors, plus 2e-4 for the float32 64-node quadrature itself (measured against
        # adaptive float64 quadrature: ~1e-4 per dimension for these shapes).
        assert np.all(np.abs(got - mc) < 5 * se + 2e-4), (got, mc, se)


# Small shapes pile mass at an end of [0, 1]; the KL must stay exact there (log-space quadrature).
def test_kumaraswamy_kl_small_shapes():
    kind, kw, dim = CASES[2]
    assert (kind, dim) == ("kumaraswamy", 1)
    head = make_head(kind, dim, **kw)
    pairs = np.array(
        [  # (a_p, b_p, a_q, b_q)
            (0.2, 1.0, 0.3, 1.0),  # power law x^a: KL = log(a_p / a_q) - 1 + a_q / a_p = 0.0945
            (0.1, 0.1, 0.15, 0.12),
            (0.3, 0.5, 0.5, 0.4),
            (2.0, 0.2, 2.5, 0.25),
            (0.25, 2.0, 0.3, 3.0),
        ]
        + [(1.0, 1.0, 1.5, 1.5)] * 3
    )  # padding to 8 states
    to_raw = lambda v: inverse_scaled_softplus(v, kw["c_ini"], 1e-2)
    got = run(head, to_raw(pairs[:, :2]), to_raw(pairs[:, 2:]))["kl"][:5]  # [5, D = 1]
    assert got.shape == (5, 1)
    mc, se = kuma_monte_carlo_kl(
        np.random.default_rng(0),
        {"a": pairs[:5, :1], "b": pairs[:5, 1:2]},
        {"a": pairs[:5, 2:3], "b": pairs[:5, 3:4]},
        200_000,
    )
    power_law = np.log(0.2 / 0.3) - 1.0 + 0.3 / 0.2
    assert abs(mc[0, 0] - power_law) < 5 * se[0, 0]  # the reference itself
    assert np.all(got >= 0.0), got
    assert np.all(np.abs(got - mc) < 5 * se + 2e-4), (got, mc, se)


# ----- mode ----------------------------------------------------------------------------------------
@cases("gaussian")
def test_gaussian_mode_maximises_density_on_the_action_box(kind, kw, dim):
    head = make_head(kind, dim, **kw)
    grid = np.linspace(-1.0, 1.0, 4001)  # spacing 5e-4
    for seed in SEEDS:
        raw = draw_raw(kind, head, np.random.default_rng(1100 + seed), scale=1.5)
        ref = ref_params(kind, kw, raw, dim)
        out = run(head, raw)
        per_dim = stats.norm.logpdf(grid[:, None, None], ref["mean"], ref["scale"])  # [G, 8, D]
        np.testing.assert_allclose(out["mode"], grid[np.argmax(per_dim, 0)], atol=2.6e-4)
        grid_best = per_dim.max(0).sum(-1)
        assert np.all(out["log_prob_mode"] >= grid_best - 1e-5 - 1e-6 * np.abs(grid_best))


@cases("kumaraswamy")
def test_kumaraswamy_mode_maximises_density(kind, kw, dim):
    head = make_head(kind, dim, **kw)
    # A fine grid on the clipped support, dense (log-spaced) near the ends where the density peaks
    # for shapes below 1.
    ends = np.geomspace(KUMA_EPS, 0.01, 400)
    x = np.unique(np.concatenate([ends, np.linspace(0.0, 1.0, 20001)[1:-1], 1.0 - ends]))
    regimes = set()
    for seed in range(4):
        raw = np.random.default_rng(1200 + seed).normal(0.0, 1.5, (N_STATE, head.raw_size())).astype(np.float32)
        ref = ref_params(kind, kw, raw, dim)
        a, b = ref["a"], ref["b"]  # [8, D]
        regimes |= set(zip((a > 1).ravel(), (b > 1).ravel()))
        mode = run(head, raw)["mode"]
        assert np.all(np.abs(mode) <= 1.0)
        dens = kuma_log_unit(a[..., None], b[..., None], x)  # [8, D, G]
        # An end mode is the clip point +-(1 - 2 eps), which float32 holds only to ~1e-7: snap it.
        x_mode = np.clip((mode + 1) / 2, KUMA_EPS, 1 - KUMA_EPS)
        x_mode = np.where(x_mode < 1e-5, KUMA_EPS, np.where(x_mode > 1 - 1e-5, 1 - KUMA_EPS, x_mode))
        best = dens.max(-1)
        # The float32 mode at a log-density up to ~15: 1e-4 relative.
        assert np.all(kuma_log_unit(a, b, x_mode) >= best - 1e-4 * np.maximum(1.0, np.abs(best))), (a, b)
        inside = (a > 1.05) & (b > 1.05)
        np.testing.assert_allclose(x_mode[inside], x[np.argmax(dens, -1)][inside], atol=1e-3)
        # The closed form of the interior mode ((a - 1) / (a b - 1))^(1/a).
        np.testing.assert_allclose(x_mode[inside], ((a - 1) / (a * b - 1))[inside] ** (1 / a[inside]), rtol=1e-4)
    assert regimes == {(True, True), (True, False), (False, True), (False, False)}


@DISCRETE
def test_discrete_mode_is_most_probable_bin(kind, kw, dim):
    head = make_head(kind, dim, **kw)
    for seed in SEEDS:
        raw = draw_raw(kind, head, np.random.default_rng(1300 + seed), scale=1.5)
        ref = ref_params(kind, kw, raw, dim)
        out = run(head, raw)
        np.testing.assert_allclose(out["mode"], centres(kw["n_bins"])[np.argmax(ref["probs"], -1)], atol=1e-6)
        # ... and maximises the pseudo-density (Eq. 9: the largest bin mass per dimension).
        want = ref["log_probs"].max(-1).sum(-1)
        np.testing.assert_allclose(out["log_prob_mode"], want, rtol=1e-6, atol=1e-5)


# ----- median ----------------------------------------------------------------------------------------
@ALL
def test_median_splits_the_executed_actions_mass_in_half(kind, kw, dim):
    """Per dimension, against float64: the Kumaraswamy's median solves F(x) = 1/2; the Gaussian's
    is clip(mean), the executed action's median; a discrete head's is the first bin whose
    cumulative mass reaches 1/2. Unlike the mode, the Kumaraswamy's stays inside the range."""
    head = make_head(kind, dim, **kw)
    rng = np.random.default_rng(31)
    raw = rng.normal(0.0, 2.0, (N_STATE, head.raw_size())).astype(np.float32)
    p = head.params(jnp.asarray(raw))
    got = np.asarray(head.median(p), np.float64)
    assert got.shape == (N_STATE, dim)
    if kind == "kumaraswamy":
        a, b = (np.float64(p["a"]), np.float64(p["b"]))
        x = (got + 1.0) / 2.0
        interior = (x > 1e-4) & (x < 1.0 - 1e-4)  # nearer an end, float32 and the 1e-6 clip decide
        assert interior.mean() > 0.8
        np.testing.assert_allclose((1.0 - (1.0 - x**a) ** b)[interior], 0.5, atol=2e-4)
        assert np.all(np.abs(got) < 1.0)
    elif kind == "gaussian":
        np.testing.assert_allclose(got, np.clip(np.float64(p["mean"]), -1, 1), rtol=1e-6)
    else:
        log_probs = np.float64(
            head.bin_log_probs(p) if kind == "discrete_gaussian" else jax.nn.log_softmax(p["logits"], axis=-1)
        )
        cdf = np.cumsum(np.exp(log_probs), -1)
        want = centres(kw["n_bins"])[np.minimum((cdf < 0.5).sum(-1), kw["n_bins"] - 1)]
        np.testing.assert_allclose(got, want, atol=1e-6)
