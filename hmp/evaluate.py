"""Deterministic evaluation episodes: the mixture's expected action (Mixture.mean)."""
from __future__ import annotations

import dataclasses

import numpy as np

from hmp.actor import component_usage


@dataclasses.dataclass(frozen=True)
class EvalResult:
    returns: list[float]
    usage: list[float]  # fraction of evaluation steps each component was the most probable
    # Share of episodes with info["success"] == 1 at any step, where the env reports one: Meta-World's
    # own evaluation rule (an episode succeeds once the flag has been set, not only if it ends so).
    success: float | None
    forward_velocity: float | None = None  # mean over steps of info["forward_velocity"] (anymal)

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))


def run_episodes(env, greedy, params, episodes: int, num_components: int) -> EvalResult:
    """``episodes`` episodes acting with ``greedy(params, obs) -> (action, component)``."""
    returns, components, successes, velocities = [], [], [], []
    for _ in range(episodes):
        obs, total, done, succeeded = env.reset(), 0.0, False, None
        while not done:
            action, component = greedy(params, obs)
            step = env.step(np.asarray(action))
            total += step.reward
            components.append(int(component))
            if "success" in step.info:
                succeeded = bool(succeeded) or step.info["success"] == 1
            if "forward_velocity" in step.info:
                velocities.append(step.info["forward_velocity"])
            obs, done = step.obs, step.terminated or step.truncated
        returns.append(total)
        if succeeded is not None:
            successes.append(float(succeeded))
    return EvalResult(returns, component_usage(components, num_components),
                      float(np.mean(successes)) if successes else None,
                      float(np.mean(velocities)) if velocities else None)
