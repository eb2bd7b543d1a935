"""hmp.train, the Python entry point: a registered id, a Gymnasium env instance and a factory
train; overrides by --set path or nested keyword; bad input is one ValueError before anything is
written; the one-writer lock and resume are the command line's, which goes through it."""

from __future__ import annotations

import json

import gymnasium
import numpy as np
import pytest

import hmp
import hmp.envs
import toy_envs
from conftest import TINY
from hmp import run_dir, training
from hmp.cli import main

FAST = {"eval_every": 600, "eval_episodes": 1}


@pytest.fixture(autouse=True)
def _forget_registered_envs():
    yield
    hmp.envs._REGISTERED.clear()


def test_a_registered_id_trains_and_returns_its_folder_rows_and_policy(tmp_path, capsys):
    out = tmp_path / "run"
    run = hmp.train(
        "dmc:cartpole-swingup",
        preset="mpo",
        steps=1200,
        out=out,
        seed=3,
        sets=TINY,
        progress=False,
        critic={"learning_rate": 1e-3},
        **FAST,
    )
    assert run.folder == out and run.config.seed == 3 and run.config.agent.critic.learning_rate == 1e-3
    assert [row["env_steps"] for row in run.rows] == [0, 600, 1200] and run_dir.finished(out)
    action = run.policy(hmp.envs.make_env("dmc:cartpole-swingup").reset())
    assert action.shape == (1,) and np.all(np.abs(action) <= 1)
    again = hmp.train(resume=out, progress=False)  # finished: nothing to do, the same rows back
    assert "already finished (1200 of 1200 env steps)" in capsys.readouterr().out
    assert json.dumps(again.rows) == json.dumps(run.rows) and again.config == run.config  # NaN as NaN


def test_an_env_instance_trains_on_copies_of_it(tmp_path):
    env = gymnasium.wrappers.TimeLimit(toy_envs.ToyReach(), max_episode_steps=50)
    run = hmp.train(env, preset="hmp-nc", steps=1200, out=tmp_path / "run", sets=TINY, progress=False, **FAST)
    assert run.config.env == "python:ToyReach" and run.rows[-1]["env_steps"] == 1200
    assert env.unwrapped.actions == []  # the instance itself never stepped
    assert run.policy(np.zeros(4)).shape == (2,)


def test_a_factory_trains_seeds_together(tmp_path):
    made = []

    def make_reach(seed):
        made.append(seed)
        return gymnasium.wrappers.TimeLimit(toy_envs.ToyReach(), max_episode_steps=50)

    runs = hmp.train(
        make_reach, preset="mpo", steps=1200, out=tmp_path / "two", seeds=[3, 5], sets=TINY, progress=False, **FAST
    )
    assert [run.folder for run in runs] == [tmp_path / "two" / "seed_3", tmp_path / "two" / "seed_5"]
    assert [run.config.seed for run in runs] == [3, 5] and {run.config.env for run in runs} == {"python:make_reach"}
    assert all(run.rows[-1]["env_steps"] == 1200 for run in runs) and {3, 5} <= set(made)


def test_a_factory_without_arguments_is_called_without_the_seed():
    def reach():
        return gymnasium.wrappers.TimeLimit(toy_envs.ToyReach(), max_episode_steps=50)

    assert training.resolve(reach).env == "python:reach"
    assert hmp.envs.make_env("python:reach", seed=4).spec.obs_dim == 4


def test_overrides_by_path_nested_keyword_text_and_profile():
    config = training.resolve(
        "dmc:cartpole-swingup",
        preset="hmp-nc",
        steps=5000,
        sets=["learner.batch_size=16"],
        critic={"learning_rate": 1e-4, "layers": (64, 64)},
        selector={"conditional": False},
        **{"components.0.sigma_ini": 0.5, "eval_every": 1000},
    )
    agent = config.agent
    assert (config.steps, config.eval_every, config.preset) == (5000, 1000, "hmp-nc")
    assert agent.critic.learning_rate == 1e-4 and agent.critic.layers == (64, 64) and not agent.selector.conditional
    assert agent.components[0].sigma_ini == 0.5 and agent.learner.batch_size == 16
    paper = training.resolve(profile="paper", **{"learner.batch_size": 64})  # later items win
    assert paper.agent.critic.layers == (512, 512, 256) and paper.agent.learner.batch_size == 64
    assert (
        training.resolve(mixture=["gaussian:sigma_ini=0.3", hmp.config.HeadConfig("categorical", n_bins=2)])
        .agent.components[1]
        .kind
        == "categorical"
    )


