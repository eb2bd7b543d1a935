"""ANYmal C locomotion on flat ground as ``anymal:walk`` and ``anymal:run``.

The robot is MuJoCo Menagerie's ANYmal C, loaded through the ``mujoco-menagerie`` package (which
downloads it on first use, or reads ``$MENAGERIE_ROOT/anybotics_anymal_c/`` offline). Its
position actuators (kp 100, ±80 N·m, joint damping 1) are the PD controller: each 20 ms
environment step (50 Hz; the agent's action repeat of 2 makes its decisions 25 Hz) takes joint
targets ``target = STAND + ACTION_SCALE * a`` for ``a`` in [-1, 1]^12.

Standing pose (the model ships no keyframe): legged_gym's ANYmal C defaults, HAA 0, HFE +0.4 /
KFE -0.8 on the front legs and HFE -0.4 / KFE +0.8 on the hind legs (knees point inwards). The
right legs' joint axes read ``-1 0 0`` in the MJCF, but their bodies are mirrored as well, so
every HFE and KFE axis is +y in the base frame and the left and right values are equal. Held
with zero action, the base settles at ``NOMINAL_HEIGHT`` (the position servos sag ~0.14 rad
at the knees under the 50 kg robot), upright and still.

Observation, 45 values, all in the base frame (scales as legged_gym's, to keep them O(1)):
  [0:3]   base linear velocity * 2        [3:6]   base angular velocity * 0.25
  [6:9]   gravity direction (unit)        [9:21]  joint positions - STAND
  [21:33] joint velocities * 0.05         [33:45] previous action
Joints are ordered LF, RF, LH, RH, each HAA, HFE, KFE (the actuator order).

Reward, in [0, 1], the product of three ``dm_control`` tolerance terms and two small penalties:
  move    = 1 at forward speed v_x = target, Gaussian falling to 0.1 at v_x = 0 and 2 * target
  upright = (1 + cos tilt) / 2
  steady  = 1 when sqrt(v_y^2 + yaw_rate^2) = 0, Gaussian falling to 0.5 at 1
  effort  = 1 - 0.1 * mean_j (torque_j / 80 N m)^2                    (in [0.9, 1])
  limits  = 1 - 0.1 * share of joints within 5% of an end of their range (in [0.9, 1])
``info`` holds the forward speed v_x (``forward_velocity``) and each factor (``reward_move``, ...),
which evaluation logs as its mean over steps (metrics.csv ``eval_info/reward_move``, ...): where a
return falls short, they say which factor it lost.
Targets: walk 0.5 m/s; run 1.0 m/s (ANYmal C's rated top speed, the top of legged_gym's command
range). An episode *terminates* when the base falls below 0.3 m or tilts past 60 degrees, and
is *truncated* after 1000 environment steps (20 s; 500 decisions at the action repeat of 2).

Checkpoints may be taken during an episode (``resumes_mid_episode``): ``get_state`` holds the
simulation's integration state, the previous action and the step count besides the generator.
"""

from __future__ import annotations

import os
from pathlib import Path

import mujoco
import numpy as np
from dm_control.utils.rewards import tolerance

from hmp.envs.base import EnvSpec, Step, mujoco_state, set_mujoco_state
from hmp.extras import require

ROBOT = "anybotics_anymal_c"  # the MuJoCo Menagerie name
TARGET_SPEED = {"walk": 0.5, "run": 1.0}  # m/s along the base's x axis
STAND = np.array([0.0, 0.4, -0.8] * 2 + [0.0, -0.4, 0.8] * 2)  # LF, RF, LH, RH x (HAA, HFE, KFE)
ACTION_SCALE = 0.5  # rad of target offset per unit action
NOMINAL_HEIGHT = 0.506  # m, base height standing still at zero action
CONTROL_DT = 0.02  # s per environment step (50 Hz)
EPISODE_STEPS = 1000
MIN_HEIGHT, MIN_UPRIGHT = 0.3, 0.5  # fall: base below 0.3 m, or cos(tilt) below cos(60 deg)
JOINT_NOISE = 0.1  # rad, uniform noise on the initial joint angles
LIMIT_MARGIN = 0.05  # share of a joint's range counted as "at the limit"
OBS_DIM = 45


def task_names() -> list[str]:
    return list(TARGET_SPEED)


def scene_path() -> Path:
    """The Menagerie scene (floor, lights, robot): from ``$MENAGERIE_ROOT`` when set, else the
    package's download cache, fetched on first use."""
    menagerie = require("mujoco_menagerie", "anymal", "anymal:<task>")
    try:
        path = menagerie.get(ROBOT).xml("scene")
        problem = None if path.is_file() else f"{path} does not exist"
    except menagerie.MenagerieError as error:
        problem = str(error)
    if problem:
        source = os.environ.get("MENAGERIE_ROOT")
        source = f"MENAGERIE_ROOT={source!r}" if source else "the mujoco-menagerie download"
        raise FileNotFoundError(
            f"anymal environments need MuJoCo Menagerie's {ROBOT}; {source}: {problem} "
            "(the anymal extra's mujoco-menagerie downloads it on first use, which needs the "
            "network; offline, set MENAGERIE_ROOT to a local copy of MuJoCo Menagerie)"
        )
    return path


