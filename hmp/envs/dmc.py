"""DeepMind Control Suite tasks as ``dmc:<domain>-<task>`` (e.g. dmc:cartpole-swingup)."""

from __future__ import annotations

import numpy as np

from hmp.envs.dmenv import DMEnv


def task_names() -> list[str]:
    from dm_control import suite

    return [f"{domain}-{task}" for domain, task in suite.ALL_TASKS]


class DMCEnv(DMEnv):
    """A suite task (dmenv.DMEnv does the spec checks, flattening and episode-end split): the
    1000-step time limit is a truncation (dm_control ends with discount 1), a discount of 0 a
    termination. Exact resume: the task's generator is captured."""

    exact_resume = True

    def __init__(self, task: str, seed: int):
        from dm_control import suite

        domain, name = task.split("-", 1)
        super().__init__(suite.load(domain, name, task_kwargs={"random": seed}), f"dmc:{task}")

    def get_state(self) -> dict:
        """The task's ``np.random.RandomState`` (MT19937): ``reset`` resets the physics
        (mj_resetData) and draws the initial state from it, so between episodes it is all there is."""
        name, keys, pos, has_gauss, cached_gaussian = self._env.task.random.get_state()
        return {"random": [name, keys.tolist(), int(pos), int(has_gauss), float(cached_gaussian)]}

    def set_state(self, state: dict) -> None:
        name, keys, pos, has_gauss, cached_gaussian = state["random"]
        self._env.task.random.set_state((name, np.asarray(keys, np.uint32), pos, has_gauss, cached_gaussian))
