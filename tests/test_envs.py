"""Environment families: shapes, action range, episode-end semantics, seeding, registry."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from hmp.cli import main
from hmp.envs import FAMILIES, list_envs, make_env
from hmp.envs.anymal import NOMINAL_HEIGHT, STAND, AnymalEnv
from hmp.envs.base import Step
from hmp.envs.gym import GymEnv

# MENAGERIE_ROOT: tests/conftest.py points it at the offline Menagerie copy CI provides.

EXAMPLES = {  # name -> (obs_dim, action_dim, episode_steps)
    "dmc:cartpole-swingup": (5, 1, 1000),
    "gym:Hopper-v5": (11, 3, 1000),
    "metaworld:reach-v3": (39, 4, 500),
    "anymal:walk": (45, 12, 1000),
}


def run_until_end(env, action, max_steps):
    for t in range(1, max_steps + 1):
        step = env.step(action)
        if step.terminated or step.truncated:
            return t, step
    return max_steps, step


@pytest.mark.parametrize("name", list(EXAMPLES))
def test_shapes_dtypes_and_action_range(name):
    env = make_env(name, seed=0)
    obs_dim, action_dim, episode_steps = EXAMPLES[name]
    assert (env.spec.name, env.spec.obs_dim, env.spec.action_dim, env.spec.episode_steps) == (
        name,
        obs_dim,
        action_dim,
        episode_steps,
    )
    obs = env.reset()
    assert obs.shape == (obs_dim,) and obs.dtype == np.float32
    rng = np.random.default_rng(0)
    for action in [-np.ones(action_dim), np.ones(action_dim), *rng.uniform(-1, 1, (5, action_dim))]:
        step = env.step(action)
        assert step.obs.shape == (obs_dim,) and step.obs.dtype == np.float32
        assert np.isfinite(step.obs).all() and np.isfinite(step.reward)
        assert isinstance(step.terminated, bool) and isinstance(step.truncated, bool)
    env.close()


@pytest.mark.parametrize("name", list(EXAMPLES))
def test_same_seed_same_first_obs(name):
    np.testing.assert_array_equal(make_env(name, seed=3).reset(), make_env(name, seed=3).reset())


def test_dmc_time_limit_truncates():
    env = make_env("dmc:cartpole-swingup", seed=0)
    env.reset()
    t, step = run_until_end(env, np.zeros(1), 1001)
    assert (t, step.terminated, step.truncated) == (1000, False, True)


def test_gym_actions_rescaled_to_bounds():
    env = GymEnv("InvertedPendulum-v5", seed=0)  # Box(-3, 3)
    env.reset()
    env.step(np.ones(1))
    assert env._env.unwrapped.data.ctrl[0] == pytest.approx(3.0)
    env.step(np.zeros(1))
    assert env._env.unwrapped.data.ctrl[0] == pytest.approx(0.0)


def test_gym_hopper_falls_terminated_and_time_limit_truncates():
    env = make_env("gym:Hopper-v5", seed=0)
    env.reset()
    t, step = run_until_end(env, np.ones(3), 200)  # full torque everywhere: it topples
    assert step.terminated and not step.truncated and t < 200
    short = GymEnv("Hopper-v5", seed=0, max_episode_steps=5)
    short.reset()
    t, step = run_until_end(short, np.zeros(3), 10)
    assert (t, step.terminated, step.truncated) == (5, False, True)
    assert "x_velocity" in step.info


def test_gym_seeds_differ():
    assert not np.array_equal(make_env("gym:Hopper-v5", seed=0).reset(), make_env("gym:Hopper-v5", seed=1).reset())


def test_metaworld_success_and_500_step_truncation():
    env = make_env("metaworld:reach-v3", seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    for t in range(1, 501):
        step = env.step(rng.uniform(-1, 1, 4))
        assert step.info["success"] in (0.0, 1.0)
        assert not step.terminated and step.truncated == (t == 500)


def test_anymal_stands_at_zero_action():
    env = make_env("anymal:walk", seed=0)
    env.reset()
    heights = []
    for _ in range(100):  # 2 s at 50 Hz
        step = env.step(np.zeros(12))
        assert not step.terminated and 0.0 <= step.reward <= 1.0
        heights.append(env._data.qpos[2])
    assert np.all(np.abs(np.array(heights) - NOMINAL_HEIGHT) < 0.1)  # dropping in, settling
    assert np.all(np.abs(np.array(heights[25:]) - NOMINAL_HEIGHT) < 0.02)  # after 0.5 s
    assert abs(step.info["forward_velocity"]) < 0.05
    assert step.obs[8] == pytest.approx(-1.0, abs=0.01)  # gravity straight down the base's z


def quaternion_rotation(q) -> np.ndarray:
    """The rotation matrix of a unit quaternion (w, x, y, z), by hand."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_anymal_observes_the_base_as_it_is_after_the_step():
    """Velocity and gravity in the base frame from the state the step ended in: the rotation of
    the base's quaternion (by hand, numpy), not the pose one substep earlier."""
    env = AnymalEnv("walk", seed=0)
    env.reset()
    rng = np.random.default_rng()
    for _ in range(20):
        obs = env.step(rng.uniform(-1, 1, 12)).obs
        rot = quaternion_rotation(env._data.qpos[3:7])
        np.testing.assert_allclose(obs[6:9], -rot[2], atol=1e-6)
        np.testing.assert_allclose(obs[0:3], 2.0 * rot.T @ env._data.qvel[:3], atol=1e-5)