class AnymalEnv:
    exact_resume = True
    resumes_mid_episode = True

    def __init__(self, task: str, seed: int, episode_steps: int = EPISODE_STEPS):
        self._model = mujoco.MjModel.from_xml_path(str(scene_path()))
        self._data = mujoco.MjData(self._model)
        self._substeps = round(CONTROL_DT / self._model.opt.timestep)
        sphere = mujoco.mjtGeom.mjGEOM_SPHERE
        self._feet = [g for g in range(self._model.ngeom) if self._model.geom_type[g] == sphere]  # 4 feet
        self._target = TARGET_SPEED[task]
        self._torque_limit = self._model.actuator_forcerange[:, 1].copy()  # [12]
        low, high = self._model.jnt_range[1:13].T  # the 12 hinge joints (joint 0 is the free base)
        margin = LIMIT_MARGIN * (high - low)
        self._soft_low, self._soft_high = low + margin, high - margin
        self._rng = np.random.default_rng(seed)
        self._last_action = np.zeros(12)
        self._t = 0
        self.spec = EnvSpec(f"anymal:{task}", OBS_DIM, 12, episode_steps)

    def reset(self) -> np.ndarray:
        """Standing pose plus joint noise, lowered until the lowest foot touches the floor."""
        model, data = self._model, self._data
        mujoco.mj_resetData(model, data)
        data.qpos[7:] = STAND + self._rng.uniform(-JOINT_NOISE, JOINT_NOISE, 12)
        mujoco.mj_kinematics(model, data)
        foot_radius = model.geom_size[self._feet[0], 0]
        data.qpos[2] -= data.geom_xpos[self._feet, 2].min() - foot_radius
        data.ctrl[:] = STAND
        mujoco.mj_forward(model, data)
        self._last_action[:] = 0.0
        self._t = 0
        return self._observe()

    def _base_frame(self):
        """(linear velocity, angular velocity, gravity direction), all in the base frame, at the
        current state: the base's rotation from its quaternion in qpos (after ``mj_step`` the
        body's ``xmat`` still holds the pose at the start of the last substep)."""
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, self._data.qpos[3:7])
        rot = rot.reshape(3, 3)  # columns: the base's axes in the world frame
        return rot.T @ self._data.qvel[:3], self._data.qvel[3:6].copy(), -rot[2]

    def _observe(self) -> np.ndarray:
        lin, ang, gravity = self._base_frame()
        return np.concatenate(
            [lin * 2.0, ang * 0.25, gravity, self._data.qpos[7:] - STAND, self._data.qvel[6:] * 0.05, self._last_action]
        ).astype(np.float32)

    def step(self, action: np.ndarray) -> Step:
        action = np.clip(action, -1.0, 1.0)
        self._data.ctrl[:] = STAND + ACTION_SCALE * action
        mujoco.mj_step(self._model, self._data, nstep=self._substeps)
        self._last_action[:] = action
        self._t += 1

        lin, ang, gravity = self._base_frame()
        upright = -gravity[2]  # cos of the tilt
        move = tolerance(
            lin[0], bounds=(self._target, self._target), margin=self._target, sigmoid="gaussian", value_at_margin=0.1
        )
        steady = tolerance(
            np.hypot(lin[1], ang[2]), bounds=(0.0, 0.0), margin=1.0, sigmoid="gaussian", value_at_margin=0.5
        )
        effort = 1.0 - 0.1 * np.mean((self._data.actuator_force / self._torque_limit) ** 2)
        joints = self._data.qpos[7:]
        limits = 1.0 - 0.1 * np.mean((joints < self._soft_low) | (joints > self._soft_high))
        terms = {"move": move, "upright": (1.0 + upright) / 2.0, "steady": steady, "effort": effort, "limits": limits}
        reward = float(np.prod(list(terms.values())))
        terminated = bool(self._data.qpos[2] < MIN_HEIGHT or upright < MIN_UPRIGHT)
        truncated = not terminated and self._t >= self.spec.episode_steps
        info = {"forward_velocity": float(lin[0])} | {f"reward_{k}": float(v) for k, v in terms.items()}
        return Step(self._observe(), reward, terminated, truncated, info)

    def get_state(self) -> dict:
        """The joint-noise generator, and the episode under way: the simulation, the previous
        action (observed) and the step count (the time limit). Between episodes ``reset``
        rebuilds the latter from the generator."""
        return {
            "rng": self._rng.bit_generator.state,
            "physics": mujoco_state(self._model, self._data),
            "last_action": self._last_action.tolist(),
            "t": self._t,
        }

    def set_state(self, state: dict) -> None:
        self._rng.bit_generator.state = state["rng"]
        if "physics" in state:  # checkpoints before 2026-12-17 hold the generator alone (between episodes)
            set_mujoco_state(self._model, self._data, state["physics"])
            self._last_action[:] = state["last_action"]
            self._t = int(state["t"])

    def render(self, height: int, width: int) -> np.ndarray:
        """A camera that follows the base, offscreen."""
        if getattr(self, "_renderer", None) is None or (self._renderer.height, self._renderer.width) != (height, width):
            self._renderer = mujoco.Renderer(self._model, height, width)
            self._camera = mujoco.MjvCamera()
            self._camera.type, self._camera.trackbodyid = mujoco.mjtCamera.mjCAMERA_TRACKING, 1
            self._camera.distance, self._camera.elevation, self._camera.azimuth = 2.5, -20.0, 135.0
        self._renderer.update_scene(self._data, self._camera)
        return self._renderer.render()

    def close(self) -> None:
        pass
