"""The mixture's credit assignment: a component that cannot learn must not take the credit for
what another produced (docs/ALGORITHM.md, "Credit assignment").

Numerical checks against float64 numpy on fresh random inputs, the posterior shares at
initialisation against an independent computation, gradients with samples outside the box, and a
guard: a short training of a Gaussian beside a frozen component.
"""

from __future__ import annotations

import csv

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special, stats

from conftest import TINY
from hmp import losses
from hmp.cli import main
from hmp.config import MPOConfig
from hmp.heads import make_head
from hmp.mixture import Mixture

M, n, B, D = 3, 5, 7, 2


def softplus(x):
    return np.logaddexp(0.0, x)


# ----- the E-step on the joint (component, action) ----------------------------------------------
@jax.jit
def component_e_step_eval(q, log_selector, raw, epsilon, mask):
    selector_target, weights, loss = losses.component_e_step(q, log_selector, raw, epsilon, mask)
    grad = jax.grad(lambda r: losses.component_e_step(q, log_selector, r, epsilon, mask)[2])(raw)
    return selector_target, weights, loss, grad


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_component_e_step_against_numpy(seed):
    """q(i, a|s) proportional to piH(i|s) pi_i(a|s) exp(Q / eta), from n samples of each component:
    the selector target is the weight of each component's samples, the component weights the
    softmax within its own samples, and the dual eta eps + eta mean_s log sum_ij piH(i) / n e^(Q/eta)
    with the derivative of that expression in the raw temperature."""
    rng = np.random.default_rng(seed)
    q = rng.normal(0.0, rng.uniform(0.1, 5.0), (M, n, B)) + rng.normal(0.0, 10.0, (1, 1, B))
    log_selector = special.log_softmax(rng.normal(0.0, 2.0, (B, M)), axis=-1)
    raw, epsilon = rng.normal(), rng.uniform(0.01, 0.5)
    mask = (rng.random(B) < 0.7).astype(np.float64)
    mask[0] = 1.0
    out = component_e_step_eval(*(jnp.asarray(x, jnp.float32) for x in (q, log_selector, raw, epsilon, mask)))
    selector_target, weights, loss, grad = (np.asarray(x, np.float64) for x in out)

    def dual(raw_):
        eta = softplus(raw_) + 1e-8
        joint = log_selector.T[:, None, :] - np.log(n) + q / eta  # [M, n, B]
        log_norm = special.logsumexp(joint, axis=(0, 1))
        return eta * epsilon + eta * np.sum(mask * log_norm) / mask.sum(), joint, log_norm

    want_loss, joint, log_norm = dual(raw)
    posterior = np.exp(joint - log_norm)  # [M, n, B], sums to 1 over (M, n)
    np.testing.assert_allclose(selector_target, posterior.sum(axis=1), rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(selector_target.sum(0), 1.0, rtol=1e-5)
    eta = softplus(raw) + 1e-8
    np.testing.assert_allclose(weights, special.softmax(q / eta, axis=1), rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(loss, want_loss, rtol=1e-5)
    h = 1e-5
    np.testing.assert_allclose(grad, (dual(raw + h)[0] - dual(raw - h)[0]) / (2 * h), rtol=1e-3, atol=1e-5)


def test_component_e_step_with_one_component_is_mpo():
    """One component: the weights and the dual are the plain E-step's (Eqs. 4-5)."""
    rng = np.random.default_rng(7)
    q = jnp.asarray(rng.normal(0.0, 3.0, (1, 20, B)), jnp.float32)
    mask = jnp.ones(B)
    target, weights, loss = losses.component_e_step(q, jnp.zeros((B, 1)), jnp.float32(0.3), 0.1, mask)
    plain_weights, plain_loss = losses.e_step(q[0], jnp.float32(0.3), 0.1, mask)
    np.testing.assert_allclose(weights[0], plain_weights, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(loss, plain_loss, rtol=1e-6)
    np.testing.assert_allclose(target, 1.0, rtol=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_mode_selector_target_against_numpy(seed):
    """selector_target=mode: q(i|s) = softmax_i(log piH(i|s) + Q(s, mode_i) / eta), a distribution
    over components in every state, with no gradient to the critic values or the temperature."""
    rng = np.random.default_rng(seed)
    q_mode = rng.normal(0.0, rng.uniform(0.1, 5.0), (M, B)) + rng.normal(0.0, 10.0, (1, B))
    log_selector = special.log_softmax(rng.normal(0.0, 2.0, (B, M)), axis=-1)
    raw = rng.normal()
    args = [jnp.asarray(x, jnp.float32) for x in (q_mode, log_selector, raw)]
    target = np.asarray(losses.mode_selector_target(*args), np.float64)
    eta = softplus(raw) + 1e-8
    np.testing.assert_allclose(target, special.softmax(log_selector.T + q_mode / eta, axis=0), rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(target.sum(0), 1.0, rtol=1e-5)
    grads = jax.grad(lambda q, r: jnp.sum(losses.mode_selector_target(q, args[1], r) * jnp.arange(M)[:, None]), (0, 1))
    assert all(np.all(np.asarray(g) == 0.0) for g in grads(args[0], args[2]))


def mode_values(learner, state, batch):
    """From the target networks directly, in float64: Q'(s', mode_i(s')) [M, T, B], log piH(i|s')
    [M, T, B] and the valid-step mask [T, B] (what the mode target of one update is built from)."""
    from hmp.retrace import valid_mask

    target = learner.policy_net.apply(state.target_policy, batch["next_obs"])  # [T, B] params
    q_mode = np.stack(
        [
            np.asarray(learner.critic_net.apply(state.target_critic, batch["next_obs"], head.mode(p)), np.float64)
            for head, p in zip(learner.mixture.heads, target["components"])
        ]
    )
    log_selector = np.moveaxis(np.asarray(target["selector"], np.float64), -1, 0)
    return q_mode, log_selector, np.asarray(valid_mask(batch["end"]), np.float64)


def test_the_learner_scores_each_component_at_its_mode():
    """With agent.selector_target=mode, the responsibilities one update reports are the masked mean
    over states of softmax_i(log piH(i|s') + Q'(s', mode_i(s')) / eta), computed here from the
    target networks directly (the default); scored over each component's samples they are not."""
    from update_oracle import fixed_inputs

    overrides = ("agent.mpo.action_penalization=false",)
    learner, state, policy, batch = fixed_inputs("hmp-nkcd", overrides + ("agent.selector_target=mode",))
    # A low temperature, so that the fresh critic's small differences between actions show.
    duals = state.duals._replace(temperature=jnp.float32(-4.0))
    trainable, key = (policy, state.critic, duals), jax.random.PRNGKey(1)
    _, metrics = learner._loss(trainable, state, batch, key)
    q_mode, log_selector, mask = mode_values(learner, state, batch)
    eta = softplus(-4.0) + 1e-8
    share = special.softmax(log_selector + q_mode / eta, axis=0)
    want = (share * mask).sum(axis=(1, 2)) / mask.sum()
    np.testing.assert_allclose(np.asarray(metrics.responsibility), want / want.sum(), rtol=1e-4, atol=1e-6)
    by_samples_learner, _, _, _ = fixed_inputs("hmp-nkcd", overrides + ("agent.selector_target=samples",))
    _, by_samples = by_samples_learner._loss(trainable, state, batch, key)
    assert np.abs(np.asarray(by_samples.responsibility) - want / want.sum()).max() > 1e-2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_selector_targets_own_temperature_holds_its_kl_to_the_bound(seed):
    """mpo.epsilon_selector_target: the mode target's temperature minimises the dual of an E-step
    over the M modes, eta eps + eta mean_s log sum_i piH(i|s) exp(Q(s, mode_i) / eta). At that
    minimum (found here in float64 by scipy) the target's state-averaged KL(q(.|s) || piH(.|s)) is
    eps, the dual's gradient is zero, and the target is softmax_i(log piH + Q_mode / eta)."""
    from scipy import optimize

    rng = np.random.default_rng(seed)
    q_mode = rng.normal(0.0, rng.uniform(0.05, 2.0), (M, B)) + rng.normal(0.0, 10.0, (1, B))
    log_selector = special.log_softmax(rng.normal(0.0, 1.0, (B, M)), axis=-1)
    mask = (rng.random(B) < 0.7).astype(np.float64)
    mask[0] = 1.0
    epsilon = rng.uniform(0.01, 0.1)

    def dual(eta):
        log_norm = special.logsumexp(log_selector.T + q_mode / eta, axis=0)  # [B]
        return eta * epsilon + eta * np.sum(mask * log_norm) / mask.sum()

    eta = optimize.minimize_scalar(dual, bounds=(1e-4, 1e3), method="bounded", options={"xatol": 1e-10}).x
    want = special.softmax(log_selector.T + q_mode / eta, axis=0)  # [M, B]
    kl = np.sum(want * (np.log(want) - log_selector.T), axis=0)
    np.testing.assert_allclose(np.sum(mask * kl) / mask.sum(), epsilon, rtol=1e-3)  # the oracle's own check

    raw = jnp.float32(np.log(np.expm1(eta)))  # softplus^-1
    args = [jnp.asarray(x, jnp.float32) for x in (q_mode[:, None], log_selector)]
    target, _, loss = losses.component_e_step(*args, raw, epsilon, jnp.asarray(mask, jnp.float32))
    np.testing.assert_allclose(np.asarray(target), want, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(loss, dual(eta), rtol=1e-5)
    grad = jax.grad(lambda r: losses.component_e_step(*args, r, epsilon, jnp.asarray(mask, jnp.float32))[2])
    scale = abs(float(grad(raw + 1.0)))  # the gradient one unit away, for scale
    assert scale > 1e-3 and abs(float(grad(raw))) < 1e-3 * scale


def test_the_learner_gives_the_selectors_mode_target_its_own_temperature():
    """With mpo.epsilon_selector_target the responsibilities one update reports are the masked mean
    of softmax_i(log piH(i|s') + Q'(s', mode_i(s')) / eta_H) at the selector's own temperature eta_H
    (not the joint one), its dual's gradient is that of eta_H (eps + mean_s log sum_i piH exp(Q/eta_H))
    (numpy, from the target networks directly), and the joint temperature's gradient is as without
    the option. Without it the learner keeps no such temperature."""
    from update_oracle import fixed_inputs

    overrides = ("agent.mpo.action_penalization=false",)
    epsilon, raw_own = 0.05, -1.0
    learner, state, policy, batch = fixed_inputs(
        "hmp-nkcd", overrides + (f"agent.mpo.epsilon_selector_target={epsilon}",)
    )
    plain, plain_state, _, _ = fixed_inputs("hmp-nkcd", overrides)
    assert plain_state.duals.selector_temperature is None and state.duals.selector_temperature is not None
    duals = state.duals._replace(temperature=jnp.float32(-4.0), selector_temperature=jnp.float32(raw_own))
    key = jax.random.PRNGKey(1)
    grads, metrics = jax.grad(learner._loss, has_aux=True)((policy, state.critic, duals), state, batch, key)
    plain_grads, _ = jax.grad(plain._loss, has_aux=True)(
        (policy, state.critic, duals._replace(selector_temperature=None)), plain_state, batch, key
    )

    q_mode, log_selector, mask = mode_values(learner, state, batch)
    q_mode, log_selector, mask = q_mode.reshape(4, -1), log_selector.reshape(4, -1), mask.reshape(-1)  # [M, T*B]

    def dual(raw):
        eta = softplus(raw) + 1e-8
        return eta * epsilon + eta * np.sum(mask * special.logsumexp(log_selector + q_mode / eta, axis=0)) / mask.sum()

    share = special.softmax(log_selector + q_mode / (softplus(raw_own) + 1e-8), axis=0)
    want = (share * mask).sum(axis=1) / mask.sum()
    np.testing.assert_allclose(np.asarray(metrics.responsibility), want / want.sum(), rtol=1e-4, atol=1e-6)
    h = 1e-4
    numeric = (dual(raw_own + h) - dual(raw_own - h)) / (2 * h)
    np.testing.assert_allclose(float(grads[2].selector_temperature), numeric, rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(float(grads[2].temperature), float(plain_grads[2].temperature), rtol=1e-5)
    assert float(metrics.selector_temperature) == pytest.approx(softplus(raw_own), rel=1e-6)


# ----- the M-step's terms under component credit ---------------------------------------------------
MIXTURE = Mixture(
    (make_head("gaussian", D, sigma_ini=0.5), make_head("kumaraswamy", D), make_head("categorical", D, n_bins=5))
)


def params(raw_selector, raws):
    return {
        "selector": jax.nn.log_softmax(raw_selector, axis=-1),
        "components": tuple(h.params(r) for h, r in zip(MIXTURE.heads, raws)),
    }


def test_component_terms_score_each_component_on_its_own_samples():
    """Each group's term is its own head with only that group online, on that component's own
    samples, and depends on that group alone; the selector's is log piH(i|s) online."""
    rng = np.random.default_rng(3)
    raw = lambda: (
        jnp.asarray(rng.normal(size=(B, M)), jnp.float32),
        tuple(jnp.asarray(rng.normal(size=(B, h.raw_size())), jnp.float32) for h in MIXTURE.heads),
    )
    online, target = params(*raw()), params(*raw())
    actions = MIXTURE.sample_each(jax.random.key(0), target, n)  # [M, n, B, D]
    assert actions.shape == (M, n, B, D)
    terms = losses.component_terms(MIXTURE, online, target, actions)
    assert set(terms) == set(MIXTURE.group_names())
    np.testing.assert_allclose(terms["selector"][0], online["selector"].T, rtol=1e-6)
    for i, head in enumerate(MIXTURE.heads):
        for g in head.groups:
            mixed = dict(target["components"][i], **{g: online["components"][i][g]})
            log_prob, kl = terms[MIXTURE.group_key(i, g)]
            np.testing.assert_allclose(log_prob, head.log_prob(mixed, actions[i]), rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(kl, head.kl(target["components"][i], mixed, g), rtol=1e-6, atol=1e-7)
    # Gradient isolation: the term of group p moves group p only.
    for name in MIXTURE.group_names():
        grad = jax.grad(lambda o: jnp.sum(losses.component_terms(MIXTURE, o, target, actions)[name][0]))(online)
        for path, leaf in jax.tree_util.tree_flatten_with_path(grad)[0]:
            keys = [getattr(p, "key", getattr(p, "idx", None)) for p in path]
            owner = "selector" if keys[0] == "selector" else MIXTURE.group_key(keys[1], keys[2])
            assert (np.abs(np.asarray(leaf)).max() > 0) == (owner == name), (name, owner)


# ----- the posterior of a uniform Kumaraswamy against a sigma-1 Gaussian's samples -----------------
@pytest.mark.parametrize("dim", [1, 6])
def test_posterior_of_uniform_kumaraswamy_against_a_gaussians_samples(dim):
    """At a uniform selector, the share of a sigma-1 Gaussian's own samples that the mixture
    posterior credits to it, against scipy's densities on the same samples and against the closed
    form of the part outside the box. With exact support every sample outside [-1, 1]^D is the
    Gaussian's (probability 1 - 0.6827^D: 0.32 at D = 1, 0.90 at D = 6); clipping every action
    into the Kumaraswamy's interval hands most of them to it."""
    mixture = {
        s: Mixture((make_head("gaussian", dim), make_head("kumaraswamy", dim, bounded_support=s)))
        for s in ("exact", "clip")
    }
    states, samples = 64, 200
    rng = np.random.default_rng(dim)
    mean = rng.normal(0.0, 0.1, (states, dim))
    raw = np.concatenate([mean, np.zeros((states, dim))], -1).astype(np.float32)  # scale exactly 1 + 1e-6
    target = {
        "selector": jnp.log(jnp.full((states, 2), 0.5)),
        "components": (
            mixture["exact"].heads[0].params(jnp.asarray(raw)),
            mixture["exact"].heads[1].params(jnp.zeros((states, 2 * dim))),
        ),
    }
    actions = (mean + rng.normal(size=(samples, states, dim))).astype(np.float32)  # the Gaussian's samples
    gauss = stats.norm.logpdf(np.float64(actions), mean, 1.0 + 1e-6).sum(-1)  # [S, B]
    # The initial Kumaraswamy: both shapes 1 + 0.01 (the head's floor), near-uniform on the box.
    c = 1.0 + 1e-2
    x = np.float64(np.clip((actions + np.float32(1)) / np.float32(2), np.float32(1e-6), np.float32(1 - 1e-6)))
    kuma_clip = (np.log(c * c) + (c - 1.0) * np.log(x) + (c - 1.0) * np.log1p(-(x**c)) - np.log(2.0)).sum(-1)
    inside = np.all(np.abs(actions) <= 1.0, axis=-1)
    kuma = {"exact": np.where(inside, kuma_clip, -np.inf), "clip": kuma_clip}
    for support, m in mixture.items():
        got = np.asarray(losses.posterior(m, target, jnp.asarray(actions)), np.float64)[..., 0]
        want = special.expit(gauss - kuma[support])
        np.testing.assert_allclose(got, want, rtol=3e-4, atol=1e-5)
    share = {s: float(np.mean(special.expit(gauss - kuma[s]))) for s in kuma}
    outside = 1.0 - (stats.norm.cdf(1.0) - stats.norm.cdf(-1.0)) ** dim
    assert share["exact"] >= outside - 3.0 / np.sqrt(states * samples)
    # Measured: 0.59 against 0.35 at D = 1; 0.91 against 0.03 at D = 6.
    assert share["exact"] > (0.55 if dim == 1 else 0.9) and share["clip"] < (0.4 if dim == 1 else 0.05), share


# ----- gradients with samples outside the box -----------------------------------------------------
@pytest.mark.parametrize("credit", ["mixture", "component"])
def test_gradients_stay_finite_with_samples_outside_the_box(credit):
    """A Kumaraswamy (log-density -inf outside the box) beside a wide Gaussian whose samples fall
    far outside: the M-step loss and every gradient finite under either credit."""
    rng = np.random.default_rng(11)
    mixture = Mixture((make_head("gaussian", 6, sigma_ini=3.0), make_head("kumaraswamy", 6, c_ini=0.5)))
    raw = lambda: (
        jnp.asarray(rng.normal(size=(B, 2)), jnp.float32),
        tuple(jnp.asarray(rng.normal(size=(B, h.raw_size())), jnp.float32) for h in mixture.heads),
    )
    online = {
        "selector": jax.nn.log_softmax(raw()[0]),
        "components": tuple(h.params(r) for h, r in zip(mixture.heads, raw()[1])),
    }
    target = jax.tree.map(lambda x: x + 0.01, online)
    mask = jnp.ones(B)
    bounds = {name: 1e-3 for name in mixture.group_names()}
    multipliers = {name: jnp.zeros(()) if name == "selector" else jnp.zeros(6) for name in mixture.group_names()}
    duals = losses.Duals(
        multipliers, penalty_temperature=jnp.float32(0.0), selector_temperature=None, temperature=jnp.float32(0.0)
    )
    if credit == "mixture":
        actions, drawn = jax.vmap(lambda k: mixture.sample(k, target))(jax.random.split(jax.random.key(1), 20))
        q = jnp.asarray(rng.normal(size=(20, B)), jnp.float32)
    else:
        actions, drawn = mixture.sample_each(jax.random.key(1), target, 10), None  # [M, n, B, D]
        q = jnp.asarray(rng.normal(size=(2, 10, B)), jnp.float32)
    assert np.mean(np.any(np.abs(np.asarray(actions)) > 1.0, -1)) > 0.25
    improve = losses.mixture_credit if credit == "mixture" else losses.component_credit
    loss = lambda o: improve(mixture, o, target, q, actions, drawn, duals, MPOConfig(), bounds, mask).policy_loss
    value, grad = jax.value_and_grad(loss)(online)
    assert np.isfinite(float(value))
    for leaf in jax.tree.leaves(grad):
        assert np.all(np.isfinite(np.asarray(leaf)))


# ----- the guard: a Gaussian beside a component that cannot learn ---------------------------------
FROZEN = {"kumaraswamy": "kumaraswamy:learning_rate=1e-12", "categorical": "categorical:n_bins=5,learning_rate=1e-12"}


@pytest.mark.parametrize("frozen", list(FROZEN))
def test_a_component_that_cannot_learn_does_not_take_the_gaussians_credit(frozen, tmp_path):
    """A sigma-1 Gaussian beside a frozen, uniform component on a six-dimensional bandit
    (toy_envs.ToySigns): the Gaussian learns to push towards the signs, and its responsibility
    (train_resp_0, the share of the E-step weight credited to it) rises above one half. With the
    Kumaraswamy scoring every action clipped into its interval and credit by posterior share, the
    frozen head took almost all of it and the mixture acted at random."""
    run = tmp_path / "run"
    args = [
        "train",
        "--env",
        "gym:toy_envs:ToySigns-v0",
        "--mixture",
        "gaussian:sigma_ini=1.0",
        FROZEN[frozen],
        "--steps",
        "5000",
        "--out",
        str(run),
        "--no-progress",
        "--set",
        "eval_every=2500",
        "--set",
        "eval_episodes=2",
        "--set",
        "action_repeat=1",
    ]
    for item in TINY + ["mpo.num_samples=8"]:
        args += ["--set", item]
    assert main(args) == 0
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    last = rows[-1]
    assert float(last["train_resp_0"]) > 0.5, last["train_resp_0"]
    assert float(last["eval_return_sample"]) > 5.0, last["eval_return_sample"]  # 50 steps at about 0.1 or more


# ----- runs saved before the credit options ---------------------------------------------------------
def test_a_run_saved_before_the_credit_options_reads_back_as_it_trained():
    """A saved config without agent.credit and agent.bounded_support (the study's committed runs)
    reads back as that agent trained (mixture credit, every action clipped), so a resume continues
    the same algorithm; a config saved now keeps its values."""
    import dataclasses
    import json
    from pathlib import Path

    from hmp.config import RunConfig, from_saved, to_dict
    from hmp.presets import preset

    record = Path(__file__).resolve().parents[1] / "docs" / "results" / "paper-figures" / "record.json"
    saved = json.loads(
        json.loads(record.read_text())["files"]["fig4-cheetah/dmc-cheetah-run/hmp-nkcd/seed_0/config.json"]
    )
    assert "credit" not in saved["run"]["agent"]
    old = from_saved(saved["run"])
    assert (old.agent.credit, old.agent.bounded_support, old.agent.behaviour) == ("mixture", "clip", "selector")
    assert old.agent.components == preset("hmp-nkcd").components  # the rest as saved
    new = RunConfig(agent=dataclasses.replace(RunConfig().agent, credit="mixture", selector_target="samples"))
    assert from_saved(to_dict(new)) == new and from_saved(to_dict(RunConfig())) == RunConfig()


@pytest.mark.parametrize(
    "setting, message",
    [
        ("agent.selector_target=best", "unknown selector_target 'best'; choose from mode, samples"),
        ("agent.credit=mixture agent.selector_target=mode", "selector_target=mode is a choice of component credit"),
        ("agent.credit=mixture", "set selector_target=samples with it"),
        (
            "agent.selector_target=samples agent.mpo.epsilon_selector_target=0.1",
            "mpo.epsilon_selector_target bounds the selector's mode target",
        ),
    ],
)
def test_a_selector_target_that_cannot_apply_is_refused_in_one_line(setting, message, capsys):
    """An unknown selector target, or the mode target under mixture credit (which fits the selector to
    Eq. 8's posterior and has no target of its own to replace; the default's too), stops `hmp train`
    with one line, before anything trains."""
    args = ["train", "--env", "dmc:cartpole-swingup", "--steps", "10", "--print-config"]
    for item in setting.split():
        args += ["--set", item]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