@pytest.mark.parametrize("task, target", [("walk", 0.5), ("run", 1.0)])
def test_anymal_reward_is_the_product_of_the_factors_it_reports(task, target):
    """Each factor in info, by hand from the state after the step (the module docstring's
    formulas: a Gaussian tolerance of value 0.1 at its margin is 0.1 ** (distance / margin) ** 2),
    and the reward their product."""
    env = AnymalEnv(task, seed=0)
    env.reset()
    model, data, rng = env._model, env._data, np.random.default_rng()
    low, high = model.jnt_range[1:].T  # the 12 leg joints (joint 0 is the free base)
    soft_low, soft_high = low + 0.05 * (high - low), high - 0.05 * (high - low)
    for _ in range(30):
        step = env.step(rng.uniform(-1, 1, 12))
        rot = quaternion_rotation(data.qpos[3:7])
        v = rot.T @ data.qvel[:3]
        joints = data.qpos[7:]
        expected = {
            "reward_move": 0.1 ** ((v[0] - target) / target) ** 2,
            "reward_upright": (1 + rot[2, 2]) / 2,
            "reward_steady": 0.5 ** (v[1] ** 2 + data.qvel[5] ** 2),
            "reward_effort": 1 - 0.1 * np.mean((data.actuator_force / 80.0) ** 2),
            "reward_limits": 1 - 0.1 * np.mean((joints < soft_low) | (joints > soft_high)),
        }
        for name, value in expected.items():
            assert step.info[name] == pytest.approx(value, rel=1e-6, abs=1e-9), name
        assert step.reward == pytest.approx(np.prod(list(expected.values())), rel=1e-6)
        assert step.info["forward_velocity"] == pytest.approx(v[0])
        if step.terminated:
            env.reset()


def test_anymal_pose_is_left_right_symmetric():
    env = AnymalEnv("walk", seed=0)
    data = env._data
    data.qpos[7:] = STAND
    mujoco.mj_kinematics(env._model, data)
    rot = data.xmat[1].reshape(3, 3)
    feet = (data.geom_xpos[env._feet] - data.qpos[:3]) @ rot  # LF, RF, LH, RH in the base frame
    np.testing.assert_allclose(feet[0], feet[1] * [1, -1, 1], atol=1e-3)  # left mirrors right
    np.testing.assert_allclose(feet[0], feet[2] * [-1, 1, 1], atol=1e-3)  # front mirrors hind
    assert feet[0, 0] > 0 and feet[0, 1] > 0  # LF is front-left: +x forward, +y left


def test_anymal_falls_terminated_and_time_limit_truncates():
    env = make_env("anymal:run", seed=0)
    env.reset()
    t, step = run_until_end(env, np.ones(12), 200)  # every joint to its +0.5 rad offset: collapses
    assert step.terminated and not step.truncated and t < 200
    short = AnymalEnv("walk", seed=0, episode_steps=20)
    short.reset()
    t, step = run_until_end(short, np.zeros(12), 30)
    assert (t, step.terminated, step.truncated) == (20, False, True)


