"""Meta-World MT1 tasks as ``metaworld:<task>-v3`` (e.g. metaworld:reach-v3).

``gym.make("Meta-World/MT1", env_name=task, seed=seed)``: a single Sawyer arm env whose goal
and object positions are redrawn from the task's 50 variations at every reset (from the seeded
stream). Observation 39-d, action 4-d in [-1, 1] (end-effector motion and gripper). Episodes
never terminate (success does not end them in MT1 training); the 500-step limit is a
truncation, so bootstrap through it. ``info["success"]`` (0 or 1) is passed on as
``Step.info["success"]``. Only ``-v3`` task names exist in Meta-World 3.x.
"""

from __future__ import annotations

import numpy as np

from hmp.envs.base import EnvSpec, Step, render_gymnasium, rescale
from hmp.extras import require


def task_names() -> list[str]:
    metaworld = require("metaworld", "metaworld", "metaworld:<task>")
    return sorted(metaworld.ALL_V3_ENVIRONMENTS)


class MetaworldEnv:
    exact_resume = True

    def __init__(self, task: str, seed: int):
        import gymnasium

        require("metaworld", "metaworld", "metaworld:<task>")  # registers the Meta-World/* ids
        # The checker only warns that Meta-World's observations leave their declared Box.
        self._env = gymnasium.make("Meta-World/MT1", env_name=task, seed=seed, disable_env_checker=True)
        space = self._env.action_space
        self._low, self._high = space.low, space.high
        self.spec = EnvSpec(
            f"metaworld:{task}",
            int(self._env.observation_space.shape[0]),
            int(space.shape[0]),
            int(self._env.unwrapped.max_path_length),
        )

    def reset(self) -> np.ndarray:
        obs, _ = self._env.reset()
        return np.asarray(obs, np.float32)

    def step(self, action: np.ndarray) -> Step:
        obs, reward, terminated, truncated, info = self._env.step(
            rescale(action, self._low, self._high).astype(np.float32)
        )
        return Step(
            np.asarray(obs, np.float32),
            float(reward),
            bool(terminated),
            bool(truncated),
            {"success": float(info["success"])},
        )

    def render(self, height: int, width: int) -> np.ndarray:
        return render_gymnasium(self._env, self.spec.name, height, width)

    def get_state(self) -> dict:
        """Meta-World's own checkpoint (the task sampler's and the env's random generators) less
        its task list, which the seed rebuilds: restoring never unpickles data from a file."""
        _, saved = self._env.get_wrapper_attr("get_checkpoint")()
        return {k: v for k, v in saved.items() if k != "tasks"}

    def set_state(self, state: dict) -> None:
        env_id, saved = self._env.get_wrapper_attr("get_checkpoint")()
        self._env.get_wrapper_attr("load_checkpoint")([(env_id, {**saved, **state})])

    def close(self) -> None:
        self._env.close()
