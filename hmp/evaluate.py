"""Deterministic evaluation episodes: the mixture's expected action (Mixture.mean)."""
from __future__ import annotations

import dataclasses

import numpy as np

from hmp.actor import component_usage


@dataclasses.dataclass(frozen=True)
class EvalResult:
    returns: list[float]
    usage: list[float]  # fraction of evaluation steps each component was the most probable
    success: float | None  # mean of the last step's info["success"], where the env reports one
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
        obs, total, done = env.reset(), 0.0, False
        while not done:
            action, component = greedy(params, obs)
            step = env.step(np.asarray(action))
            total += step.reward
            components.append(int(component))
            if "forward_velocity" in step.info:
                velocities.append(step.info["forward_velocity"])
            obs, done = step.obs, step.terminated or step.truncated
        returns.append(total)
        if "success" in step.info:
            successes.append(float(step.info["success"]))
    return EvalResult(returns, component_usage(components, num_components),
                      float(np.mean(successes)) if successes else None,
                      float(np.mean(velocities)) if velocities else None)
