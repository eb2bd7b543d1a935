"""MPO policy-improvement losses for a mixture: E-step temperature dual and decoupled M-step.

Shape legend: N action samples per state, B states (any flattened batch), D action dims,
M mixture components, n samples per component. Dual variables are stored unconstrained and used
as softplus(x) + 1e-8. KL direction: KL(target || online), as the reference MPO does in its M-step.
Every component group is constrained per action dimension (one multiplier and bound each, [D]); the
selector has one.

Two ways to credit the mixture's components (AgentConfig.credit, docs/ALGORITHM.md):
- "mixture" (paper Eq. 8): N samples of the whole mixture; every group fits the mixture density
  to all of them (``e_step``, ``decoupled_terms``), so a sample's credit goes to the components
  by their posterior share of it.
- "component": n samples of each component's own head; each component fits its own samples with
  weights normalised within them, and the selector fits the E-step's marginal over components,
  q(i|s) proportional to piH(i|s) E_{a ~ pi_i}[exp(Q(s, a) / eta)] (``component_e_step``,
  ``component_terms``). It is MPO on the joint action (i, a), with the component's samples
  weighted as if it acted alone. With ``selector_target="mode"`` the selector fits instead
  q(i|s) proportional to piH(i|s) exp(Q(s, mode_i) / eta) (``mode_selector_target``), eta the
  joint E-step's temperature or, with ``MPOConfig.epsilon_selector_target``, one of its own from
  an E-step over the M modes (``component_e_step`` with n = 1).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from hmp.config import MPOConfig
from hmp.heads.base import categorical_kl
from hmp.mixture import Mixture, MixtureParams

sg = jax.lax.stop_gradient


class Duals(NamedTuple):
    """MPO's dual variables, stored unconstrained (``positive`` maps them to their values).

    The fields are in the alphabetical order in which a dict of the same keys flattens, so that an
    optimiser state over them lays its moments out as checkpoints of that dict did.
    """

    multipliers: dict  # group name -> [] for the selector, [D] for a component group (one per dimension)
    penalty_temperature: jax.Array  # the action penalty's E-step temperature
    # The selector target's own temperature (MPOConfig.epsilon_selector_target), None where the
    # target takes the joint E-step's.
    selector_temperature: jax.Array | None
    temperature: jax.Array  # eta, the E-step temperature (Eq. 5)


class Improvement(NamedTuple):
    """One policy-improvement step's losses and what it credited to whom."""

    policy_loss: jax.Array  # the M-step's weighted NLL and multiplier-weighted KLs (multipliers stopped)
    dual_loss: jax.Array  # the temperatures' and multipliers' losses (everything else stopped)
    kl: dict  # group name -> mean KL, [] or [D]
    responsibility: jax.Array  # [M] share of the E-step weight credited to each component
    own_share: jax.Array  # [M] each component's share of its own samples (``own_sample_shares``)


