"""MPO losses: E-step weights and temperature dual (Eqs. 4-5), decoupled M-step (Eq. 8), duals and
the out-of-bounds action penalty, against float64 numpy computations on fresh random inputs.

Each group of checks runs through one jitted function at fixed shapes (one compilation each).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy import special

from hmp import losses
from hmp.heads import make_head
from hmp.mixture import Mixture

N, B, D = 6, 5, 2
SEEDS = [0, 1, 2, 3]


def softplus(x):
    return np.logaddexp(0.0, x)


def sigmoid(x):
    return special.expit(x)


# ----- E-step --------------------------------------------------------------------------------------
@jax.jit
def e_step_eval(q, raw_temperature, epsilon, mask):
    (loss, weights), (g_raw, g_q) = jax.value_and_grad(
        lambda r, q_: losses.e_step(q_, r, epsilon, mask)[::-1], argnums=(0, 1), has_aux=True
    )(raw_temperature, q)
    g_weights = jax.grad(lambda r, q_: jnp.sum(losses.e_step(q_, r, epsilon, mask)[0] * q_), argnums=(0, 1))(
        raw_temperature, q
    )
    return weights, loss, g_raw, g_q, g_weights


def dual_g(eta, q, epsilon, mask):
    """g(eta) = eta eps + eta mean_B log mean_N exp(q / eta), masked mean over states (float64)."""
    lme = special.logsumexp(q / eta, axis=0) - np.log(q.shape[0])
    return eta * epsilon + eta * np.sum(lme * mask) / mask.sum()


def random_e_step_inputs(seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(0.0, rng.uniform(0.1, 5.0), (N, B)) + rng.normal(0.0, 10.0, (1, B))
    raw = rng.normal(0.0, 1.0)
    epsilon = rng.uniform(0.01, 0.5)
    mask = (rng.random(B) < 0.7).astype(np.float64)
    mask[0] = 1.0
    return q, raw, epsilon, mask


def call_e_step(q, raw, epsilon, mask):
    out = e_step_eval(*(jnp.asarray(x, jnp.float32) for x in (q, raw, epsilon, mask)))
    return jax.tree.map(lambda x: np.asarray(x, np.float64), out)


@pytest.mark.parametrize("seed", SEEDS)
def test_e_step_weights_are_softmax_of_q_over_temperature(seed):
    q, raw, epsilon, mask = random_e_step_inputs(seed)
    weights, loss, _, g_q, g_weights = call_e_step(q, raw, epsilon, mask)
    eta = softplus(raw) + 1e-8
    q32 = np.float64(np.float32(q))
    # float32 exp of arguments |q| / eta up to ~2e2: relative error ~2e2 * 6e-8 = 1.2e-5.
    np.testing.assert_allclose(weights, special.softmax(q32 / eta, axis=0), rtol=5e-5, atol=1e-7)
    np.testing.assert_allclose(weights.sum(0), 1.0, rtol=1e-6)
    np.testing.assert_allclose(loss, dual_g(eta, q32, epsilon, mask), rtol=1e-5, atol=1e-5)
    # Neither the weights nor the dual send gradient into the critic values, nor the weights into eta.
    assert np.all(g_q == 0.0)
    assert g_weights[0] == 0.0  # d sum(w q)/d eta = 0 and d sum(w q)/dq = w: w is a constant
    np.testing.assert_allclose(g_weights[1], weights, rtol=5e-5, atol=1e-9)


@pytest.mark.parametrize("seed", SEEDS)
def test_temperature_dual_gradient_is_eq5(seed):
    q, raw, epsilon, mask = random_e_step_inputs(seed)
    q = np.float64(np.float32(q))
    weights, _, g_raw, _, _ = call_e_step(q, raw, epsilon, mask)
    eta = softplus(raw) + 1e-8
    # Central finite difference of g in float64 (truncation error ~ h^2 g''' ~ 1e-10), times the
    # chain-rule factor d eta / d raw = sigmoid(raw).
    h = 1e-5 * eta
    fd = (dual_g(eta + h, q, epsilon, mask) - dual_g(eta - h, q, epsilon, mask)) / (2 * h)
    # The analytic form: dg/deta = eps - mean_B KL(w || uniform).
    w = special.softmax(q / eta, axis=0)
    kl_uniform = np.sum(w * np.log(w * N), axis=0)
    analytic = epsilon - np.sum(kl_uniform * mask) / mask.sum()
    np.testing.assert_allclose(fd, analytic, rtol=1e-6, atol=1e-8)
    # float32 gradient of terms up to |q| / eta ~ 2e2 that cancel: 1e-4 relative, 5e-5 absolute.
    np.testing.assert_allclose(g_raw, analytic * sigmoid(raw), rtol=1e-4, atol=5e-5)


@pytest.mark.parametrize("seed", SEEDS)
def test_temperature_gradient_sign_follows_the_kl_constraint(seed):
    """KL(q || pi) of the non-parametric weights from uniform above epsilon -> dg/deta < 0, so a
    gradient step raises eta (flatter weights); below epsilon -> eta falls."""
    q, raw, _, mask = random_e_step_inputs(seed)
    q = np.float64(np.float32(q))
    eta = softplus(raw) + 1e-8
    w = special.softmax(q / eta, axis=0)
    kl = np.sum(np.sum(w * np.log(w * N), axis=0) * mask) / mask.sum()
    assert kl > 1e-3  # the draw is informative
    for epsilon, sign in ((0.5 * kl, -1.0), (2.0 * kl, 1.0)):
        _, _, g_raw, _, _ = call_e_step(q, raw, epsilon, mask)
        assert np.sign(g_raw) == sign, (kl, epsilon, g_raw)
        # One small gradient step moves eta the way the constraint asks.
        raw_next = raw - 1e-2 * g_raw
        assert (softplus(raw_next) - eta) * sign < 0


# ----- action penalty -------------------------------------------------------------------------------
@jax.jit
def penalty_eval(actions, raw_temperature, epsilon, mask):
    return losses.action_penalty_weights(actions, raw_temperature, epsilon, mask)


@pytest.mark.parametrize("seed", SEEDS)
def test_action_penalty_weights(seed):
    rng = np.random.default_rng(50 + seed)
    raw, epsilon, mask = rng.normal(), 0.1, np.ones(B, np.float32)
    eta = softplus(raw) + 1e-8
    # Inside the bounds (bounds included): uniform weights, and the dual reduces to eta * eps.
    inside = rng.uniform(-1.0, 1.0, (N, B, D)).astype(np.float32)
    inside[0, 0] = 1.0
    weights, loss = map(np.asarray, penalty_eval(inside, np.float32(raw), np.float32(epsilon), mask))
    np.testing.assert_allclose(weights, 1.0 / N, rtol=1e-6)
    np.testing.assert_allclose(loss, eta * epsilon, rtol=1e-5)
    # Increasingly out of bounds along the sample axis: strictly decreasing weights, equal to the
    # softmax of minus the distance to the box over eta. a_d = s_d (1 + e u_d) with u a random
    # non-negative unit vector is at distance e from the box.
    excess = np.sort(rng.uniform(0.0, 2.0, (N, B)), axis=0)
    excess[0] = 0.0
    u = np.abs(rng.normal(size=(N, B, D)))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    actions = (rng.choice([-1.0, 1.0], (N, B, D)) * (1.0 + excess[..., None] * u)).astype(np.float32)
    dist = np.linalg.norm(np.float64(actions) - np.clip(np.float64(actions), -1, 1), axis=-1)
    np.testing.assert_allclose(dist, excess, rtol=1e-5, atol=1e-6)
    weights, _ = map(np.asarray, penalty_eval(actions, np.float32(raw), np.float32(epsilon), mask))
    assert np.all(np.diff(weights, axis=0) < 0)
    np.testing.assert_allclose(weights, special.softmax(-dist / eta, axis=0), rtol=1e-5, atol=1e-7)


# ----- M-step duals ---------------------------------------------------------------------------------
NAMES = ("selector", "c0.mean", "c0.scale", "c1.a")


@jax.jit
def m_step_eval(terms, weights, raw_multipliers, bounds, mask):
    def policy(t, r):
        return losses.m_step(t, weights, r, bounds, mask)[0]

    def dual(t, r):
        return losses.m_step(t, weights, r, bounds, mask)[1]

    out = losses.m_step(terms, weights, raw_multipliers, bounds, mask)
    return (
        out,
        jax.grad(policy, argnums=(0, 1))(terms, raw_multipliers),
        jax.grad(dual, argnums=(0, 1))(terms, raw_multipliers),
    )


@pytest.mark.parametrize("seed", SEEDS)
def test_m_step_losses_and_dual_gradients(seed):
    """The selector's KL [B] has one multiplier; a component group's KL [B, D] one per dimension,
    each dimension's mean KL held to the bound on its own."""
    rng = np.random.default_rng(70 + seed)
    shape = {n: (B,) if n == "selector" else (B, D) for n in NAMES}
    terms = {n: (rng.normal(-1.0, 1.0, (N, B)), rng.uniform(0.0, 0.2, shape[n])) for n in NAMES}
    weights = special.softmax(rng.normal(size=(N, B)), axis=0)
    mask = (rng.random(B) < 0.7).astype(np.float64)
    mask[0] = 1.0
    raw_mult = {n: rng.normal(size=shape[n][1:]) for n in NAMES}
    valid = mask.sum()
    mean_kl = {n: np.tensordot(mask, terms[n][1], axes=(0, 0)) / valid for n in NAMES}  # [] or [D]
    # Per group and dimension, the bound below the mean KL (constraint violated) or above it.
    bounds = {n: float(np.mean(mean_kl[n])) * (0.5 if i % 2 == 0 else 2.0) for i, n in enumerate(NAMES)}

    def f32(tree):
        return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), tree)

    (policy_loss, dual_loss, kls), (gp_terms, gp_raw), (gd_terms, gd_raw) = jax.tree.map(
        lambda x: np.asarray(x, np.float64),
        m_step_eval(f32(terms), f32(weights), f32(raw_mult), f32(bounds), f32(mask)),
    )
    mult = {n: softplus(raw_mult[n]) + 1e-8 for n in NAMES}
    nll = {n: -np.sum(np.sum(weights * terms[n][0], 0) * mask) / valid for n in NAMES}
    np.testing.assert_allclose(policy_loss, sum(nll[n] + np.sum(mult[n] * mean_kl[n]) for n in NAMES), rtol=1e-5)
    np.testing.assert_allclose(
        dual_loss, sum(np.sum(mult[n] * (bounds[n] - mean_kl[n])) for n in NAMES), rtol=1e-5, atol=1e-7
    )
    for n in NAMES:
        assert kls[n].shape == shape[n][1:]
        np.testing.assert_allclose(kls[n], mean_kl[n], rtol=1e-5)
        # The multipliers learn from the dual only; the policy loss sees them stopped ...
        assert np.all(gp_raw[n] == 0.0)
        # ... and the dual sees the KL stopped and no log-likelihood at all.
        assert np.all(gd_terms[n][0] == 0.0) and np.all(gd_terms[n][1] == 0.0)
        # d dual / d raw_d = sigmoid(raw_d) (eps - KL_d): negative (multiplier grows) iff KL_d > bound.
        np.testing.assert_allclose(gd_raw[n], sigmoid(raw_mult[n]) * (bounds[n] - mean_kl[n]), rtol=1e-4, atol=1e-8)
        np.testing.assert_array_equal(np.sign(gd_raw[n]), np.where(mean_kl[n] > bounds[n], -1.0, 1.0))
        # The policy loss: weighted NLL and multiplier-weighted KL, over valid states only; a
        # dimension's KL is weighted by that dimension's multiplier.
        np.testing.assert_allclose(gp_terms[n][0], -weights * mask / valid, rtol=1e-5, atol=1e-8)
        want = (mult[n] * mask[:, None] if n != "selector" else mult[n] * mask) / valid
        np.testing.assert_allclose(gp_terms[n][1], want, rtol=1e-5, atol=1e-8)


