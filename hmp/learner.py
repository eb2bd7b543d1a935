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
import functools
import os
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
# XLA:CPU options for the one-seed learner program: the YNN library fusions off. At ANYmal's sizes
# (jax 0.10) that update ran 0.83x as long without them, while the vectorised seeds' program, whose
# batched matmuls those fusions serve better, ran 1.3x as long, so it keeps XLA's defaults
# (docs/BENCHMARKS.md). With the fusions, a product of two fused matmuls once came out wrong;
# tests/test_networks.py keeps that pattern and checks the critic under both settings.
_CPU_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


@functools.cache
def compiler_options(vectorised: bool = False) -> dict:
    """The XLA options a learner step is compiled with: ``_CPU_COMPILER_OPTIONS`` for one seed on a
    CPU whose XLA knows them; none for vectorised seeds, on an accelerator, or with HMP_XLA_YNN=1 in
    the environment (XLA's defaults)."""
    if vectorised or jax.default_backend() != "cpu" or os.environ.get("HMP_XLA_YNN") == "1":
        return {}
    try:
        jax.jit(lambda x: x + 1, compiler_options=_CPU_COMPILER_OPTIONS).lower(jnp.float32(0)).compile()
    except Exception:  # noqa: BLE001 (an XLA that does not have the option)
        return {}
    return dict(_CPU_COMPILER_OPTIONS)


def looped_under_vmap(fn):
    """``fn``, except that on a CPU, under ``jax.vmap``, its batched calls run one after another
    (lax.map) rather than as one batched computation. For the target critic's pass over the E-step
    samples when seeds train together: XLA:CPU runs the batched matmul [S, N*T*B, 256] x
    [S, 256, 256] 2-3x slower than S separate ones (docs/BENCHMARKS.md, "Seeds trained together").
    Accelerators keep the batched computation. Not differentiable: only for values the loss takes
    as constants."""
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
    duals: losses.Duals
    policy_opt: optax.OptState
    critic_opt: optax.OptState
    dual_opt: optax.OptState
    updates: jax.Array  # int32 scalar, updates done
    key: jax.Array
    # The critic the actors choose components by (agent.behaviour = "critic"), the target critic
    # taken at the same moment as actor_policy; None under behaviour "selector", which needs none.
    actor_critic: dict | None = None