def positive(raw: jax.Array) -> jax.Array:
    """Unconstrained dual value -> positive multiplier."""
    return jax.nn.softplus(raw) + 1e-8


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of x [B, ...] over the states where mask [B] is 1 -> [...]."""
    return jnp.tensordot(mask, x, axes=(0, 0)) / jnp.maximum(jnp.sum(mask), 1.0)


def component_e_step(
    q: jax.Array, log_selector: jax.Array, raw_temperature: jax.Array, epsilon: float, mask: jax.Array
):
    """The E-step on the joint (component i, action a), from n samples of each component's head.

    q [M, n, B] critic values, the n samples of component i in row i; log_selector [B, M] the
    target selector's log piH(i|s); mask [B] valid states. The non-parametric policy is
    q(i, a|s) proportional to piH(i|s) pi_i(a|s) exp(Q(s, a) / eta) (Eq. 4 on the joint); the
    samples come from the uniform choice of i, so each has importance weight piH(i|s) / n against it.
    Returns:
      selector_target [M, B]: q(i|s), the E-step weight of component i's samples (sums to 1);
      component_weights [M, n, B]: softmax over each component's own n samples of Q / eta, the
        weights of an MPO E-step on that component alone;
      loss: the temperature dual eta (epsilon + mean_B log sum_{i,j} piH(i|s) / n exp(Q_ij / eta))
        (Eq. 5, importance-weighted), whose gradient trains eta only.
    No gradient flows from the weights.
    """
    temperature = positive(raw_temperature)
    n = q.shape[1]
    scaled = sg(q) / temperature  # [M, n, B]
    joint = sg(log_selector).T[:, None, :] - jnp.log(n) + scaled  # [M, n, B] log of the weights, unnormalised
    log_norm = jax.nn.logsumexp(joint, axis=(0, 1))  # [B]
    selector_target = sg(jnp.exp(jax.nn.logsumexp(joint, axis=1) - log_norm))  # [M, B]
    component_weights = sg(jax.nn.softmax(scaled, axis=1))  # [M, n, B]
    loss = temperature * (epsilon + masked_mean(log_norm, mask))
    return selector_target, component_weights, loss


def mode_selector_target(q_mode: jax.Array, log_selector: jax.Array, raw_temperature: jax.Array) -> jax.Array:
    """The selector's target from each component's deterministic action (selector_target="mode").

    q_mode [M, B] the critic at each component's mode action; log_selector [B, M] the target
    selector's log piH(i|s). Returns q(i|s) [M, B] proportional to piH(i|s) exp(Q(s, mode_i) / eta),
    eta the joint E-step's temperature (no gradient): a component is scored by the controller it
    would be without its exploration noise, not by the spread of its samples.
    """
    logits = sg(log_selector).T + sg(q_mode) / positive(sg(raw_temperature))  # [M, B]
    return sg(jax.nn.softmax(logits, axis=0))


def e_step(q: jax.Array, raw_temperature: jax.Array, epsilon: float, mask: jax.Array):
    """Non-parametric policy weights (Eq. 4) and the temperature dual (Eq. 5).

    q [N, B] critic values of the sampled actions, mask [B] valid states.
    Returns weights [N, B] (softmax over N of q / eta, no gradient) and the dual loss
    eta * (epsilon + mean_B [logsumexp_N(q / eta) - log N]), whose gradient trains eta only.
    """
    temperature = positive(raw_temperature)
    scaled = sg(q) / temperature  # [N, B]
    weights = sg(jax.nn.softmax(scaled, axis=0))  # [N, B]
    log_mean_exp = jax.nn.logsumexp(scaled, axis=0) - jnp.log(q.shape[0])  # [B]
    loss = temperature * (epsilon + masked_mean(log_mean_exp, mask))
    return weights, loss


def decoupled_terms(mixture: Mixture, online: MixtureParams, target: MixtureParams, actions: jax.Array):
    """Per parameter group p: the mixture with only p online and every other group at its target
    value, scored on the E-step samples, and the KL(target || that mixture's changed part).

    online, target: mixture parameters over B states; actions [N, B, D].
    Returns {group name: (log_prob [N, B], kl)}, kl [B] for the selector and [B, D] per dimension for
    a component's group. Each term depends on its own group only, so at online = target the
    gradients of the terms add up to the full gradient (tested).
    """
    target = sg(target)
    target_logw = target["selector"]  # [B, M]
    target_log_probs = mixture.component_log_probs(target, actions)  # [N, B, M]
    terms = {
        "selector": (
            jax.nn.logsumexp(online["selector"] + target_log_probs, axis=-1),
            categorical_kl(target_logw, online["selector"]),
        ),
    }
    for i, head in enumerate(mixture.heads):
        for group in head.groups:
            mixed = dict(target["components"][i], **{group: online["components"][i][group]})
            log_probs = target_log_probs.at[..., i].set(head.log_prob(mixed, actions))  # [N, B, M]
            terms[mixture.group_key(i, group)] = (
                jax.nn.logsumexp(target_logw + log_probs, axis=-1),
                head.kl(target["components"][i], mixed, group),
            )
    return terms


def component_terms(mixture: Mixture, online: MixtureParams, target: MixtureParams, actions: jax.Array):
    """The decoupled terms under component credit: each component's groups scored on its own samples.

    online, target: mixture parameters over B states; actions [M, n, B, D], row i drawn from
    component i's target head. Returns {group name: (log_prob, kl)}: for the selector, log piH(i|s)
    online as [M, B] (to be weighted by the E-step's selector target) and the categorical KL [B];
    for group p of component i, log pi_i(a|s) with only p online on the n samples of row i, [n, B],
    and KL(target || that head) [B, D]. Each term depends on its own group only.
    """
    target = sg(target)
    terms = {"selector": (online["selector"].T, categorical_kl(target["selector"], online["selector"]))}
    for i, head in enumerate(mixture.heads):
        for group in head.groups:
            mixed = dict(target["components"][i], **{group: online["components"][i][group]})
            terms[mixture.group_key(i, group)] = (
                head.log_prob(mixed, actions[i]),
                head.kl(target["components"][i], mixed, group),
            )
    return terms


def m_step(terms: dict, weights, raw_multipliers: dict, bounds: dict, mask: jax.Array):
    """Weighted maximum likelihood with Lagrangian KL constraints per group (Eq. 8).

    terms {group: (log_prob [S, B], kl)}; weights [S, B], shared by every term, or a dict giving
    each term its own weights (component credit: the selector's [M, B], a component's [n, B]).

    A component group's KL [B, D] is constrained per dimension: its multiplier is [D] and each
    dimension's state-averaged KL is held to the bound epsilon_p on its own; the selector's KL [B]
    has one multiplier. Returns the policy loss (multipliers stopped), the multipliers' own loss
    sum_p sum_d lambda_pd (epsilon_p - stopped KL_pd), and the mean KLs per group ([] or [D]).
    """
    policy_loss, dual_loss, kls = 0.0, 0.0, {}
    for name, (log_prob, kl) in terms.items():
        multiplier = positive(raw_multipliers[name])  # [] or [D]
        mean_kl = masked_mean(kl, mask)  # [] or [D]
        term_weights = weights[name] if isinstance(weights, dict) else weights
        nll = -masked_mean(jnp.sum(term_weights * log_prob, axis=0), mask)
        policy_loss += nll + jnp.sum(sg(multiplier) * mean_kl)
        dual_loss += jnp.sum(multiplier * (bounds[name] - sg(mean_kl)))
        kls[name] = mean_kl
    return policy_loss, dual_loss, kls


def responsibilities(
    mixture: Mixture, target: MixtureParams, actions: jax.Array, weights: jax.Array, mask: jax.Array
) -> jax.Array:
    """Share of the E-step weight that the M-step attributes to each component -> [M].

    The posterior r_i(a) = piH(i|s) pi_i(a|s) / sum_j piH(j|s) pi_j(a|s) under the target mixture,
    of each E-step sample a [N, B, D], averaged with the E-step weights [N, B] over samples and
    valid states. A component whose share is ~0 gets no gradient, whatever Q says.
    """
    weight = weights * mask  # [N, B]
    return jnp.einsum("nb,nbm->m", weight, posterior(mixture, target, actions)) / jnp.maximum(jnp.sum(weight), 1e-12)


def posterior(mixture: Mixture, target: MixtureParams, actions: jax.Array) -> jax.Array:
    """r_i(a) = piH(i|s) pi_i(a|s) / sum_j piH(j|s) pi_j(a|s) under the target mixture: actions
    [N, B, D] -> [N, B, M]. Zero for a component whose density is 0 at a (outside its support)."""
    target = sg(target)
    return jax.nn.softmax(target["selector"] + mixture.component_log_probs(target, actions), axis=-1)


def own_sample_shares(
    mixture: Mixture, target: MixtureParams, actions: jax.Array, drawn: jax.Array, mask: jax.Array
) -> jax.Array:
    """Each component's share of its own samples under mixture credit -> [M]: the mean posterior
    r_i(a) over the E-step samples a [N, B, D] that component i drew (drawn [N, B] indices), on valid
    states. 1 means it keeps all it produced; ~0, a component starving. 0 where it drew none."""
    own = jax.nn.one_hot(drawn, mixture.num_components) * mask[None, :, None]  # [N, B, M]
    kept = jnp.sum(own * posterior(mixture, target, actions), axis=(0, 1))
    return kept / jnp.maximum(jnp.sum(own, axis=(0, 1)), 1.0)


def action_penalty_weights(actions: jax.Array, raw_temperature: jax.Array, epsilon: float, mask: jax.Array):
    """MPO's out-of-bounds penalisation: a second E-step on the cost -||a - clip(a, -1, 1)||.

    actions [N, B, D] -> weights [N, B] to add to the Q weights, and this temperature's dual loss.
    """
    cost = -jnp.linalg.norm(actions - jnp.clip(actions, -1.0, 1.0), axis=-1)  # [N, B]
    return e_step(cost, raw_temperature, epsilon, mask)


# ----- one policy-improvement step under each credit assignment (AgentConfig.credit) ---------------
def mixture_credit(
    mixture: Mixture,
    online: MixtureParams,
    target: MixtureParams,
    q: jax.Array,
    actions: jax.Array,
    drawn: jax.Array,
    duals: Duals,
    mpo: MPOConfig,
    bounds: dict,
    mask: jax.Array,
) -> Improvement:
    """Eq. 8 as written: every group fits the whole mixture to the N mixture samples.

    online, target: mixture parameters over B states; q [N, B] target-critic values of actions
    [N, B, D]; drawn [N, B] the component that drew each; bounds {group: epsilon}; mask [B].
    """
    weights, dual_loss = e_step(q, duals.temperature, mpo.epsilon, mask)
    if mpo.action_penalization:
        penalty_weights, penalty_loss = action_penalty_weights(
            actions, duals.penalty_temperature, mpo.epsilon_penalty, mask
        )
        weights, dual_loss = weights + penalty_weights, dual_loss + penalty_loss
    terms = decoupled_terms(mixture, online, target, actions)
    policy_loss, multiplier_loss, kls = m_step(terms, weights, duals.multipliers, bounds, mask)
    return Improvement(
        policy_loss,
        dual_loss + multiplier_loss,
        kls,
        responsibilities(mixture, target, actions, weights, mask),
        own_sample_shares(mixture, target, actions, drawn, mask),
    )


def component_credit(
    mixture: Mixture,
    online: MixtureParams,
    target: MixtureParams,
    q: jax.Array,
    actions: jax.Array,
    drawn,
    duals: Duals,
    mpo: MPOConfig,
    bounds: dict,
    mask: jax.Array,
    q_mode: jax.Array | None = None,
) -> Improvement:
    """Each component fits its own samples; the selector fits q(i|s) (``component_e_step``).

    The arguments of ``mixture_credit``, with q [M, n, B] and actions [M, n, B, D] holding component
    i's n samples in row i (``Mixture.sample_each``); drawn is not used. q_mode [M, B], when given:
    the critic at each component's mode action, and the selector fits ``mode_selector_target``
    instead (the temperature's dual and the components' weights are unchanged); where
    ``duals.selector_temperature`` is set, that target's temperature is its own, trained by the
    dual of an E-step over the M modes with bound ``mpo.epsilon_selector_target``.
    """
    M = mixture.num_components
    selector_target, weights, dual_loss = component_e_step(q, target["selector"], duals.temperature, mpo.epsilon, mask)
    if q_mode is not None and duals.selector_temperature is None:
        selector_target = mode_selector_target(q_mode, target["selector"], duals.temperature)
    elif q_mode is not None:  # an E-step of its own over the M modes: KL(q(.|s) || piH(.|s)) held to its bound
        selector_target, _, selector_loss = component_e_step(
            q_mode[:, None], target["selector"], duals.selector_temperature, mpo.epsilon_selector_target, mask
        )
        dual_loss = dual_loss + selector_loss
    if mpo.action_penalization:  # the out-of-bounds cost's E-step, on the same joint
        cost = -jnp.linalg.norm(actions - jnp.clip(actions, -1.0, 1.0), axis=-1)  # [M, n, B]
        penalty_target, penalty_weights, penalty_loss = component_e_step(
            cost, target["selector"], duals.penalty_temperature, mpo.epsilon_penalty, mask
        )
        selector_target, weights = selector_target + penalty_target, weights + penalty_weights
        dual_loss = dual_loss + penalty_loss
    term_weights = {"selector": selector_target} | {
        mixture.group_key(i, g): weights[i] for i, head in enumerate(mixture.heads) for g in head.groups
    }
    terms = component_terms(mixture, online, target, actions)
    policy_loss, multiplier_loss, kls = m_step(terms, term_weights, duals.multipliers, bounds, mask)
    responsibility = masked_mean(selector_target.T, mask)  # [M], sums to 1 (2 with the penalty)
    return Improvement(
        policy_loss, dual_loss + multiplier_loss, kls, responsibility / jnp.sum(responsibility), jnp.ones(M)
    )