@pytest.mark.parametrize(
    "arguments, message",
    [
        ({"critic.learnin_rate": 1e-4}, "unknown config key critic.learnin_rate"),
        ({"critic": {"learning_rate": "fast"}}, "RunConfig.agent.critic.learning_rate: expected a number, got 'fast'"),
        ({"learning_rate": 1e-4}, "unknown config key learning_rate"),
        ({"critic.learning_rate": -1.0}, "agent.critic.learning_rate must be a finite number > 0, got -1.0"),
        ({"steps": "1000"}, "RunConfig.steps: expected an integer, got '1000'"),
        ({"profile": "gpu"}, "unknown profile 'gpu'"),
        ({"seed": 1, "seeds": [2, 3]}, "give seed or seeds, not both"),
        ({"seeds": [1, 1]}, "seeds: expected distinct integers"),
        ({"seeds": range(100)}, "seeds: 100 seeds, at most 32 train in one process"),
        ({"env": "dmc:cartpole-swingupp"}, "unknown environment 'dmc:cartpole-swingupp'"),
        ({"resume": "somewhere", "steps": 10}, "resume continues a run with its saved config; drop steps"),
    ],
)
def test_bad_input_is_one_value_error_before_anything_is_written(arguments, message, tmp_path):
    with pytest.raises(ValueError) as raised:
        hmp.train(out=tmp_path / "run", progress=False, **arguments)
    assert message in str(raised.value) and "\n" not in str(raised.value), raised.value
    assert not (tmp_path / "run").exists()


def test_an_environment_that_cannot_be_copied_asks_for_a_factory():
    env = gymnasium.wrappers.TimeLimit(toy_envs.ToyReach(), max_episode_steps=50)
    env.unwrapped.log = open(__file__)  # a file cannot be deep-copied
    try:
        with pytest.raises(ValueError, match="cannot copy the environment ToyReach .*pass a factory instead"):
            training.resolve(env)
    finally:
        env.unwrapped.log.close()


def test_one_writer_per_folder_and_no_second_run_in_it(tmp_path):
    out = tmp_path / "run"
    with run_dir.locked([out]), pytest.raises(ValueError, match=r"is in use by process \d+ \(one writer"):
        hmp.train(steps=1200, out=out, sets=TINY, progress=False)
    (out / run_dir.CONFIG).write_text("{}")  # a run's file: the folder holds a run
    with pytest.raises(ValueError, match="already holds a run; start it again with --overwrite"):
        hmp.train(steps=1200, out=out, sets=TINY, progress=False)


def test_the_command_line_trains_through_hmp_train(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(training, "train", lambda **arguments: calls.append(arguments) or [])
    assert (
        main(
            [
                "train",
                "--env",
                "dmc:cheetah-run",
                "--seeds",
                "0-2",
                "--steps",
                "5000",
                "--set",
                "eval_every=500",
                "--out",
                str(tmp_path / "x"),
                "--no-progress",
            ]
        )
        == 0
    )
    assert calls == [
        {
            "env": "dmc:cheetah-run",
            "preset": None,
            "mixture": None,
            "config": None,
            "seed": None,
            "seeds": [0, 1, 2],
            "steps": 5000,
            "out": str(tmp_path / "x"),
            "log": None,
            "sets": ["eval_every=500"],
            "overwrite": False,
            "progress": False,
        }
    ]
    assert main(["train", "--resume", str(tmp_path / "x")]) == 0
    assert calls[-1] == {"resume": str(tmp_path / "x"), "progress": True}
