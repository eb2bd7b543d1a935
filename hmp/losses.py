"""MPO policy-improvement losses for a mixture: E-step temperature dual and decoupled M-step.

Shape legend: N action samples per state, B states (any flattened batch), D action dims,
M mixture components. Dual variables are stored unconstrained and used as softplus(x) + 1e-8.
KL direction: KL(target || online), as the reference MPO does in its M-step. Every component group
is constrained per action dimension (one multiplier and bound each, [D]); the selector has one.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from hmp.heads.base import categorical_kl
from hmp.mixture import Mixture, MixtureParams

sg = jax.lax.stop_gradient


def positive(raw: jax.Array) -> jax.Array:
    """Unconstrained dual value -> positive multiplier."""
    return jax.nn.softplus(raw) + 1e-8


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of x [B, ...] over the states where mask [B] is 1 -> [...]."""
    return jnp.tensordot(mask, x, axes=(0, 0)) / jnp.maximum(jnp.sum(mask), 1.0)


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
    gradients of the terms add up to the full gradient (DESIGN-NOTES).
    """
    target = sg(target)
    target_logw = target["selector"]  # [B, M]
    target_log_probs = mixture.component_log_probs(target, actions)  # [N, B, M]
    terms = {
        "selector": (jax.nn.logsumexp(online["selector"] + target_log_probs, axis=-1),
                     categorical_kl(target_logw, online["selector"])),
    }
    for i, head in enumerate(mixture.heads):
        for group in head.groups:
            mixed = dict(target["components"][i], **{group: online["components"][i][group]})
            log_probs = target_log_probs.at[..., i].set(head.log_prob(mixed, actions))  # [N, B, M]
            terms[f"c{i}.{group}"] = (jax.nn.logsumexp(target_logw + log_probs, axis=-1),
                                      head.kl(target["components"][i], mixed))
    return terms


def m_step(terms: dict, weights: jax.Array, raw_multipliers: dict, bounds: dict, mask: jax.Array):
    """Weighted maximum likelihood with Lagrangian KL constraints per group (Eq. 8).

    A component group's KL [B, D] is constrained per dimension: its multiplier is [D] and each
    dimension's state-averaged KL is held to the bound epsilon_p on its own; the selector's KL [B]
    has one multiplier. Returns the policy loss (multipliers stopped), the multipliers' own loss
    sum_p sum_d lambda_pd (epsilon_p - stopped KL_pd), and the mean KLs per group ([] or [D]).
    """
    policy_loss, dual_loss, kls = 0.0, 0.0, {}
    for name, (log_prob, kl) in terms.items():
        multiplier = positive(raw_multipliers[name])  # [] or [D]
        mean_kl = masked_mean(kl, mask)  # [] or [D]
        nll = -masked_mean(jnp.sum(weights * log_prob, axis=0), mask)
        policy_loss += nll + jnp.sum(sg(multiplier) * mean_kl)
        dual_loss += jnp.sum(multiplier * (bounds[name] - sg(mean_kl)))
        kls[name] = mean_kl
    return policy_loss, dual_loss, kls


def responsibilities(mixture: Mixture, target: MixtureParams, actions: jax.Array, weights: jax.Array,
                     mask: jax.Array) -> jax.Array:
    """Share of the E-step weight that the M-step attributes to each component -> [M].

    The posterior r_i(a) = piH(i|s) pi_i(a|s) / sum_j piH(j|s) pi_j(a|s) under the target mixture,
    of each E-step sample a [N, B, D], averaged with the E-step weights [N, B] over samples and
    valid states. A component whose share is ~0 gets no gradient, whatever Q says.
    """
    target = sg(target)
    log_joint = target["selector"] + mixture.component_log_probs(target, actions)  # [N, B, M]
    posterior = jax.nn.softmax(log_joint, axis=-1)  # [N, B, M]
    weight = weights * mask  # [N, B]
    return jnp.einsum("nb,nbm->m", weight, posterior) / jnp.maximum(jnp.sum(weight), 1e-12)


def action_penalty_weights(actions: jax.Array, raw_temperature: jax.Array, epsilon: float, mask: jax.Array):
    """MPO's out-of-bounds penalisation: a second E-step on the cost -||a - clip(a, -1, 1)||.

    actions [N, B, D] -> weights [N, B] to add to the Q weights, and this temperature's dual loss.
    """
    cost = -jnp.linalg.norm(actions - jnp.clip(actions, -1.0, 1.0), axis=-1)  # [N, B]
    return e_step(cost, raw_temperature, epsilon, mask)
