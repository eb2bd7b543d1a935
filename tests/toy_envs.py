"""Small user-defined environments, as a user's own module would define them: importing this
module registers Gymnasium ids (``gym:toy_envs:ToyReach-v0`` makes Gymnasium import it), and
``make_dm_env`` is a dm_env factory (``dmenv:toy_envs:make_dm_env``). The others are bad on
purpose, one way each."""

from __future__ import annotations

import dm_env
import gymnasium
import numpy as np
from dm_env import specs
from gymnasium import spaces

LOW, HIGH = np.array([-2.0, -0.5]), np.array([2.0, 0.5])


class ToyReach(gymnasium.Env):
    """A point moved by the action towards a goal; Dict observations, asymmetric action bounds.
    ``actions`` records what the environment was given (after hmp rescaled it)."""

    def __init__(self):
        self.observation_space = spaces.Dict({"goal": spaces.Box(-1, 1, (2,)), "pos": spaces.Box(-5, 5, (2,))})
        self.action_space = spaces.Box(LOW.astype(np.float32), HIGH.astype(np.float32))
        self.actions = []

    def _obs(self):
        return {"goal": self.goal.astype(np.float32), "pos": self.pos.astype(np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.goal, self.pos = self.np_random.uniform(-1, 1, 2), np.zeros(2)
        return self._obs(), {}

    def step(self, action):
        self.actions.append(np.array(action))
        self.pos = self.pos + 0.1 * np.asarray(action, np.float64)
        distance = float(np.linalg.norm(self.pos - self.goal))
        return self._obs(), -distance, False, False, {"distance": distance, "label": "text is not logged"}


class ToyDiscrete(ToyReach):
    def __init__(self):
        super().__init__()
        self.action_space = spaces.Discrete(3)


class ToyImage(ToyReach):
    def __init__(self):
        super().__init__()
        self.observation_space = spaces.Box(0, 255, (16, 16, 3), np.uint8)


class ToyUnbounded(ToyReach):
    def __init__(self):
        super().__init__()
        self.action_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)


class ToyBroken(ToyReach):
    def __init__(self):
        raise RuntimeError("the simulator licence is missing")


class ToySigns(gymnasium.Env):
    """A contextual bandit in six action dimensions: each step shows a fresh sign pattern s in
    {-1, 1}^6 and pays mean_d s_d a_d. A policy that learns pushes its action towards s (about 0.6
    a step for a sigma-1 Gaussian whose mean sits at s); a uniform policy earns 0 on average."""

    def __init__(self):
        self.observation_space = spaces.Box(-1, 1, (6,))
        self.action_space = spaces.Box(-1, 1, (6,))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.signs = self.np_random.choice([-1.0, 1.0], 6)
        return self.signs.astype(np.float32), {}

    def step(self, action):
        reward = float(np.mean(self.signs * np.asarray(action, np.float64)))
        self.signs = self.np_random.choice([-1.0, 1.0], 6)
        return self.signs.astype(np.float32), reward, False, False, {}


for _name in ("ToyReach", "ToyDiscrete", "ToyImage", "ToyUnbounded", "ToyBroken", "ToySigns"):
    gymnasium.register(f"{_name}-v0", entry_point=f"toy_envs:{_name}", max_episode_steps=50)


class ToyDmEnv(dm_env.Environment):
    """A 1-d point to be pushed to +1 in 40 steps; dict observations; terminates at |x| >= 3."""

    def __init__(self, seed: int = 0):
        self._rng, self._x, self._t = np.random.default_rng(seed), 0.0, 0

    def reset(self):
        self._x, self._t = float(self._rng.uniform(-0.5, 0.5)), 0
        return dm_env.restart(self._observation())

    def _observation(self):
        return {"x": np.array([self._x], np.float64), "t": np.array([self._t / 40.0], np.float64)}

    def step(self, action):
        self._x += 0.2 * float(action[0])
        self._t += 1
        reward = -abs(self._x - 1.0)
        if abs(self._x) >= 3.0:
            return dm_env.termination(reward, self._observation())
        if self._t >= 40:
            return dm_env.truncation(reward, self._observation())
        return dm_env.transition(reward, self._observation())

    def observation_spec(self):
        return {"x": specs.Array((1,), np.float64, "x"), "t": specs.Array((1,), np.float64, "t")}

    def action_spec(self):
        return specs.BoundedArray((1,), np.float64, -1.0, 1.0, "push")


def make_dm_env(seed: int = 0) -> ToyDmEnv:
    return ToyDmEnv(seed)


def make_broken_dm_env():
    raise OSError("no such robot")


def make_not_an_env():
    return "not an environment"


class ToyRaises(ToyReach):
    """Its step raises on its 158th call (the 8th step of its fourth episode), as a user's simulator
    with a bug would."""

    def step(self, action):
        if len(self.actions) == 157:
            raise KeyError("joint_7")
        return super().step(action)


class ToyShapeChange(ToyReach):
    """Its observation grows by one entry in the middle of an episode."""

    def step(self, action):
        obs, *rest = super().step(action)
        if len(self.actions) == 20:
            self.observation_space = spaces.Dict({"goal": spaces.Box(-1, 1, (3,)), "pos": spaces.Box(-5, 5, (2,))})
            obs["goal"] = np.zeros(3, np.float32)
        return obs, *rest


class ToyArrayReward(ToyReach):
    """Its reward is a one-element array instead of a number."""

    def step(self, action):
        obs, reward, *rest = super().step(action)
        return obs, np.array([reward]), *rest


class ToyOldApi(ToyReach):
    """The old Gym API: step returns (obs, reward, done, info)."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated or truncated, info


class ToyNoTimeLimit(ToyReach):
    """Ends its own episodes (truncated after 30 steps) but is registered without max_episode_steps."""

    def step(self, action):
        obs, reward, terminated, _, info = super().step(action)
        return obs, reward, terminated, len(self.actions) % 30 == 0, info


# Environments with a fault in their own code, one each (tests/test_env_faults.py).
for _name in ("ToyRaises", "ToyShapeChange", "ToyArrayReward", "ToyOldApi"):
    gymnasium.register(f"{_name}-v0", entry_point=f"toy_envs:{_name}", max_episode_steps=50)
gymnasium.register("ToyNoTimeLimit-v0", entry_point="toy_envs:ToyNoTimeLimit")
