"""Gymnasium MuJoCo tasks as ``gym:<Name>-v5`` (e.g. gym:HalfCheetah-v5, gym:Hopper-v5).

One single (non-vector) environment, seeded through ``reset(seed=seed)`` on its first reset and
continuing that random stream afterwards. Actions in [-1, 1] are rescaled to the task's Box
bounds (Humanoid's are ±0.4, InvertedPendulum's ±3). ``terminated`` and ``truncated`` are kept
as Gymnasium reports them: terminated is a failure state (Hopper, Walker2d, Ant and Humanoid
falling), no bootstrap; truncated is the TimeLimit (1000 steps for the locomotion tasks),
bootstrap through it.

Why not ``gymnasium.vector``: in Gymnasium 1.x vector envs autoreset by default in NEXT_STEP
mode. The ``step`` after an episode ends ignores the action and returns the *reset*
observation with reward 0, so the pair (last obs, reset obs) is not a transition and must not
enter replay. Here the trainer sees the episode end and calls ``reset`` itself, so no such
pseudo-transition exists.
"""
from __future__ import annotations

import numpy as np

from hmp.envs.base import EnvSpec, Step


def task_names() -> list[str]:
    """The MuJoCo v5 ids in the Gymnasium registry."""
    import gymnasium
    return [env_id for env_id, spec in gymnasium.registry.items()
            if env_id.endswith("-v5") and str(spec.entry_point).startswith("gymnasium.envs.mujoco")]


class GymEnv:
    """``max_episode_steps`` overrides the registered time limit (tests use a short one)."""

    def __init__(self, env_id: str, seed: int, max_episode_steps: int | None = None):
        import gymnasium
        self._env = gymnasium.make(env_id, max_episode_steps=max_episode_steps)
        space = self._env.action_space
        self._low, self._high, self._dtype = space.low, space.high, space.dtype
        self._seed: int | None = seed
        self.spec = EnvSpec(f"gym:{env_id}", int(np.prod(self._env.observation_space.shape)),
                            int(space.shape[0]), int(self._env.spec.max_episode_steps))

    def reset(self) -> np.ndarray:
        obs, _ = self._env.reset(seed=self._seed)
        self._seed = None  # later resets continue the seeded stream
        return np.asarray(obs, np.float32).ravel()

    def step(self, action: np.ndarray) -> Step:
        action = self._low + (np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (self._high - self._low)
        obs, reward, terminated, truncated, info = self._env.step(action.astype(self._dtype))
        scalars = {k: float(v) for k, v in info.items() if np.ndim(v) == 0}  # e.g. x_velocity
        return Step(np.asarray(obs, np.float32).ravel(), float(reward), bool(terminated), bool(truncated), scalars)

    def get_state(self) -> dict:
        """The env's ``np_random`` bit generator (``reset`` resets the MuJoCo data and draws the
        initial state from it), or, before the first reset, the seed that reset will use."""
        if self._seed is not None:
            return {"seed": self._seed}
        return {"np_random": self._env.unwrapped.np_random.bit_generator.state}

    def set_state(self, state: dict) -> None:
        if "seed" in state:
            self._seed = state["seed"]
            return
        rng = np.random.default_rng()  # PCG64, the generator Gymnasium seeds
        rng.bit_generator.state = state["np_random"]
        self._env.unwrapped.np_random = rng
        self._seed = None

    def close(self) -> None:
        self._env.close()
