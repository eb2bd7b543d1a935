"""The learner: one jitted function runs ``updates_per_call`` MPO + Retrace updates under lax.scan.

Shape legend: K updates per call, T sequence length, B sequences per batch, N action samples,
O observation dims, D action dims, M mixture components.

One update, in order:
1. Target policy on the next states s'_t, N samples a ~ pi'(.|s'_t), target critic Q'(s'_t, a):
   these [N, T, B] values serve both the Retrace bootstrap V(s'_t) = mean_N Q' and the E-step,
   which therefore runs on the states s'_t (one target-critic evaluation per update).
2. Retrace targets from the replayed rewards, Q'(s_t, a_t), and log pi'(a_t|s_t) - behaviour log mu.
3. Critic regression on the valid steps; E-step weights and temperature dual; decoupled M-step
   (or, for ``policy_loss="ddpg"``, the deterministic policy gradient -Q(s, mu(s))).
4. Adam steps (per-component learning rates), duals clamped at >= -18, targets copied every
   ``target_update_period`` updates.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from hmp import losses
from hmp.config import AgentConfig
from hmp.mixture import Mixture
from hmp.retrace import retrace_targets, valid_mask

_DUAL_FLOOR = -18.0


def looped_under_vmap(fn):
    """``fn``, except that on a CPU, under ``jax.vmap``, its batched calls run one after another
    (lax.map) rather than as one batched computation. For the target critic's pass over the E-step
    samples when seeds train together: XLA:CPU runs the batched matmul [S, N*T*B, 256] x
    [S, 256, 256] 2-3x slower than S separate ones (README, Speed). Accelerators keep the batched
    computation. Not differentiable: only for values the loss takes as constants."""
    if jax.default_backend() != "cpu":
        return fn

    @jax.custom_batching.custom_vmap
    def looped(*args):
        return fn(*args)

    @looped.def_vmap
    def rule(axis_size, in_batched, *args):
        leaves, tree = jax.tree.flatten(args)
        flags = jax.tree.leaves(in_batched)
        batched = [x for x, b in zip(leaves, flags) if b]

        def one(xs):  # one seed's call: its slice of the batched leaves, the unbatched ones as they are
            slices = iter(xs)
            return fn(*jax.tree.unflatten(tree, [next(slices) if b else x for x, b in zip(leaves, flags)]))

        out = jax.lax.map(one, batched)
        return out, jax.tree.map(lambda _: True, out)

    return looped


class LearnerState(NamedTuple):
    policy: dict
    target_policy: dict
    # The parameters the actors run until the next learner call: the target policy as it was when
    # the last call began (learner.actor_lag = 1, acting overlaps that call) or as it ended (0).
    actor_policy: dict
    critic: dict
    target_critic: dict
    duals: dict  # {"temperature", "penalty_temperature", "multipliers": {group: raw}}
    policy_opt: optax.OptState
    critic_opt: optax.OptState
    dual_opt: optax.OptState
    updates: jax.Array  # int32 scalar, updates done
    key: jax.Array


@dataclasses.dataclass(frozen=True)
class Learner:
    config: AgentConfig
    mixture: Mixture
    policy_net: nn.Module
    critic_net: nn.Module

    # ----- construction -------------------------------------------------------------------
    def _policy_optimizer(self, policy_params: dict) -> optax.GradientTransformation:
        """One Adam per component and one for the selector, each with its own learning rate."""
        rates = {"selector": self.config.selector.learning_rate}
        rates |= {f"component_{i}": c.learning_rate for i, c in enumerate(self.config.components)}
        clip = self.config.learner.grad_clip
        # optax.flatten runs each Adam on one concatenated vector: far fewer small kernels on a CPU.
        transforms = {name: optax.flatten(optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr)))
                      for name, lr in rates.items()}
        labels = {"params": {name: name for name in policy_params["params"]}}
        return optax.multi_transform(transforms, labels)

    def _critic_optimizer(self) -> optax.GradientTransformation:
        return optax.flatten(optax.chain(optax.clip_by_global_norm(self.config.learner.grad_clip),
                                         optax.adam(self.config.critic.learning_rate)))

    def _dual_optimizer(self) -> optax.GradientTransformation:
        return optax.flatten(optax.adam(self.config.mpo.dual_learning_rate))

    def kl_bounds(self) -> dict:
        """epsilon_p for every group: the selector's on its KL, a component group's on each action
        dimension's KL (the losses give every dimension its own multiplier)."""
        mpo = self.config.mpo
        per_dim = {"mean": mpo.epsilon_mean, "scale": mpo.epsilon_scale, "logits": mpo.epsilon_logits,
                   "a": mpo.epsilon_shape, "b": mpo.epsilon_shape}
        bounds = {"selector": self.config.selector.epsilon}
        for i, (cfg, head) in enumerate(zip(self.config.components, self.mixture.heads)):
            for g in head.groups:
                eps = mpo.epsilon_discrete_scale if (cfg.kind == "discrete_gaussian" and g == "scale") else per_dim[g]
                bounds[self.mixture.group_key(i, g)] = eps
        return bounds

    def init(self, key: jax.Array, obs_dim: int) -> LearnerState:
        key_policy, key_critic, key = jax.random.split(key, 3)
        obs = jnp.zeros((1, obs_dim))
        action = jnp.zeros((1, self.mixture.heads[0].action_dim))
        policy = self.policy_net.init(key_policy, obs)
        critic = self.critic_net.init(key_critic, obs, action)
        mpo = self.config.mpo
        dim = self.mixture.heads[0].action_dim
        # One stored multiplier for the selector, one per action dimension [D] for every component group.
        multipliers = {g: jnp.full((), mpo.init_multiplier, jnp.float32) if g == "selector" else
                       jnp.full((dim,), mpo.init_scale_multiplier if g.endswith(".scale") else mpo.init_multiplier,
                                jnp.float32)
                       for g in self.mixture.group_names()}
        duals = {"temperature": jnp.float32(mpo.init_temperature),
                 "penalty_temperature": jnp.float32(mpo.init_temperature), "multipliers": multipliers}
        copy = lambda tree: jax.tree.map(jnp.copy, tree)  # distinct buffers: the state is donated
        return LearnerState(policy, copy(policy), copy(policy), critic, copy(critic), duals,
                            self._policy_optimizer(policy).init(policy), self._critic_optimizer().init(critic),
                            self._dual_optimizer().init(duals), jnp.int32(0), key)

    # ----- one update ---------------------------------------------------------------------
    def _loss(self, trainable, state: LearnerState, batch: dict, key: jax.Array):
        """Total loss of (policy, critic, duals) on one batch of sequences [T, B, ...]."""
        policy, critic, duals = trainable
        cfg, mpo = self.config, self.config.mpo
        T, B = batch["reward"].shape
        mask = valid_mask(batch["end"])  # [T, B]

        # 1. Target policy samples on s'_t, scored by the target critic. One target-policy call
        # serves both the states s_t and s'_t: [2, T, B] observations, half as many kernels.
        both = self.policy_net.apply(state.target_policy, jnp.stack([batch["obs"], batch["next_obs"]]))
        target_here, target_next = (jax.tree.map(lambda x: x[k], both) for k in (0, 1))  # [T, B] params
        if cfg.credit == "component":  # n samples of every component's own head, in component order
            M, n = self.mixture.num_components, self.samples_per_component()
            each = self.mixture.sample_each(key, target_next, n)  # [M, n, T, B, D]
            actions, drawn = each.reshape((M * n,) + each.shape[2:]), None  # [N, T, B, D], N = M n
        else:  # N samples of the mixture, and which component drew each
            actions, drawn = jax.vmap(lambda k: self.mixture.sample(k, target_next))(
                jax.random.split(key, mpo.num_samples))  # [N, T, B, D], [N, T, B]
        score_samples = looped_under_vmap(self.critic_net.apply)  # seeds one after another on a CPU
        sampled_q = score_samples(state.target_critic, batch["next_obs"], actions)  # [N, T, B]
        if cfg.credit == "component":  # V(s') = sum_i piH(i|s') mean_j Q(s', a_ij)
            next_value = jnp.einsum("mtb,tbm->tb", sampled_q.reshape((M, n, T, B)).mean(axis=1),
                                    jnp.exp(target_next["selector"]))
        else:
            next_value = sampled_q.mean(axis=0)  # [T, B]

        # 2. Retrace targets.
        log_rho = self.mixture.log_prob(target_here, batch["action"]) - batch["behaviour_log_prob"]  # [T, B]
        target_q = self.critic_net.apply(state.target_critic, batch["obs"], batch["action"])  # [T, B]
        returns = retrace_targets(batch["reward"], batch["discount"], batch["end"], next_value, target_q, log_rho,
                                  cfg.critic.discount, cfg.critic.retrace_lambda)

        # 3a. Critic.
        q = self.critic_net.apply(critic, batch["obs"], batch["action"])  # [T, B]
        critic_loss = 0.5 * jnp.sum(mask * (q - returns) ** 2) / jnp.sum(mask)

        # 3b. Policy improvement on the T*B states s'_t.
        flat_mask = mask.reshape(T * B)
        flatten = lambda tree: jax.tree.map(lambda x: x.reshape((T * B,) + x.shape[2:]), tree)
        online = flatten(self.policy_net.apply(policy, batch["next_obs"]))
        if cfg.policy_loss == "ddpg":  # deterministic policy gradient; the critic is held fixed here
            q_actor = self.critic_net.apply(jax.lax.stop_gradient(critic), batch["next_obs"].reshape(T * B, -1),
                                            self.mixture.mean(online))  # [T*B]
            policy_loss = -losses.masked_mean(q_actor, flat_mask)
            dual_loss, kls, responsibility, own_share = 0.0, {}, jnp.ones(1), jnp.ones(1)
        else:  # E-step weights on the target's samples, then the decoupled M-step
            improve = self._component_credit if cfg.credit == "component" else self._mixture_credit
            policy_loss, dual_loss, kls, responsibility, own_share = improve(
                online, flatten(target_next), sampled_q.reshape(-1, T * B),
                actions.reshape((-1, T * B) + actions.shape[3:]), drawn, duals, flat_mask)

        total = policy_loss + critic_loss + dual_loss
        metrics = {"critic_loss": critic_loss, "policy_loss": policy_loss, "q_mean": jnp.sum(mask * q) / jnp.sum(mask),
                   "temperature": losses.positive(duals["temperature"]),
                   "selector_usage": jnp.exp(target_next["selector"]).mean(axis=(0, 1)),  # [M]
                   "responsibility": responsibility,  # [M]
                   "own_share": own_share,  # [M]
                   # Per-dimension KLs and multipliers are logged as their mean over dimensions.
                   **{f"kl/{k}": jnp.mean(v) for k, v in kls.items()},
                   **{f"multiplier/{k}": jnp.mean(losses.positive(v)) for k, v in duals["multipliers"].items()}}
        return total, metrics

    def samples_per_component(self) -> int:
        """n, the E-step samples each component draws under component credit: ceil(N / M), so the
        critic scores about as many actions per state as under mixture credit."""
        return -(-self.config.mpo.num_samples // self.mixture.num_components)

    def _mixture_credit(self, online, target, q, actions, drawn, duals, mask):
        """Eq. 8 as written: every group fits the whole mixture to the N mixture samples.

        online, target: mixture parameters over the T*B states; q [N, T*B]; actions [N, T*B, D];
        drawn [N, T*B] the component that drew each sample; mask [T*B].
        Returns the policy loss, the dual loss (temperatures and multipliers), the mean KLs per
        group, the responsibilities [M] and each component's share of its own samples [M].
        """
        mpo = self.config.mpo
        weights, dual_loss = losses.e_step(q, duals["temperature"], mpo.epsilon, mask)
        if mpo.action_penalization:
            penalty_weights, penalty_loss = losses.action_penalty_weights(
                actions, duals["penalty_temperature"], mpo.epsilon_penalty, mask)
            weights, dual_loss = weights + penalty_weights, dual_loss + penalty_loss
        terms = losses.decoupled_terms(self.mixture, online, target, actions)
        policy_loss, multiplier_loss, kls = losses.m_step(terms, weights, duals["multipliers"], self.kl_bounds(), mask)
        return (policy_loss, dual_loss + multiplier_loss, kls,
                losses.responsibilities(self.mixture, target, actions, weights, mask),
                losses.own_sample_shares(self.mixture, target, actions, drawn.reshape(q.shape), mask))

    def _component_credit(self, online, target, q, actions, drawn, duals, mask):
        """Each component fits its own n samples; the selector fits q(i|s) (losses.component_e_step).

        The same arguments and results as ``_mixture_credit``; here q [M n, T*B] and actions
        [M n, T*B, D] hold component i's samples in rows i n to (i + 1) n, and drawn is unused.
        """
        mpo, M = self.config.mpo, self.mixture.num_components
        q, actions = q.reshape((M, -1) + q.shape[1:]), actions.reshape((M, -1) + actions.shape[1:])
        selector_target, weights, dual_loss = losses.component_e_step(
            q, target["selector"], duals["temperature"], mpo.epsilon, mask)
        if mpo.action_penalization:  # the out-of-bounds cost's E-step, on the same joint
            cost = -jnp.linalg.norm(actions - jnp.clip(actions, -1.0, 1.0), axis=-1)  # [M, n, T*B]
            penalty_target, penalty_weights, penalty_loss = losses.component_e_step(
                cost, target["selector"], duals["penalty_temperature"], mpo.epsilon_penalty, mask)
            selector_target, weights = selector_target + penalty_target, weights + penalty_weights
            dual_loss = dual_loss + penalty_loss
        term_weights = {"selector": selector_target} | {
            self.mixture.group_key(i, g): weights[i] for i, head in enumerate(self.mixture.heads) for g in head.groups}
        terms = losses.component_terms(self.mixture, online, target, actions)
        policy_loss, multiplier_loss, kls = losses.m_step(terms, term_weights, duals["multipliers"], self.kl_bounds(),
                                                          mask)
        responsibility = losses.masked_mean(selector_target.T, mask)  # [M], sums to 1 (2 with the penalty)
        return (policy_loss, dual_loss + multiplier_loss, kls, responsibility / jnp.sum(responsibility),
                jnp.ones(M))

    def update(self, state: LearnerState, batch: dict) -> tuple[LearnerState, dict]:
        key, step_key = jax.random.split(state.key)
        trainable = (state.policy, state.critic, state.duals)
        grads, metrics = jax.grad(self._loss, has_aux=True)(trainable, state, batch, step_key)
        policy_grad, critic_grad, dual_grad = grads

        policy_updates, policy_opt = self._policy_optimizer(state.policy).update(policy_grad, state.policy_opt)
        policy = optax.apply_updates(state.policy, policy_updates)
        critic_updates, critic_opt = self._critic_optimizer().update(critic_grad, state.critic_opt)
        critic = optax.apply_updates(state.critic, critic_updates)
        dual_updates, dual_opt = self._dual_optimizer().update(dual_grad, state.dual_opt)
        duals = jax.tree.map(lambda x: jnp.maximum(x, _DUAL_FLOOR), optax.apply_updates(state.duals, dual_updates))

        updates = state.updates + 1
        period = self.config.learner.target_update_period
        target_policy = optax.periodic_update(policy, state.target_policy, updates, period)
        target_critic = optax.periodic_update(critic, state.target_critic, updates, period)
        new_state = LearnerState(policy, target_policy, state.actor_policy, critic, target_critic, duals,
                                 policy_opt, critic_opt, dual_opt, updates, key)
        return new_state, metrics

    def make_step(self, vectorised: bool = False):
        """Jitted ``(state, batches [K, T, B, ...]) -> (state, metrics averaged over K)``. The new
        state's ``actor_policy`` is the target policy the call began with (``actor_lag`` 1) or ended
        with (0).

        ``vectorised``: the same over a leading seed axis S of the state and batches
        ([S, K, T, B, ...]), one vmapped call training several seeds at once.
        """

        def run(state, batches):
            start = state.target_policy
            state, metrics = jax.lax.scan(self.update, state, batches)
            actor_policy = start if self.config.learner.actor_lag else state.target_policy
            return state._replace(actor_policy=actor_policy), jax.tree.map(lambda m: m.mean(axis=0), metrics)

        return jax.jit(jax.vmap(run) if vectorised else run, donate_argnums=0)
