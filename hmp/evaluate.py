"""Evaluation episodes, acting by one of the rules of ``Actor.make_policy`` (mode, mean, sample)."""
from __future__ import annotations

import dataclasses

import jax
import numpy as np

from hmp.actor import component_usage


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


def run_episodes(env, policy, params, episodes: int, num_components: int, key=None) -> EvalResult:
    """``episodes`` episodes acting with ``policy(params, obs, key, t) -> (action, component)``,
    t counting the agent steps of this call (a sampling policy folds it into ``key``)."""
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
            obs, done = step.obs, step.terminated or step.truncated
        returns.append(total)
        lengths.append(t - start)
        if succeeded is not None:
            successes.append(float(succeeded))
    return EvalResult(returns, component_usage(components, num_components),
                      float(np.mean(successes)) if successes else None,
                      {name: float(np.mean(values)) for name, values in info.items()}, lengths)
