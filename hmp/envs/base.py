"""The environment interface the trainer uses, and the action-repeat wrapper.

Every family (dmc, gym, metaworld, anymal) adapts its simulator to ``Env``: float32 vector
observations, actions in [-1, 1]^D, and the Gymnasium split of episode ends into *terminated*
(no bootstrap) and *truncated* (time limit: bootstrap through it).

Checkpoints (hmp/checkpoint.py) are written between episodes, before ``reset``. There every
family's state is its random generator alone (``reset`` rebuilds the simulation from it), so
``get_state`` / ``set_state`` capture and restore exactly that, as plain JSON-ready data.
"""
from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    name: str
    obs_dim: int
    action_dim: int
    episode_steps: int  # environment steps before the time limit truncates an episode


@dataclasses.dataclass(frozen=True)
class Step:
    obs: np.ndarray  # [O] float32
    reward: float
    terminated: bool
    truncated: bool
    info: dict


class Env(Protocol):
    spec: EnvSpec

    def reset(self) -> np.ndarray:
        """Start an episode; returns the first observation [O]."""

    def step(self, action: np.ndarray) -> Step:
        """Apply action [D] in [-1, 1]."""

    def get_state(self) -> dict:
        """The random state that decides the next episodes, valid between episodes (before reset)."""

    def set_state(self, state: dict) -> None:
        """Restore ``get_state()``'s result; the next call is ``reset``."""

    def close(self) -> None: ...


class ActionRepeat:
    """Repeat each agent action ``repeat`` times: rewards summed, stop early at an episode end.

    This is the paper's two-step transition at repeat 2. Metrics in ``info`` are those of the
    last inner step (e.g. Metaworld's success flag).
    """

    def __init__(self, env: Env, repeat: int):
        self.env, self.repeat = env, repeat
        self.spec = env.spec

    def reset(self) -> np.ndarray:
        return self.env.reset()

    def step(self, action: np.ndarray) -> Step:
        total = 0.0
        for _ in range(self.repeat):
            step = self.env.step(action)
            total += step.reward
            if step.terminated or step.truncated:
                break
        return dataclasses.replace(step, reward=total)

    def get_state(self) -> dict:
        return self.env.get_state()

    def set_state(self, state: dict) -> None:
        self.env.set_state(state)

    def close(self) -> None:
        self.env.close()