class LearnerMetrics(NamedTuple):
    """What one update reports (a call reports their mean over its K updates); metrics.csv names a
    per-component field's columns train_usage_i, train_resp_i, train_self_i, a dict field's
    ``<field>/<group>``."""

    critic_loss: jax.Array
    policy_loss: jax.Array
    q_mean: jax.Array  # mean Q(s_t, a_t) over the valid steps
    temperature: jax.Array  # eta, the E-step's temperature
    # The selector target's own temperature (mpo.epsilon_selector_target), None where it has none.
    selector_temperature: jax.Array | None
    selector_usage: jax.Array  # [M] mean target selector probability on the batch
    responsibility: jax.Array  # [M] share of the E-step weight credited to each component
    own_share: jax.Array  # [M] each component's credit for its own samples (1 under component credit)
    kl: dict  # group -> mean KL(target || online), over dimensions for a component group
    multiplier: dict  # group -> mean Lagrange multiplier, over dimensions for a component group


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
        # Each Adam works on the parameter tree, leaf by leaf. (optax.flatten, one concatenated
        # vector per Adam, launches fewer kernels but cost more on XLA:CPU: docs/BENCHMARKS.md.)
        transforms = {name: optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr)) for name, lr in rates.items()}
        labels = {"params": {name: name for name in policy_params["params"]}}
        return optax.multi_transform(transforms, labels)

    def _critic_optimizer(self) -> optax.GradientTransformation:
        return optax.chain(
            optax.clip_by_global_norm(self.config.learner.grad_clip), optax.adam(self.config.critic.learning_rate)
        )

    def _dual_optimizer(self) -> optax.GradientTransformation:
        return optax.adam(self.config.mpo.dual_learning_rate)

    def kl_bounds(self) -> dict:
        """epsilon_p for every group: the selector's on its KL, a component group's on each action
        dimension's KL (the losses give every dimension its own multiplier), read from the MPOConfig
        field the group's head names for it."""
        mpo = self.config.mpo
        return {"selector": self.config.selector.epsilon} | {
            key: getattr(mpo, c.epsilon) for key, c in self.mixture.constraints().items()
        }

    def init(self, key: jax.Array, obs_dim: int) -> LearnerState:
        key_policy, key_critic, key = jax.random.split(key, 3)
        obs = jnp.zeros((1, obs_dim))
        action = jnp.zeros((1, self.mixture.heads[0].action_dim))
        policy = self.policy_net.init(key_policy, obs)
        critic = self.critic_net.init(key_critic, obs, action)
        mpo = self.config.mpo
        dim = self.mixture.heads[0].action_dim
        # One stored multiplier for the selector, one per action dimension [D] for every component
        # group, each starting at the MPOConfig value its head names.
        multipliers = {"selector": jnp.full((), mpo.init_multiplier, jnp.float32)} | {
            key: jnp.full((dim,), getattr(mpo, c.init_multiplier), jnp.float32)
            for key, c in self.mixture.constraints().items()
        }
        duals = losses.Duals(
            multipliers,
            penalty_temperature=jnp.float32(mpo.init_temperature),
            selector_temperature=None if mpo.epsilon_selector_target is None else jnp.float32(mpo.init_temperature),
            temperature=jnp.float32(mpo.init_temperature),
        )

        def copy(tree):  # distinct buffers: the state is donated
            return jax.tree.map(jnp.copy, tree)

        return LearnerState(
            policy,
            copy(policy),
            copy(policy),
            critic,
            copy(critic),
            duals,
            self._policy_optimizer(policy).init(policy),
            self._critic_optimizer().init(critic),
            self._dual_optimizer().init(duals),
            jnp.int32(0),
            key,
            copy(critic) if self.config.behaviour == "critic" else None,
        )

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
        target_here, target_next = (jax.tree.map(lambda x, k=k: x[k], both) for k in (0, 1))  # [T, B] params
        # The samples' leading dims S: [M, n] under component credit (n samples of every component's
        # own head), [N] under mixture credit (N samples of the mixture, and which component drew each).
        if cfg.credit == "component":
            actions, drawn = self.mixture.sample_each(key, target_next, self.samples_per_component()), None
        else:
            actions, drawn = jax.vmap(lambda k: self.mixture.sample(k, target_next))(
                jax.random.split(key, mpo.num_samples)
            )  # [N, T, B, D], [N, T, B]
        score_samples = looped_under_vmap(self.critic_net.apply)  # seeds one after another on a CPU
        by_mode = cfg.credit == "component" and cfg.selector_target == "mode"
        if by_mode:  # each component's mode action [M, 1, T, B, D] joins its samples: one critic pass
            modes = jnp.stack([h.mode(p) for h, p in zip(self.mixture.heads, target_next["components"])])
            sampled_q = score_samples(
                state.target_critic, batch["next_obs"], jnp.concatenate([actions, modes[:, None]], 1)
            )
            sampled_q, mode_q = sampled_q[:, :-1], sampled_q[:, -1]  # [M, n, T, B], [M, T, B]
        else:
            sampled_q = score_samples(state.target_critic, batch["next_obs"], actions)  # [S, T, B]
        if cfg.credit == "component":  # V(s') = sum_i piH(i|s') mean_j Q(s', a_ij)
            next_value = jnp.einsum("mtb,tbm->tb", sampled_q.mean(axis=1), jnp.exp(target_next["selector"]))
        else:
            next_value = sampled_q.mean(axis=0)  # [T, B]

        # 2. Retrace targets.
        log_rho = self.mixture.log_prob(target_here, batch["action"]) - batch["behaviour_log_prob"]  # [T, B]
        target_q = self.critic_net.apply(state.target_critic, batch["obs"], batch["action"])  # [T, B]
        returns = retrace_targets(
            batch["reward"],
            batch["discount"],
            batch["end"],
            next_value,
            target_q,
            log_rho,
            cfg.critic.discount,
            cfg.critic.retrace_lambda,
        )

        # 3a. Critic.
        q = self.critic_net.apply(critic, batch["obs"], batch["action"])  # [T, B]
        critic_loss = 0.5 * jnp.sum(mask * (q - returns) ** 2) / jnp.sum(mask)

        # 3b. Policy improvement on the T*B states s'_t.
        flat_mask = mask.reshape(T * B)

        def flatten(tree):  # [T, B, ...] -> [T*B, ...]
            return jax.tree.map(lambda x: x.reshape((T * B,) + x.shape[2:]), tree)

        lead = sampled_q.ndim - 2  # the samples' leading dims, before [T, B]

        def to_states(x):  # [S, T, B, ...] -> [S, T*B, ...]
            return x.reshape(x.shape[:lead] + (T * B,) + x.shape[lead + 2 :])

        online = flatten(self.policy_net.apply(policy, batch["next_obs"]))
        if cfg.policy_loss == "ddpg":  # deterministic policy gradient; the critic is held fixed here
            q_actor = self.critic_net.apply(
                jax.lax.stop_gradient(critic), batch["next_obs"].reshape(T * B, -1), self.mixture.mean(online)
            )  # [T*B]
            improvement = losses.Improvement(-losses.masked_mean(q_actor, flat_mask), 0.0, {}, jnp.ones(1), jnp.ones(1))
        else:  # E-step weights on the target's samples, then the decoupled M-step
            improve = losses.component_credit if cfg.credit == "component" else losses.mixture_credit
            improvement = improve(
                self.mixture,
                online,
                flatten(target_next),
                to_states(sampled_q),
                to_states(actions),
                None if drawn is None else to_states(drawn),
                duals,
                mpo,
                self.kl_bounds(),
                flat_mask,
                **({"q_mode": mode_q.reshape(mode_q.shape[0], T * B)} if by_mode else {}),
            )

        total = improvement.policy_loss + critic_loss + improvement.dual_loss
        metrics = LearnerMetrics(
            critic_loss=critic_loss,
            policy_loss=improvement.policy_loss,
            q_mean=jnp.sum(mask * q) / jnp.sum(mask),
            temperature=losses.positive(duals.temperature),
            selector_temperature=jax.tree.map(losses.positive, duals.selector_temperature),  # None stays None
            selector_usage=jnp.exp(target_next["selector"]).mean(axis=(0, 1)),
            responsibility=improvement.responsibility,
            own_share=improvement.own_share,
            kl={k: jnp.mean(v) for k, v in improvement.kl.items()},
            multiplier={k: jnp.mean(losses.positive(v)) for k, v in duals.multipliers.items()},
        )
        return total, metrics

    def samples_per_component(self) -> int:
        """n, the E-step samples each component draws under component credit: ceil(N / M), so the
        critic scores about as many actions per state as under mixture credit."""
        return -(-self.config.mpo.num_samples // self.mixture.num_components)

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
        new_state = LearnerState(
            policy,
            target_policy,
            state.actor_policy,
            critic,
            target_critic,
            duals,
            policy_opt,
            critic_opt,
            dual_opt,
            updates,
            key,
            state.actor_critic,
        )
        return new_state, metrics

    def make_step(self, vectorised: bool = False):
        """Jitted ``(state, batches [K, T, B, ...]) -> (state, metrics averaged over K)``. The new
        state's ``actor_policy`` is the target policy the call began with (``actor_lag`` 1) or ended
        with (0), and its ``actor_critic`` (behaviour "critic") the target critic of the same moment.

        ``vectorised``: the same over a leading seed axis S of the state and batches
        ([S, K, T, B, ...]), one vmapped call training several seeds at once.
        """

        def run(state, batches):
            start = state.target_policy, state.target_critic
            state, metrics = jax.lax.scan(self.update, state, batches)
            end = state.target_policy, state.target_critic
            actor_policy, actor_critic = start if self.config.learner.actor_lag else end
            if state.actor_critic is None:  # behaviour "selector": the actors need no critic
                actor_critic = None
            state = state._replace(actor_policy=actor_policy, actor_critic=actor_critic)
            return state, jax.tree.map(lambda m: m.mean(axis=0), metrics)

        step = jax.vmap(run) if vectorised else run
        return jax.jit(step, donate_argnums=0, compiler_options=compiler_options(vectorised))
