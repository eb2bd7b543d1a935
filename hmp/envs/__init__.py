"""Environment registry: ``<family>:<name>`` -> an ``Env`` with the action repeat applied.

Families: ``dmc`` (DeepMind Control Suite), ``gym`` (Gymnasium MuJoCo v5), ``metaworld``
(Meta-World MT1, v3 tasks) and ``anymal`` (ANYmal C on MuJoCo Menagerie). Each family's module
and simulator package are imported only when that family is listed or made.
"""
from __future__ import annotations

import difflib
import importlib
import os

# Headless machines: no X display for GLFW; nothing here renders.
os.environ.setdefault("MUJOCO_GL", "egl")

from hmp.envs.base import ActionRepeat, Env, EnvSpec, Step

FAMILIES = ("dmc", "gym", "metaworld", "anymal")
_ENV_CLASS = {"dmc": "DMCEnv", "gym": "GymEnv", "metaworld": "MetaworldEnv", "anymal": "AnymalEnv"}


def _module(family: str):
    return importlib.import_module(f"hmp.envs.{family}")


def list_envs(family: str | None = None) -> list[str]:
    """Every registered name, ``family:name``, of one family or of all."""
    if family is not None and family not in FAMILIES:
        raise ValueError(f"unknown environment family {family!r}; families: {', '.join(FAMILIES)}")
    families = FAMILIES if family is None else (family,)
    return [f"{f}:{task}" for f in families for task in _module(f).task_names()]


def _unknown(name: str) -> ValueError:
    family = name.partition(":")[0]
    # A known family only needs its own names (and imports only its own simulator).
    candidates = list_envs(family if family in FAMILIES else None)
    close = difflib.get_close_matches(name, candidates, n=3, cutoff=0.6)
    hint = f"; did you mean {', '.join(close)}?" if close else "; `hmp envs` lists them"
    return ValueError(f"unknown environment {name!r}{hint}")


def make_env(name: str, seed: int = 0, action_repeat: int = 1) -> Env:
    family, _, task = name.partition(":")
    if family not in FAMILIES or task not in _module(family).task_names():
        raise _unknown(name)
    env = getattr(_module(family), _ENV_CLASS[family])(task, seed)
    return ActionRepeat(env, action_repeat) if action_repeat > 1 else env


__all__ = ["ActionRepeat", "Env", "EnvSpec", "FAMILIES", "Step", "list_envs", "make_env"]
