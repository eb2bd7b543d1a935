"""The environment interface the trainer uses, and the action-repeat wrapper.

Every family (dmc, gym, metaworld, anymal) adapts its simulator to ``Env``: float32 vector
observations, actions in [-1, 1]^D, and the Gymnasium split of episode ends into *terminated*
(no bootstrap) and *truncated* (time limit: bootstrap through it).

Checkpoints (hmp/checkpoint.py) are written between episodes, before ``reset``. There every
family's state is its random generator alone (``reset`` rebuilds the simulation from it), so
``get_state`` / ``set_state`` capture and restore exactly that, as plain JSON-ready data. A family
whose ``get_state`` also captures an episode under way (``resumes_mid_episode``, ANYmal: its
MuJoCo integration state, ``mujoco_state``) is checkpointed at any step instead, which matters
where several seeds train together and their episodes end early at different steps.
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Protocol

import numpy as np

from hmp.signals import SignalStop


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    name: str
    obs_dim: int
    action_dim: int
    episode_steps: int | None  # environment steps before the time limit truncates an episode; None: no limit


@dataclasses.dataclass(frozen=True)
class Step:
    obs: np.ndarray  # [O] float32
    reward: float
    terminated: bool
    truncated: bool
    info: dict


class Env(Protocol):
    spec: EnvSpec
    # False where get_state cannot capture the environment's random state (a generic dm_env): a
    # resumed run then continues, but is not bit-for-bit the uninterrupted one.
    exact_resume: bool

    def reset(self) -> np.ndarray:
        """Start an episode; returns the first observation [O]."""

    def step(self, action: np.ndarray) -> Step:
        """Apply action [D] in [-1, 1]."""

    def get_state(self) -> dict:
        """The random state that decides the next episodes, valid between episodes (before reset);
        where ``resumes_mid_episode`` is True, valid at any step (the episode under way too)."""

    def set_state(self, state: dict) -> None:
        """Restore ``get_state()``'s result; the next call is ``reset``, or ``step`` where the
        state was taken during an episode."""

    def close(self) -> None: ...

    # Optional (hmp eval --video): render(height, width) -> [H, W, 3] uint8, offscreen.
    # Optional: resumes_mid_episode (default False), True where get_state captures an episode under way.


class EnvFault(Exception):
    """An environment's own code raised, or returned what hmp cannot use: a fault in that code
    (exit status 1), where hmp says which environment, which call and which step."""


class Checked:
    """An environment as ``make_env`` returns it: an exception from its ``reset`` or ``step``, an
    observation of another shape than its spec's or a reward that is not a number becomes an
    EnvFault naming the environment, the call and the step of the episode. Everything else is
    the environment's own."""

    def __init__(self, env: Env):
        self.env, self.spec, self._t = env, env.spec, 0

    def __getattr__(self, name):  # optional attributes (render, exact_resume, ...) as the environment has them
        if name == "env" or name.startswith("__"):  # not set yet (copy, pickle): no recursion
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self) -> np.ndarray:
        self._t = 0
        return self._obs(self._call("reset()", self.env.reset), "reset()")

    def step(self, action: np.ndarray) -> Step:
        self._t += 1
        step = self._call("step()", self.env.step, action)
        if not isinstance(step.reward, numbers.Real):
            raise self.fault(
                f"step() returned a reward of type {type(step.reward).__name__}{_shape(step.reward)}; expected a number"
            )
        self._obs(step.obs, "step()")
        return step

    def _call(self, what: str, call, *args):
        try:
            return call(*args)
        except SignalStop:
            raise
        except EnvFault as error:  # the adapter's own check (hmp.envs.gym): located here
            raise self.fault(str(error)) from None
        except Exception as error:
            raise self.fault(f"{what} raised {type(error).__name__}: {error}") from error

    def _obs(self, obs, what: str) -> np.ndarray:
        shape = np.shape(obs)
        if shape != (self.spec.obs_dim,):
            raise self.fault(f"{what} returned an observation of shape {shape}, expected ({self.spec.obs_dim},)")
        return obs

    def fault(self, what: str) -> EnvFault:
        where = "at its reset" if self._t == 0 else f"at step {self._t} of its episode"
        return EnvFault(f"environment {self.spec.name}: {what} ({where})")


