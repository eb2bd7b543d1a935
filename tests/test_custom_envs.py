"""Your own environments: any Gymnasium id (a module:Id entry point too), a dm_env factory, and
hmp.envs.register; actions rescaled, dict observations flattened, scalar info logged at
evaluation; each kind of bad environment refused with one line and exit status 2; one without a
time limit evaluated up to eval_max_steps."""

from __future__ import annotations

import csv

import gymnasium
import numpy as np
import pytest

import hmp.envs
from conftest import TINY
from hmp.cli import main
from hmp.envs import make_env
from hmp.evaluate import run_episodes

SHORT = ["--steps", "1200", "--no-progress", "--set", "eval_every=600", "--set", "eval_episodes=1"]
for _item in TINY:
    SHORT += ["--set", _item]


def test_gym_module_entry_point_rescales_actions_and_flattens_dict_observations():
    env = make_env("gym:toy_envs:ToyReach-v0", seed=1)
    assert (env.spec.obs_dim, env.spec.action_dim, env.spec.episode_steps) == (4, 2, 50)
    obs = env.reset()
    assert obs.shape == (4,) and obs.dtype == np.float32
    inner = env._env.unwrapped
    np.testing.assert_allclose(obs, np.concatenate([inner.goal, inner.pos]), rtol=1e-6)  # Dict keys in order
    for action, executed in (
        ([-1, 1], [-2.0, 0.5]),
        ([1, -1], [2.0, -0.5]),
        ([0, 0], [0.0, 0.0]),
        ([5, -7], [2.0, -0.5]),
    ):  # beyond [-1, 1]: clipped first
        step = env.step(np.array(action, np.float32))
        np.testing.assert_allclose(inner.actions[-1], executed, rtol=1e-6)
    assert set(step.info) == {"distance"}  # numeric scalars only


def test_user_gym_env_trains_and_logs_info_columns(tmp_path, capsys):
    run = tmp_path / "toy"
    assert main(["train", "--env", "gym:toy_envs:ToyReach-v0", "--preset", "hmp-nc", "--out", str(run)] + SHORT) == 0
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert [int(r["env_steps"]) for r in rows] == [0, 600, 1200]
    assert all(float(r["eval_info/distance"]) > 0 for r in rows)
    assert main(["eval", str(run), "--episodes", "1"]) == 0
    assert "mean distance" in capsys.readouterr().out


def test_dm_env_factory_trains(tmp_path):
    env = make_env("dmenv:toy_envs:make_dm_env", seed=3)
    assert (env.spec.obs_dim, env.spec.action_dim) == (2, 1) and not env.exact_resume
    first = env.reset()
    np.testing.assert_array_equal(first, make_env("dmenv:toy_envs:make_dm_env", seed=3).reset())  # seed= passed on
    assert not np.array_equal(first, make_env("dmenv:toy_envs:make_dm_env", seed=4).reset())
    steps = [env.step(np.zeros(1)) for _ in range(40)]  # the time limit: a truncation
    assert steps[-1].truncated and not any(s.terminated or s.truncated for s in steps[:-1])
    env.reset()
    steps = [env.step(np.ones(1)) for _ in range(20)]  # pushed past |x| = 3: a termination (discount 0)
    ends = [i for i, s in enumerate(steps) if s.terminated]
    assert ends and not any(s.truncated for s in steps[: ends[0] + 1])
    run = tmp_path / "dm"
    assert main(["train", "--env", "dmenv:toy_envs:make_dm_env", "--preset", "mpo", "--out", str(run)] + SHORT) == 0
    assert (run / "params.msgpack").is_file()


def test_register_from_python(tmp_path):
    import toy_envs

    made = []

    def factory(seed):
        made.append(seed)
        return gymnasium.wrappers.TimeLimit(toy_envs.ToyReach(), 50)

    hmp.envs.register("my:reach", factory)
    hmp.envs.register("my:dm", lambda seed: toy_envs.ToyDmEnv(seed))
    try:
        assert {"my:reach", "my:dm"} <= set(hmp.envs.list_envs())
        assert make_env("my:reach", seed=7).spec.obs_dim == 4 and made == [7]
        assert make_env("my:dm", seed=0).spec.action_dim == 1
        assert main(["train", "--env", "my:reach", "--out", str(tmp_path / "r")] + SHORT) == 0
    finally:
        hmp.envs._REGISTERED.clear()
    with pytest.raises(ValueError, match="hmp's own"):
        hmp.envs.register("gym:Mine-v0", factory)


