"""Retrace targets over replayed sequences (Munos et al. 2016; paper Sec. 4.2).

Shape legend: T sequence length (the truncation of the Retrace series), B batch.
Transition t holds (s_t, a_t, r_t, d_t, s'_t) with d_t = 0 at a termination. ``end_t`` marks an
episode that ended at t (terminated or truncated): the series does not continue past it, and a
truncation still bootstraps from V(s'_t) because d_t = 1.

    G_t = r_t + gamma d_t [ V(s'_t) + (1 - end_t) c_{t+1} (G_{t+1} - Q'(s_{t+1}, a_{t+1})) ]
    G_{T-1} = r_{T-1} + gamma d_{T-1} V(s'_{T-1})

with c_t = lambda min(1, pi'(a_t|s_t) / mu(a_t|s_t)), Q' the target critic, V(s') the target
critic averaged over target-policy samples.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def retrace_targets(reward, discount, end, next_value, target_q, log_rho, gamma: float, lam: float):
    """All inputs [T, B]; returns G [T, B] (no gradient).

    next_value: V(s'_t); target_q: Q'(s_t, a_t); log_rho: log pi'(a_t|s_t) - log mu(a_t|s_t).
    """
    trace = lam * jnp.minimum(1.0, jnp.exp(log_rho))  # [T, B]
    # The correction at t uses index t+1; the last step has none.
    next_trace = jnp.concatenate([trace[1:], jnp.zeros_like(trace[:1])])
    next_q = jnp.concatenate([target_q[1:], jnp.zeros_like(target_q[:1])])
    carry_weight = (1.0 - end) * next_trace  # [T, B]

    def backward(g_next, x):
        r, d, v, w, q_next = x
        g = r + gamma * d * (v + w * (g_next - q_next))
        return g, g

    _, targets = jax.lax.scan(
        backward, jnp.zeros_like(reward[0]), (reward, discount, next_value, carry_weight, next_q), reverse=True
    )
    return jax.lax.stop_gradient(targets)


def valid_mask(end: jax.Array) -> jax.Array:
    """[T, B] 1 where step t belongs to the episode the sequence started in."""
    after_end = jnp.cumsum(end, axis=0) - end  # ends strictly before t
    return (after_end == 0).astype(jnp.float32)