def _shape(value) -> str:
    return f" of shape {np.shape(value)}" if np.ndim(value) else ""


def mujoco_state(model, data) -> list[float]:
    """MuJoCo's integration state (time, qpos, qvel, act, solver warm start, controls, applied
    forces, mocap, plugin state): everything ``mj_step`` reads, so that restoring it continues
    the simulation bit for bit. A list of floats, as JSON keeps them exactly."""
    import mujoco

    what = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, what))
    mujoco.mj_getState(model, data, state, what)
    return state.tolist()


def set_mujoco_state(model, data, state: list[float]) -> None:
    """Restore ``mujoco_state``'s result. The derived quantities (body poses, contacts, forces)
    stay stale until the next ``mj_step`` computes them: ``mj_forward`` here would also overwrite
    the solver's warm start (MuJoCo 3.3), and the continuation would no longer be bit for bit."""
    import mujoco

    what = mujoco.mjtState.mjSTATE_INTEGRATION
    values, size = np.asarray(state, np.float64), mujoco.mj_stateSize(model, what)
    if values.shape != (size,):
        raise ValueError(f"a MuJoCo state of {values.size} values, expected {size}")
    mujoco.mj_setState(model, data, values, what)


def check_action_bounds(name: str, low: np.ndarray, high: np.ndarray) -> None:
    """Refuse actions hmp cannot rescale from [-1, 1]: not a vector, unbounded, or empty intervals."""
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    if low.ndim != 1:
        raise ValueError(f"{name}: hmp needs a vector of continuous actions, got action shape {low.shape}")
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError(
            f"{name}: its actions are unbounded (low {low.min()}, high {high.max()}); hmp rescales "
            "actions from [-1, 1] to finite bounds: wrap the environment to give it some"
        )
    if not (high > low).all():
        raise ValueError(f"{name}: every action bound needs low < high, got low {low.tolist()}, high {high.tolist()}")


def rescale(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """An agent action, clipped to [-1, 1] (what the environment executes), mapped onto [low, high]."""
    return low + (np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (high - low)


def scalar_info(info: dict) -> dict:
    """The numeric scalar entries of an ``info`` dict, as floats (evaluation logs them)."""
    return {
        k: float(v)
        for k, v in info.items()
        if isinstance(v, (bool, int, float, np.number, np.bool_))
        or (isinstance(v, np.ndarray) and v.ndim == 0 and v.dtype.kind in "biuf")
    }


def render_gymnasium(env, name: str, height: int, width: int) -> np.ndarray:
    """An RGB frame of a Gymnasium env: MuJoCo ones offscreen at any time (their renderer exists
    whatever the render_mode), others only if made with render_mode="rgb_array"."""
    unwrapped = env.unwrapped
    renderer = getattr(unwrapped, "mujoco_renderer", None)
    if renderer is not None:
        renderer.width, renderer.height = width, height
        unwrapped.render_mode = "rgb_array"
        return np.asarray(unwrapped.render())
    if env.render_mode == "rgb_array":
        return np.asarray(env.render())
    raise ValueError(f"{name} cannot render offscreen: make it with render_mode='rgb_array'")


class ActionRepeat:
    """Repeat each agent action ``repeat`` times: rewards summed, stop early at an episode end.

    This is the paper's two-step transition at repeat 2. Metrics in ``info`` are those of the
    last inner step (e.g. Metaworld's success flag).
    """

    def __init__(self, env: Env, repeat: int):
        self.env, self.repeat = env, repeat
        self.spec, self.exact_resume = env.spec, getattr(env, "exact_resume", True)
        self.resumes_mid_episode = getattr(env, "resumes_mid_episode", False)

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

    def render(self, height: int, width: int) -> np.ndarray:
        if not hasattr(self.env, "render"):
            raise ValueError(f"{self.spec.name} cannot render")
        return self.env.render(height, width)

    def close(self) -> None:
        self.env.close()