def test_an_environment_without_a_time_limit_trains_and_evaluates_up_to_eval_max_steps(tmp_path, capsys):
    import toy_envs

    run = tmp_path / "self-ending"  # ends its own episodes after 30 steps: 15 agent steps at action repeat 2
    args = [
        "train",
        "--env",
        "gym:toy_envs:ToyNoTimeLimit-v0",
        "--preset",
        "mpo",
        "--out",
        str(run),
        *SHORT,
        "--set",
        "learner.min_replay=1000",
        "--set",
        "eval_max_steps=40",
    ]
    assert main(args) == 0
    note = "has no time limit; evaluation episodes end after eval_max_steps=40 agent steps"
    assert note in capsys.readouterr().out
    assert [float(r["eval_length"]) for r in csv.DictReader(open(run / "metrics.csv"))] == [15.0] * 3
    assert main(["eval", str(run), "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert note in out and "episode lengths 15 (agent steps)" in out, out
    hmp.envs.register("my:endless", lambda seed: toy_envs.ToyReach())  # never ends its episodes
    try:
        env = make_env("my:endless")
        assert env.spec.episode_steps is None
        zero = lambda params, obs, key, t: (np.zeros(2), 0)  # noqa: E731
        assert run_episodes(env, zero, None, 2, 1, max_steps=40).lengths == [40, 40]
    finally:
        hmp.envs._REGISTERED.clear()


@pytest.mark.parametrize(
    "env, message",
    [
        ("gym:toy_envs:ToyDiscrete-v0", "needs a Box action space, got Discrete"),
        ("gym:CartPole-v1", "needs a Box action space, got Discrete"),
        ("gym:toy_envs:ToyImage-v0", "image observations"),
        ("gym:toy_envs:ToyUnbounded-v0", "unbounded"),
        ("gym:toy_envs:ToyBroken-v0", "making the environment failed: RuntimeError: the simulator licence is missing"),
        ("gym:no_such_module:Env-v0", "cannot import its module"),
        ("gym:Pendulumm-v1", "did you mean gym:Pendulum-v1"),
        ("dmenv:toy_envs:make_broken_dm_env", "the factory failed: OSError: no such robot"),
        ("dmenv:toy_envs:make_not_an_env", "expected a dm_env.Environment, got str"),
        ("dmenv:toy_envs:nothing_here", "has no callable nothing_here"),
        ("dmenv:toy_envs", "expected dmenv:<module>:<factory>"),
    ],
)
def test_bad_environments_get_one_line_and_exit_2(env, message, tmp_path, capsys):
    run = tmp_path / "bad"
    assert main(["train", "--env", env, "--out", str(run)] + SHORT) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not run.exists()


def test_registered_factory_that_raises(tmp_path, capsys):
    def broken(seed):
        raise KeyError("calibration")

    hmp.envs.register("my:broken", broken)
    try:
        assert main(["train", "--env", "my:broken", "--out", str(tmp_path / "b")] + SHORT) == 2
    finally:
        hmp.envs._REGISTERED.clear()
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "registered factory failed: KeyError" in err


def test_resume_of_an_environment_without_capturable_state_says_it_is_not_exact(tmp_path, capsys):
    """A dm_env's random state cannot be captured: after a SIGTERM the run resumes from its
    checkpoint and says that it is not bit-for-bit."""
    import os
    import signal

    import toy_envs

    fired = []

    class StopsOnce(toy_envs.ToyDmEnv):
        def step(self, action):
            self.calls = getattr(self, "calls", 0) + 1
            if self.calls == 400 and not fired:  # only the training env steps this often (evaluations: 240)
                fired.append(True)
                os.kill(os.getpid(), signal.SIGTERM)
            return super().step(action)

    hmp.envs.register("my:dm-stop", StopsOnce)
    run = tmp_path / "stop"
    try:
        assert main(["train", "--env", "my:dm-stop", "--preset", "mpo", "--out", str(run)] + SHORT) == 143
        capsys.readouterr()
        assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    finally:
        hmp.envs._REGISTERED.clear()
    assert "not bit-for-bit" in capsys.readouterr().err
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert [int(r["env_steps"]) for r in rows] == [0, 600, 1200]