def test_anymal_seeds_differ_and_reward_in_unit_interval():
    assert not np.array_equal(make_env("anymal:walk", seed=0).reset(), make_env("anymal:walk", seed=1).reset())
    env = make_env("anymal:walk", seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(50):
        step = env.step(rng.uniform(-1, 1, 12))
        assert 0.0 <= step.reward <= 1.0
        if step.terminated:
            env.reset()


def test_anymal_model_comes_through_mujoco_menagerie(monkeypatch, tmp_path, capsys):
    from hmp.envs.anymal import scene_path

    root = Path(os.environ["MENAGERIE_ROOT"]).resolve()
    assert scene_path().resolve() == root / "anybotics_anymal_c" / "scene.xml"
    monkeypatch.setenv("MENAGERIE_ROOT", "/nonexistent")
    with pytest.raises(FileNotFoundError, match="MENAGERIE_ROOT='/nonexistent'"):
        make_env("anymal:walk")
    assert main(["train", "--env", "anymal:walk", "--out", str(tmp_path / "run")]) == 2  # one line, no folder
    err = capsys.readouterr().err.strip()
    assert "MENAGERIE_ROOT='/nonexistent'" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "run").exists()
    # Without MENAGERIE_ROOT the package downloads; an unreachable source must fail clearly.
    monkeypatch.delenv("MENAGERIE_ROOT")
    monkeypatch.setenv("MENAGERIE_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("MENAGERIE_BASE_URL", (tmp_path / "no-such-mirror").as_uri())
    with pytest.raises(FileNotFoundError, match="mujoco-menagerie download.*MENAGERIE_ROOT"):
        make_env("anymal:walk")


def test_registry_lists_every_family():
    assert FAMILIES == ("dmc", "gym", "metaworld", "anymal")
    names = list_envs()
    for family in FAMILIES:
        assert list_envs(family) and set(list_envs(family)) <= set(names)
    for name in EXAMPLES:
        assert name in names
    assert {"gym:HalfCheetah-v5", "gym:Walker2d-v5", "gym:Ant-v5", "gym:Humanoid-v5"} <= set(names)
    assert all(n.endswith("-v3") for n in list_envs("metaworld"))
    assert list_envs("anymal") == ["anymal:walk", "anymal:run"]


@pytest.mark.parametrize(
    "typo, suggestion",
    [
        ("dmc:cartpole-swingupp", "dmc:cartpole-swingup"),
        ("gym:Hoper-v5", "gym:Hopper-v5"),
        ("metaworld:reach-v2", "metaworld:reach-v3"),
        ("anymal:wlak", "anymal:walk"),
        ("anymall:walk", "anymal:walk"),
    ],
)
def test_unknown_names_suggest_close_matches(typo, suggestion):
    with pytest.raises(ValueError, match=suggestion):
        make_env(typo)


def test_families_import_lazily():
    code = (
        "import sys; from hmp.envs import make_env; make_env('dmc:cartpole-swingup').reset(); "
        "print(sorted({'gymnasium', 'metaworld'} & set(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_evaluation_reports_anymal_forward_velocity():
    """run_episodes' info means: the forward velocity is the mean over steps of what the env
    reports (here at the standing pose, which barely moves)."""
    from hmp.evaluate import run_episodes

    zero = lambda params, obs, key, t: (np.zeros(12, np.float32), 0)  # noqa: E731
    result = run_episodes(make_env("anymal:walk", seed=4), zero, None, 1, 1)
    env, velocities, done = make_env("anymal:walk", seed=4), [], False
    env.reset()
    while not done:
        step = env.step(np.zeros(12, np.float32))
        velocities.append(step.info["forward_velocity"])
        done = step.terminated or step.truncated
    assert result.info["forward_velocity"] == pytest.approx(np.mean(velocities))
    assert abs(result.info["forward_velocity"]) < 0.05 and result.success is None
    assert result.lengths == [len(velocities)] == [1000]  # standing still, it does not fall


class Scripted:
    """A fake env for run_episodes: ``script(episode, t) -> (reward, terminated, truncated, info)``
    for the t-th step (from 1) of the episode-th episode (from 1)."""

    def __init__(self, script):
        self.script, self.episode, self.t = script, 0, 0

    def reset(self):
        self.episode, self.t = self.episode + 1, 0
        return np.zeros(2, np.float32)

    def step(self, action):
        self.t += 1
        return Step(np.zeros(2, np.float32), *self.script(self.episode, self.t))


def test_evaluation_success_counts_a_flag_set_at_any_step():
    """Meta-World's rule: an episode succeeds if info["success"] was 1 at any step, also when the
    flag is 0 again at the end; the rate is over episodes."""
    from hmp.evaluate import run_episodes

    # Episode 1 succeeds at its 3rd step only, episode 2 never.
    flags = Scripted(lambda episode, t: (1.0, False, t == 5, {"success": float(episode == 1 and t == 3)}))
    result = run_episodes(flags, lambda params, obs, key, t: (np.zeros(1), 0), None, 2, 1)
    assert result.success == 0.5 and result.returns == [5.0, 5.0] and result.info == {}


def test_evaluation_counts_each_episodes_agent_steps():
    """Episode lengths in agent steps, whether an episode terminates or is truncated: here the
    first terminates at step 3 and the second is truncated at 7, with the policy's step counter
    running on across them."""
    from hmp.evaluate import run_episodes

    falls = Scripted(lambda episode, t: (0.5, episode == 1 and t == 3, t == 7, {}))
    seen = []
    policy = lambda params, obs, key, t: (seen.append(t), (np.zeros(1), 0))[1]  # noqa: E731
    result = run_episodes(falls, policy, None, 2, 1)
    assert result.lengths == [3, 7] and result.mean_length == 5.0 and result.returns == [1.5, 3.5]
    assert seen == list(range(10))