def test_per_dimension_multipliers_hold_each_dimension_to_its_own_bound():
    """A Gaussian fitted by the decoupled M-step against a fixed target N(0, 1) and Q = 4 a_0 + a_1:
    the unconstrained fit would move dimension 0 far more than dimension 1. With one multiplier per
    dimension, primal-dual descent ends with each dimension's mean KL at its own bound, not one
    dimension taking the budget of the others; dimension 2 (no signal) stays inside."""
    dim, n, eps = 3, 64, 2.5e-3
    mixture = Mixture((make_head("gaussian", dim),))
    rng = np.random.default_rng(5)
    target = {
        "selector": jnp.zeros((B, 1)),
        "components": ({"mean": jnp.zeros((B, dim)), "scale": jnp.ones((B, dim))},),
    }
    actions = jnp.asarray(rng.normal(size=(n, B, dim)), jnp.float32)
    q = 4.0 * actions[..., 0] + actions[..., 1]  # [N, B]
    weights, _ = losses.e_step(q, jnp.float32(0.0), 0.1, jnp.ones(B))
    bounds = {"selector": 1e-3, "c0.mean": eps, "c0.scale": 1e-6}
    mask = jnp.ones(B)

    def objective(online_raw, raw_mult):
        online = {
            "selector": target["selector"],
            "components": ({"mean": online_raw["mean"], "scale": jax.nn.softplus(online_raw["scale"]) / jnp.log(2.0)},),
        }
        terms = losses.decoupled_terms(mixture, online, target, actions)
        return losses.m_step(terms, weights, raw_mult, bounds, mask)

    opt_policy, opt_dual = optax.adam(1e-3), optax.adam(1e-2)

    @jax.jit
    def run(online_raw, raw_mult):
        def step(carry, _):
            online_raw, raw_mult, s_p, s_d = carry
            g_p = jax.grad(lambda o: objective(o, raw_mult)[0])(online_raw)
            g_d = jax.grad(lambda r: objective(online_raw, r)[1])(raw_mult)
            u_p, s_p = opt_policy.update(g_p, s_p)
            u_d, s_d = opt_dual.update(g_d, s_d)
            raw_mult = jax.tree.map(lambda x: jnp.maximum(x, -18.0), optax.apply_updates(raw_mult, u_d))
            return (optax.apply_updates(online_raw, u_p), raw_mult, s_p, s_d), None

        carry = (online_raw, raw_mult, opt_policy.init(online_raw), opt_dual.init(raw_mult))
        (online_raw, raw_mult, _, _), _ = jax.lax.scan(step, carry, None, length=6000)
        return objective(online_raw, raw_mult)[2]

    online_raw = {"mean": jnp.zeros((B, dim)), "scale": jnp.zeros((B, dim))}
    raw_mult = {"selector": jnp.float32(1.0), "c0.mean": jnp.full(dim, 1.0), "c0.scale": jnp.full(dim, 10.0)}
    kls = jax.tree.map(np.asarray, run(online_raw, raw_mult))
    mean_kl = kls["c0.mean"]  # [D]
    assert mean_kl.shape == (dim,)
    np.testing.assert_allclose(mean_kl[:2], eps, rtol=0.25)  # both signalled dimensions at their own bound
    assert mean_kl[2] < 1.25 * eps


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_responsibilities_against_numpy(seed):
    """r_i(a) = w_i pi_i(a) / sum_j w_j pi_j(a) under the target mixture, averaged with the E-step
    weights over valid states; computed here from the heads' float64 log-densities."""
    _, raw_target, actions, weights = draw_mixture_inputs(300 + seed, same=True)
    mask = np.ones(B, np.float32)
    mask[-1] = 0.0
    weights = 2.0 * weights  # with the action penalty the weights sum to 2 per state
    target = params_from_raw(*raw_target)
    got = np.asarray(
        losses.responsibilities(MIXTURE, target, jnp.asarray(actions), jnp.asarray(weights), jnp.asarray(mask)),
        np.float64,
    )
    log_probs = np.stack(
        [np.asarray(h.log_prob(p, actions), np.float64) for h, p in zip(MIXTURE.heads, target["components"])], -1
    )  # [N, B, M]
    joint = np.exp(np.asarray(target["selector"], np.float64) + log_probs)
    posterior = joint / joint.sum(-1, keepdims=True)
    w = np.float64(weights) * mask
    want = np.einsum("nb,nbm->m", w, posterior) / w.sum()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    assert abs(got.sum() - 1.0) < 1e-5 and np.all(got > 0)


