"""Evaluation episodes, acting by one of the rules of ``Actor.make_policy`` (mode, median, mean,
critic, sample),
and a run folder's saved policy loaded to act (``load_saved``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np

from hmp import run_dir
from hmp.actor import Actor, acting_params, component_usage
from hmp.config import RunConfig
from hmp.envs import make_env
from hmp.envs.base import Env
from hmp.mixture import Mixture
from hmp.networks import Critic, Policy, build_networks


@dataclasses.dataclass(frozen=True)
class SavedAgent:
    """A finished run's policy with a fresh environment of its task: what ``hmp eval``, the
    Figure 2 episode view and analysis scripts act with."""

    config: RunConfig
    env: Env  # seeded with the ``seed`` given to load_saved
    mixture: Mixture
    policy_net: Policy
    params: dict  # the saved target policy's parameters
    critic_net: Critic
    critic: dict  # the saved target critic's parameters

    @property
    def actor(self) -> Actor:
        return Actor(self.mixture, self.policy_net, self.critic_net)

    def acting_params(self, rule: str):
        """The params a policy of ``actor.make_policy(rule)`` acts with (``hmp.actor.acting_params``)."""
        return acting_params(rule, self.params, self.critic)


def load_saved(run: Path, seed: int) -> SavedAgent:
    """The run folder's config and params.msgpack, and an environment of its task seeded ``seed``
    (with the run's action repeat)."""
    config = run_dir.read_config(run).config
    env = make_env(config.env, seed, config.action_repeat)
    mixture, policy_net, critic_net = build_networks(config.agent, env.spec.action_dim)
    params, critic = run_dir.load_trained_params(run, policy_net, critic_net, env.spec.obs_dim, env.spec.action_dim)
    return SavedAgent(config, env, mixture, policy_net, params, critic_net, critic)


@dataclasses.dataclass(frozen=True)
class EvalResult:
    returns: list[float]
    usage: list[float]  # fraction of evaluation steps each component acted (was the most probable, or drawn)
    # Share of episodes with info["success"] == 1 at any step, where the env reports one: Meta-World's
    # own evaluation rule (an episode succeeds once the flag has been set, not only if it ends so).
    success: float | None
    # Every other scalar the env reports in info (ANYmal's forward_velocity, Gym's x_velocity, ...):
    # its mean over all evaluation steps that report it (metrics.csv column eval_info/<key>).
    info: dict[str, float] = dataclasses.field(default_factory=dict)
    # Agent steps per episode: where a task terminates early (ANYmal's falls, Gym's), a low return
    # is then told apart from a full-length episode with low rewards.
    lengths: list[int] = dataclasses.field(default_factory=list)

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths))


def episode_cap(config: RunConfig, spec) -> int | None:
    """The agent steps after which an evaluation episode ends: ``eval_max_steps`` on an
    environment without a time limit of its own, else None (its time limit ends them)."""
    return config.eval_max_steps if spec.episode_steps is None else None


def cap_note(config: RunConfig, spec) -> str | None:
    """The line that says the evaluation episodes are cut (``episode_cap``), where they are."""
    if episode_cap(config, spec) is None:
        return None
    return (
        f"hmp: note: {spec.name} has no time limit; evaluation episodes end after eval_max_steps="
        f"{config.eval_max_steps} agent steps where it does not end them itself (--set eval_max_steps=N)"
    )


def run_episodes(
    env, policy, params, episodes: int, num_components: int, key=None, max_steps: int | None = None
) -> EvalResult:
    """``episodes`` episodes acting with ``policy(params, obs, key, t) -> (action, component)``,
    t counting the agent steps of this call (a sampling policy folds it into ``key``); each ends
    where the environment ends it or after ``max_steps`` agent steps (``episode_cap``)."""
    key = jax.random.PRNGKey(0) if key is None else key
    returns, lengths, components, successes, info, t = [], [], [], [], {}, 0
    for _ in range(episodes):
        obs, total, done, succeeded, start = env.reset(), 0.0, False, None, t
        while not done:
            action, component = policy(params, obs, key, t)
            t += 1
            step = env.step(np.asarray(action))
            total += step.reward
            components.append(int(component))
            for name, value in step.info.items():
                if name == "success":
                    succeeded = bool(succeeded) or value == 1
                else:
                    info.setdefault(name, []).append(value)
            obs, done = step.obs, step.terminated or step.truncated or t - start == max_steps
        returns.append(total)
        lengths.append(t - start)
        if succeeded is not None:
            successes.append(float(succeeded))
    return EvalResult(
        returns,
        component_usage(components, num_components),
        float(np.mean(successes)) if successes else None,
        {name: float(np.mean(values)) for name, values in info.items()},
        lengths,
    )
