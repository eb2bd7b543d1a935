"""Any dm_env environment as ``dmenv:<module>:<factory>``: hmp imports ``module`` and calls
``factory(seed=seed)`` (or ``factory()`` when it takes no ``seed``), which must return a
``dm_env.Environment``; ``DMEnv`` also adapts one made elsewhere (``hmp.envs.register``) and
is the base of the Control Suite family.

The action spec must be a bounded vector (a ``BoundedArray``): actions in [-1, 1] are rescaled to
its bounds. Observations (an array or a dict of arrays) are flattened in key order; images are
refused. A last time step with discount 0 is a termination (no bootstrap), any other last step a
truncation. A generic dm_env has no way to capture its random state, so its runs resume, but not
bit-for-bit (``exact_resume`` is False; the Control Suite family captures its task's generator).
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Mapping

import numpy as np

from hmp.envs.base import EnvSpec, Step, check_action_bounds, rescale


def _arrays(spec) -> list:
    """The array specs of an observation spec (an array spec or a (nested) mapping of them)."""
    if isinstance(spec, Mapping):
        return [leaf for value in spec.values() for leaf in _arrays(value)]
    return [spec]


def _flatten(observation) -> np.ndarray:
    if isinstance(observation, Mapping):
        return np.concatenate([_flatten(v) for v in observation.values()])
    return np.asarray(observation, np.float32).ravel()


class DMEnv:
    exact_resume = False

    def __init__(self, env, name: str):
        import dm_env

        if not isinstance(env, dm_env.Environment):
            raise ValueError(f"{name}: expected a dm_env.Environment, got {type(env).__name__}")
        self._env = env
        action_spec = env.action_spec()
        if not hasattr(action_spec, "minimum"):
            raise ValueError(
                f"{name}: hmp trains continuous control and needs a bounded action spec "
                f"(dm_env.specs.BoundedArray), got {action_spec}"
            )
        shape = tuple(action_spec.shape)
        self._low = np.broadcast_to(np.asarray(action_spec.minimum, np.float64), shape)
        self._high = np.broadcast_to(np.asarray(action_spec.maximum, np.float64), shape)
        check_action_bounds(name, self._low, self._high)
        for spec in _arrays(env.observation_spec()):
            if len(spec.shape) >= 3 or (np.dtype(spec.dtype) == np.uint8 and len(spec.shape) >= 2):
                raise ValueError(
                    f"{name}: image observations ({spec.name or 'an array'} of shape {spec.shape}, "
                    f"{np.dtype(spec.dtype)}) are not supported; hmp's networks are MLPs on vectors"
                )
        obs_dim = sum(int(np.prod(spec.shape)) for spec in _arrays(env.observation_spec()))
        steps = int(getattr(env, "_step_limit", 0) or 0)  # the Control Suite's time limit; 0: not known
        self.spec = EnvSpec(name, obs_dim, shape[0], steps)

    def reset(self) -> np.ndarray:
        return _flatten(self._env.reset().observation)

    def step(self, action: np.ndarray) -> Step:
        ts = self._env.step(rescale(action, self._low, self._high))
        last = ts.last()
        terminated = bool(last and ts.discount == 0.0)
        return Step(_flatten(ts.observation), float(ts.reward or 0.0), terminated, bool(last and not terminated), {})

    def render(self, height: int, width: int) -> np.ndarray:
        """Camera 0 of a MuJoCo-based dm_env (the Control Suite's and anything with ``physics``)."""
        physics = getattr(self._env, "physics", None)
        if physics is None:
            raise ValueError(f"{self.spec.name} cannot render: it has no MuJoCo physics")
        return np.asarray(physics.render(height, width, camera_id=0))

    def get_state(self) -> dict:
        return {}  # nothing that a generic dm_env lets us capture

    def set_state(self, state: dict) -> None:
        pass

    def close(self) -> None:
        self._env.close()


def make(target: str, seed: int) -> DMEnv:
    """``"my_package.envs:make_env"`` -> that factory's environment for ``seed``."""
    name = f"dmenv:{target}"
    module_name, sep, factory_name = target.rpartition(":")
    if not sep or not module_name or not factory_name:
        raise ValueError(f"{name}: expected dmenv:<module>:<factory>, e.g. dmenv:my_package.envs:make_env")
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise ValueError(f"{name}: cannot import {module_name} ({error})") from None
    factory = getattr(module, factory_name, None)
    if not callable(factory):
        raise ValueError(f"{name}: {module_name} has no callable {factory_name}")
    try:
        takes_seed = "seed" in inspect.signature(factory).parameters
    except (TypeError, ValueError):
        takes_seed = False
    try:
        env = factory(seed=seed) if takes_seed else factory()
    except Exception as error:
        raise ValueError(f"{name}: the factory failed: {type(error).__name__}: {error}") from None
    return DMEnv(env, name)