# ----- decoupled M-step on a mixture -----------------------------------------------------------------
MIXTURE = Mixture(
    (
        make_head("gaussian", D, sigma_ini=0.5),
        make_head("kumaraswamy", D, c_ini=1.0),
        make_head("categorical", D, n_bins=5),
        make_head("discrete_gaussian", D, n_bins=5, sigma_ini=0.5),
    )
)


def params_from_raw(raw_selector, raws):
    return {
        "selector": jax.nn.log_softmax(raw_selector, axis=-1),
        "components": tuple(h.params(r) for h, r in zip(MIXTURE.heads, raws)),
    }


@jax.jit
def decoupled_eval(raw_online, raw_target, actions, weights):
    online, target = params_from_raw(*raw_online), params_from_raw(*raw_target)
    names = MIXTURE.group_names()

    def scalars(o, t):
        terms = losses.decoupled_terms(MIXTURE, o, t, actions)
        return jnp.stack([jnp.sum(weights * terms[n][0]) for n in names] + [jnp.sum(terms[n][1]) for n in names])

    jac_online = jax.jacrev(scalars, argnums=0)(online, target)  # leaves [2G, ...]
    full = jax.grad(lambda o: jnp.sum(weights * MIXTURE.log_prob(o, actions)))(online)
    terms = losses.decoupled_terms(MIXTURE, online, target, actions)
    # The definition: group p online, every other group at its target value.
    recombined = {}
    for i, head in enumerate(MIXTURE.heads):
        for g in head.groups:
            comps = list(target["components"])
            comps[i] = dict(comps[i], **{g: online["components"][i][g]})
            mixed = {"selector": target["selector"], "components": tuple(comps)}
            recombined[f"c{i}.{g}"] = (MIXTURE.log_prob(mixed, actions), head.kl(target["components"][i], comps[i]))
    mixed = {"selector": online["selector"], "components": target["components"]}
    recombined["selector"] = (MIXTURE.log_prob(mixed, actions), None)
    full_log_prob = MIXTURE.log_prob(online, actions)
    return terms, jac_online, full, recombined, online, target, full_log_prob


