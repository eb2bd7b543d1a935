"""Gymnasium environments as ``gym:<id>``: any registered id with a bounded Box action space
(e.g. gym:HalfCheetah-v5, gym:Pendulum-v1), including ``gym:my_package.envs:MyEnv-v0``, where
Gymnasium imports ``my_package.envs`` (which registers ``MyEnv-v0``) first.

One single (non-vector) environment, seeded through ``reset(seed=seed)`` on its first reset and
continuing that random stream afterwards. Actions in [-1, 1] are rescaled to the Box bounds
(Humanoid's are ±0.4, InvertedPendulum's ±3); observations (a Box, or a Dict / Tuple of them)
are flattened to one float32 vector. ``terminated`` and ``truncated`` are kept as Gymnasium
reports them: terminated is a failure state (Hopper, Walker2d, Ant and Humanoid falling), no
bootstrap; truncated is the TimeLimit, bootstrap through it. Refused with one line each: a
Discrete (or other non-Box) action space, unbounded actions, image observations.

Exact resume: between episodes the state that decides the next ones is the env's ``np_random``
(MuJoCo tasks reset from it), which checkpoints capture. An environment that draws from other
generators (Python's ``random``, its own numpy generator) resumes, but not bit-for-bit.

Why not ``gymnasium.vector``: in Gymnasium 1.x vector envs autoreset by default in NEXT_STEP
mode. The ``step`` after an episode ends ignores the action and returns the *reset*
observation with reward 0, so the pair (last obs, reset obs) is not a transition and must not
enter replay. Here the trainer sees the episode end and calls ``reset`` itself, so no such
pseudo-transition exists.
"""

from __future__ import annotations

import difflib

import numpy as np

from hmp.envs.base import EnvFault, EnvSpec, Step, check_action_bounds, render_gymnasium, rescale, scalar_info

_STEP_API = (
    "step() returned {}; Gymnasium's API (which hmp needs) returns (obs, reward, terminated, truncated, "
    "info), the old Gym API 4 values"
)


def _what(result) -> str:
    """What an environment's call returned, for a message: "4 values", or its type."""
    return f"{len(result)} values" if isinstance(result, tuple) else f"a {type(result).__name__}"


def task_names() -> list[str]:
    """The MuJoCo v5 ids in the Gymnasium registry (what `hmp envs gym` lists; any id works)."""
    import gymnasium

    return [
        env_id
        for env_id, spec in gymnasium.registry.items()
        if env_id.endswith("-v5") and str(spec.entry_point).startswith("gymnasium.envs.mujoco")
    ]


def _make(env_id: str, max_episode_steps: int | None):
    """gymnasium.make, with every way it can fail as one ValueError line."""
    import gymnasium

    try:
        return gymnasium.make(env_id, max_episode_steps=max_episode_steps)
    except gymnasium.error.Error:  # unknown id, namespace or version
        close = difflib.get_close_matches(env_id, list(gymnasium.registry), n=3, cutoff=0.6)
        hint = (
            f"did you mean {', '.join('gym:' + c for c in close)}?" if close else "`hmp envs gym` lists the MuJoCo ones"
        )
        raise ValueError(f"unknown environment 'gym:{env_id}' (not in Gymnasium's registry); {hint}") from None
    except ImportError as error:
        raise ValueError(f"gym:{env_id}: cannot import its module ({error})") from None
    except Exception as error:  # the environment's own constructor failed
        raise ValueError(f"gym:{env_id}: making the environment failed: {type(error).__name__}: {error}") from None


def _leaves(space):
    """The non-composite subspaces of a (possibly nested) Dict / Tuple space."""
    from gymnasium import spaces

    if isinstance(space, (spaces.Dict, spaces.Tuple)):
        children = space.spaces.values() if isinstance(space, spaces.Dict) else space.spaces
        for child in children:
            yield from _leaves(child)
    else:
        yield space


def _check_observations(name: str, space) -> None:
    """Vector observations only: an image (a Box of rank 3, or of uint8 and rank 2) is refused."""
    from gymnasium import spaces

    for leaf in _leaves(space):
        if isinstance(leaf, spaces.Box) and (len(leaf.shape) >= 3 or (leaf.dtype == np.uint8 and len(leaf.shape) >= 2)):
            raise ValueError(
                f"{name}: image observations (shape {leaf.shape}, {leaf.dtype}) are not supported; "
                "hmp's networks are MLPs on vector observations"
            )
    try:
        spaces.flatdim(space)
    except (NotImplementedError, ValueError) as error:
        raise ValueError(f"{name}: cannot flatten its observation space {space} ({error})") from None


class GymEnv:
    """``max_episode_steps`` overrides the registered time limit (tests use a short one);
    ``GymEnv.wrap`` adapts an environment made elsewhere (hmp.envs.register)."""

    exact_resume = True

    def __init__(self, env_id: str, seed: int, max_episode_steps: int | None = None):
        self._setup(_make(env_id, max_episode_steps), f"gym:{env_id}", seed)

    @classmethod
    def wrap(cls, env, name: str, seed: int) -> GymEnv:
        adapted = cls.__new__(cls)
        adapted._setup(env, name, seed)
        return adapted

    def _setup(self, env, name: str, seed: int) -> None:
        from gymnasium import spaces

        self._env = env
        space = env.action_space
        if not isinstance(space, spaces.Box):
            raise ValueError(
                f"{name}: hmp trains continuous control and needs a Box action space, got "
                f"{type(space).__name__} ({space})"
            )
        check_action_bounds(name, space.low, space.high)
        _check_observations(name, env.observation_space)
        self._low, self._high, self._dtype = space.low, space.high, space.dtype
        self._obs_space = env.observation_space
        self._seed: int | None = seed
        limit = env.spec.max_episode_steps if env.spec is not None else None
        try:  # an env wrapped in TimeLimit by hand has no spec to say so
            limit = limit or env.get_wrapper_attr("_max_episode_steps")
        except AttributeError:
            pass
        # No time limit: its episodes end when it says so, and evaluations cut them (RunConfig.eval_max_steps).
        self.spec = EnvSpec(
            name, int(spaces.flatdim(self._obs_space)), int(space.shape[0]), int(limit) if limit else None
        )

    def _flatten(self, obs) -> np.ndarray:
        from gymnasium import spaces

        return np.asarray(spaces.flatten(self._obs_space, obs), np.float32).ravel()

    def reset(self) -> np.ndarray:
        result = self._env.reset(seed=self._seed)
        if not (isinstance(result, tuple) and len(result) == 2):
            raise EnvFault(f"reset() returned {_what(result)}; Gymnasium's API (which hmp needs) returns (obs, info)")
        self._seed = None  # later resets continue the seeded stream
        return self._flatten(result[0])

    def step(self, action: np.ndarray) -> Step:
        try:
            result = self._env.step(rescale(action, self._low, self._high).astype(self._dtype))
        except ValueError as error:  # Gymnasium's own wrappers (TimeLimit) unpack the five values first
            if "(expected 5, got 4)" in str(error):
                raise EnvFault(_STEP_API.format("4 values")) from error
            raise
        if not (isinstance(result, tuple) and len(result) == 5):
            raise EnvFault(_STEP_API.format(_what(result)))
        obs, reward, terminated, truncated, info = result
        if np.ndim(reward) != 0:
            raise EnvFault(f"step() returned a reward of shape {np.shape(reward)}; expected a number")
        return Step(self._flatten(obs), float(reward), bool(terminated), bool(truncated), scalar_info(info))

    def render(self, height: int, width: int) -> np.ndarray:
        return render_gymnasium(self._env, self.spec.name, height, width)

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
