"""DeepMind Control Suite tasks as ``dmc:<domain>-<task>`` (e.g. dmc:cartpole-swingup)."""
from __future__ import annotations

import numpy as np

from hmp.envs.base import EnvSpec, Step


def task_names() -> list[str]:
    from dm_control import suite
    return [f"{domain}-{task}" for domain, task in suite.ALL_TASKS]


class DMCEnv:
    """Observation dict flattened in key order; the 1000-step time limit is a truncation
    (dm_control ends with discount 1), a discount of 0 a termination."""

    def __init__(self, task: str, seed: int):
        from dm_control import suite
        domain, name = task.split("-", 1)
        self._env = suite.load(domain, name, task_kwargs={"random": seed})
        action_spec = self._env.action_spec()
        self._low, self._high = action_spec.minimum, action_spec.maximum
        obs_dim = sum(int(np.prod(s.shape)) for s in self._env.observation_spec().values())
        steps = int(self._env._step_limit)
        self.spec = EnvSpec(f"dmc:{task}", obs_dim, int(action_spec.shape[0]), steps)

    @staticmethod
    def _flatten(observation) -> np.ndarray:
        return np.concatenate([np.asarray(v, np.float32).ravel() for v in observation.values()])

    def reset(self) -> np.ndarray:
        return self._flatten(self._env.reset().observation)

    def step(self, action: np.ndarray) -> Step:
        # Map [-1, 1] onto the task's bounds (all suite tasks use [-1, 1]; this keeps others honest).
        action = self._low + (np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (self._high - self._low)
        ts = self._env.step(action)
        last = ts.last()
        terminated = bool(last and ts.discount == 0.0)
        return Step(self._flatten(ts.observation), float(ts.reward or 0.0), terminated, bool(last and not terminated), {})

    def get_state(self) -> dict:
        """The task's ``np.random.RandomState`` (MT19937): ``reset`` resets the physics
        (mj_resetData) and draws the initial state from it, so between episodes it is all there is."""
        name, keys, pos, has_gauss, cached_gaussian = self._env.task.random.get_state()
        return {"random": [name, keys.tolist(), int(pos), int(has_gauss), float(cached_gaussian)]}

    def set_state(self, state: dict) -> None:
        name, keys, pos, has_gauss, cached_gaussian = state["random"]
        self._env.task.random.set_state((name, np.asarray(keys, np.uint32), pos, has_gauss, cached_gaussian))

    def close(self) -> None:
        self._env.close()