def group_of(path):
    """Pytree path of a mixture-parameter leaf -> its group name."""
    keys = [getattr(p, "key", getattr(p, "idx", None)) for p in path]
    return "selector" if keys[0] == "selector" else f"c{keys[1]}.{keys[2]}"


def draw_mixture_inputs(seed, same):
    rng = np.random.default_rng(seed)

    def raw():
        return (
            rng.normal(0, 1, (B, MIXTURE.num_components)).astype(np.float32),
            tuple(rng.normal(0, 1, (B, h.raw_size())).astype(np.float32) for h in MIXTURE.heads),
        )

    raw_target = raw()
    raw_online = (
        raw_target if same else jax.tree.map(lambda x: (x + rng.normal(0, 0.3, x.shape)).astype(np.float32), raw_target)
    )
    bins = np.linspace(-1, 1, 5)
    actions = np.concatenate([rng.uniform(-1, 1, (N - 2, B, D)), rng.choice(bins, (2, B, D))]).astype(np.float32)
    weights = special.softmax(rng.normal(size=(N, B)), axis=0).astype(np.float32)
    return raw_online, raw_target, actions, weights


def run_decoupled(seed, same):
    out = decoupled_eval(*draw_mixture_inputs(seed, same))
    return (MIXTURE.group_names(), *jax.tree.map(lambda x: np.asarray(x, np.float64), out))


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_each_decoupled_term_trains_exactly_its_own_group(seed):
    names, terms, jac_online, _, recombined, online, target, _ = run_decoupled(seed, same=False)
    assert set(terms) == set(names) and len(names) == 8  # one term per group, nothing else
    G = len(names)
    leaves = jax.tree_util.tree_flatten_with_path(jac_online)[0]
    assert {group_of(p) for p, _ in leaves} == set(names)
    for k, name in enumerate(names):
        for part, row in (("log-likelihood", k), ("kl", G + k)):
            for path, jac in leaves:
                norm = np.abs(jac[row]).max()
                if group_of(path) == name:
                    assert norm > 1e-6, (name, part, "own group gets no gradient")
                else:
                    assert norm == 0.0, (name, part, group_of(path), norm)
    # Values: each term is the mixture with only its group online, scored on the samples, and the
    # KL(target || that head); the selector's KL is the categorical KL of the weights.
    for name in names:
        np.testing.assert_allclose(terms[name][0], recombined[name][0], rtol=1e-6, atol=1e-6)
        assert terms[name][0].shape == (N, B) and terms[name][1].shape == ((B,) if name == "selector" else (B, D))
        if name != "selector":  # a head may compute one group's KL in a form that rounds differently
            np.testing.assert_allclose(terms[name][1], recombined[name][1], rtol=1e-4, atol=1e-6)
            assert np.all(terms[name][1] >= -1e-6)
    log_t, log_o = target["selector"], online["selector"]
    np.testing.assert_allclose(terms["selector"][1], np.sum(np.exp(log_t) * (log_t - log_o), -1), rtol=1e-5, atol=1e-7)
    assert np.all(terms["selector"][1] > 0)


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_decoupled_terms_add_up_to_full_gradient_at_online_equal_target(seed):
    names, terms, jac_online, full, _, _, _, full_log_prob = run_decoupled(seed, same=True)
    G = len(names)
    summed = jax.tree.map(lambda jac: jac[:G].sum(0), jac_online)
    for (path, got), (_, want) in zip(
        jax.tree_util.tree_flatten_with_path(summed)[0], jax.tree_util.tree_flatten_with_path(full)[0]
    ):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5, err_msg=group_of(path))
        assert np.abs(want).max() > 1e-6  # every group contributes to the full gradient
    for name in names:
        np.testing.assert_allclose(terms[name][0], full_log_prob, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(terms[name][1], 0.0, atol=1e-6)


@pytest.mark.parametrize("dim", [1, 6])
def test_narrow_gaussian_keeps_its_own_samples_under_eq9_as_printed(dim):
    """hmp-nc at initialisation (uniform selector): under Eq. 9 as printed the Gaussian (sigma 0.3)
    is responsible for most of its own samples; with the bin mass divided by 2 delta ("ball") the
    bang-bang head takes them (0.74 at D = 1, 0.997 at D = 6), which starved the Gaussian."""
    import dataclasses

    from hmp.networks import build_networks
    from hmp.presets import preset

    shares = {}
    for density in ("paper", "ball"):
        mixture, policy_net, _ = build_networks(dataclasses.replace(preset("hmp-nc"), discrete_density=density), dim)
        obs = jnp.asarray(np.random.default_rng(dim).normal(size=(256, 5)), jnp.float32)
        dist = policy_net.apply(policy_net.init(jax.random.PRNGKey(dim), obs), obs)
        np.testing.assert_allclose(np.exp(dist["selector"]), 0.5, atol=0.02)  # near-uniform at initialisation
        gaussian = mixture.heads[0]
        keys = jax.random.split(jax.random.PRNGKey(0), 20)
        own = jax.vmap(lambda k: gaussian.sample(k, dist["components"][0]))(keys)  # noqa: B023 (called here)
        shares[density] = float(
            losses.responsibilities(mixture, dist, own, jnp.full(own.shape[:2], 0.05), jnp.ones(256))[0]
        )
    assert shares["paper"] > 0.55, shares
    assert shares["ball"] < (0.3 if dim == 1 else 0.01), shares
