"""Environment registry: ``<family>:<name>`` -> an ``Env`` with the action repeat applied."""
from __future__ import annotations

import difflib
import os

# Headless machines: no X display for GLFW; nothing here renders.
os.environ.setdefault("MUJOCO_GL", "egl")

from hmp.envs.base import ActionRepeat, Env, EnvSpec, Step

FAMILIES = ("dmc",)


def list_envs(family: str | None = None) -> list[str]:
    """Every registered name, ``family:name``."""
    names = []
    if family in (None, "dmc"):
        from hmp.envs import dmc
        names += [f"dmc:{t}" for t in dmc.task_names()]
    return names


def _unknown(name: str) -> ValueError:
    close = difflib.get_close_matches(name, list_envs(), n=3, cutoff=0.6)
    hint = f"; did you mean {', '.join(close)}?" if close else "; `hmp envs` lists them"
    return ValueError(f"unknown environment {name!r}{hint}")


def make_env(name: str, seed: int = 0, action_repeat: int = 1) -> Env:
    family, _, task = name.partition(":")
    if family == "dmc":
        from hmp.envs import dmc
        if task not in dmc.task_names():
            raise _unknown(name)
        env = dmc.DMCEnv(task, seed)
    else:
        raise _unknown(name)
    return ActionRepeat(env, action_repeat) if action_repeat > 1 else env


__all__ = ["ActionRepeat", "Env", "EnvSpec", "FAMILIES", "Step", "list_envs", "make_env"]
