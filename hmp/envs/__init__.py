"""Environment registry: ``<family>:<name>`` -> an ``Env`` with the action repeat applied.

Families: ``dmc`` (DeepMind Control Suite), ``gym`` (any Gymnasium id with a bounded Box action
space; ``hmp envs gym`` lists the MuJoCo v5 ones), ``metaworld`` (Meta-World MT1, v3 tasks),
``anymal`` (ANYmal C on MuJoCo Menagerie) and ``dmenv`` (``dmenv:<module>:<factory>``, any
dm_env factory). ``register`` adds a name of your own from Python. Each family's module and
simulator package are imported only when that family is listed or made.
"""

from __future__ import annotations

import difflib
import importlib
import os
from collections.abc import Callable

# Headless machines: no X display for GLFW; rendering (hmp eval --video) goes through EGL or OSMesa.
os.environ.setdefault("MUJOCO_GL", "egl")

from hmp.envs.base import ActionRepeat, Checked, Env, EnvFault, EnvSpec, Step

FAMILIES = ("dmc", "gym", "metaworld", "anymal")  # the families with a list of names (`hmp envs`)
OPEN_FAMILIES = ("gym", "dmenv")  # families that take names beyond any list
_ENV_CLASS = {"dmc": "DMCEnv", "gym": "GymEnv", "metaworld": "MetaworldEnv", "anymal": "AnymalEnv"}
_REGISTERED: dict[str, Callable[[int], object]] = {}


def register(name: str, factory: Callable[[int], object]) -> None:
    """Make ``name`` an environment: ``factory(seed)`` returns a ``gymnasium.Env``, a
    ``dm_env.Environment`` or an hmp ``Env``; hmp adapts the first two (action rescaling,
    flattened observations, the checks of their family). Registering a name again replaces it.

    Example: ``hmp.envs.register("my:reacher", lambda seed: MyReacherEnv())``, then
    ``hmp.cli.main(["train", "--env", "my:reacher"])`` in the same process.
    """
    family = name.partition(":")[0]
    if not isinstance(name, str) or not name.strip() or any(c.isspace() for c in name):
        raise ValueError(f"environment names are non-empty strings without spaces, got {name!r}")
    if family in FAMILIES + OPEN_FAMILIES:
        raise ValueError(
            f"{name!r}: the family {family!r} is hmp's own; register under another prefix, "
            f"e.g. 'my:{name.partition(':')[2] or name}'"
        )
    if not callable(factory):
        raise ValueError(f"register({name!r}, ...): the factory must be callable, got {type(factory).__name__}")
    _REGISTERED[name] = factory


def _adapt(made, name: str, seed: int) -> Env:
    """A registered factory's product as an hmp Env."""
    import gymnasium

    if isinstance(made, gymnasium.Env):
        from hmp.envs.gym import GymEnv

        return GymEnv.wrap(made, name, seed)
    import dm_env  # a dependency of dm-control, in the core

    if isinstance(made, dm_env.Environment):
        from hmp.envs.dmenv import DMEnv

        return DMEnv(made, name)
    if all(hasattr(made, attr) for attr in ("spec", "reset", "step", "get_state", "set_state", "close")):
        return made
    raise ValueError(
        f"{name}: the registered factory returned a {type(made).__name__}; expected a "
        "gymnasium.Env, a dm_env.Environment or an hmp Env"
    )


def _module(family: str):
    return importlib.import_module(f"hmp.envs.{family}")


def list_envs(family: str | None = None) -> list[str]:
    """Every listed name, ``family:name``, of one family or of all (then with the registered ones)."""
    if family is not None and family not in FAMILIES:
        raise ValueError(f"unknown environment family {family!r}; families: {', '.join(FAMILIES)}")
    if family is not None:
        return [f"{family}:{task}" for task in _module(family).task_names()]
    listed = []
    for name in FAMILIES:  # all of them: those whose optional package is installed
        try:
            listed += [f"{name}:{task}" for task in _module(name).task_names()]
        except ValueError:  # extras.require: the family's extra is not installed
            continue
    return listed + sorted(_REGISTERED)


def _unknown(name: str) -> ValueError:
    family = name.partition(":")[0]
    # A known family only needs its own names (and imports only its own simulator).
    candidates = list_envs(family if family in FAMILIES else None)
    close = difflib.get_close_matches(name, candidates, n=3, cutoff=0.6)
    hint = f"; did you mean {', '.join(close)}?" if close else "; `hmp envs` lists them"
    return ValueError(f"unknown environment {name!r}{hint}")


# The values of MUJOCO_GL that dm_control accepts (it refuses any other when imported).
MUJOCO_GL_VALUES = (
    "",
    "0",
    "1",
    "disable",
    "disabled",
    "egl",
    "enable",
    "enabled",
    "false",
    "glfw",
    "off",
    "on",
    "osmesa",
    "true",
)


def check_mujoco_gl() -> None:
    """ValueError (one line) for a MUJOCO_GL that MuJoCo's renderers do not know."""
    value = os.environ.get("MUJOCO_GL", "")
    if value.lower() not in MUJOCO_GL_VALUES:
        raise ValueError(
            f"MUJOCO_GL={value} is not a MuJoCo renderer; use egl (the default) or osmesa, or leave it unset"
        )


def make_env(name: str, seed: int = 0, action_repeat: int = 1) -> Env:
    check_mujoco_gl()
    family, _, task = name.partition(":")
    if name in _REGISTERED:
        try:
            made = _REGISTERED[name](seed)
        except Exception as error:
            raise ValueError(f"{name}: the registered factory failed: {type(error).__name__}: {error}") from None
        env = _adapt(made, name, seed)
    elif family == "dmenv":
        from hmp.envs.dmenv import make

        env = make(task, seed)
    elif family == "gym":
        from hmp.envs.gym import GymEnv

        env = GymEnv(task, seed)
    elif family in FAMILIES and task in _module(family).task_names():
        env = getattr(_module(family), _ENV_CLASS[family])(task, seed)
    else:
        raise _unknown(name)
    env = Checked(env)
    return ActionRepeat(env, action_repeat) if action_repeat > 1 else env


__all__ = [
    "ActionRepeat",
    "Env",
    "EnvFault",
    "EnvSpec",
    "FAMILIES",
    "OPEN_FAMILIES",
    "Step",
    "list_envs",
    "make_env",
    "register",
]
