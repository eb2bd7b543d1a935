"""A fault in a user's own environment (its step or reset raises, an observation changes shape,
a reward is an array, the old Gym API) is one line naming the environment, the call, the step
and the exception, with what is kept and how to resume: exit status 1. Only hmp's own checks of
the input exit with 2; a ValueError from inside a library is a bug and keeps its traceback."""

from __future__ import annotations

import numpy as np
import pytest

import hmp.presets
from conftest import TINY, one_error_line
from hmp import checkpoint
from hmp.cli import main

# No learner (min_replay above the run's agent steps); a checkpoint at every episode end (50 env
# steps: ToyReach's time limit at action repeat 2, 25 agent steps); evaluations at 0 and the end.
SETTINGS = TINY + ["learner.min_replay=1000", "eval_every=1000", "eval_episodes=1", "checkpoint_every=50"]


def train_args(env: str, out) -> list[str]:
    args = [
        "train",
        "--env",
        f"gym:toy_envs:{env}-v0",
        "--preset",
        "mpo",
        "--steps",
        "400",
        "--no-progress",
        "--out",
        str(out),
    ]
    for item in SETTINGS:
        args += ["--set", item]
    return args


def test_an_environment_that_raises_names_the_step_and_the_checkpoint_kept(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(train_args("ToyRaises", run)) == 1
    err = one_error_line(capsys)
    assert err.startswith("hmp: error: environment gym:toy_envs:ToyRaises-v0: step() raised KeyError: 'joint_7' "), err
    # The 158th step is in the agent step after env step 156 (two env steps each).
    assert (
        f"(at step 8 of its episode) at env step 156; the checkpoint at env step 150 is kept; once it is fixed, "
        f"continue with: hmp train --resume {run}"
    ) in err, err
    assert checkpoint.load(run).env_steps == 150


@pytest.mark.parametrize(
    "env, message",
    [
        ("ToyShapeChange", "step() returned an observation of shape (5,), expected (4,) (at step 20 of its episode)"),
        ("ToyArrayReward", "step() returned a reward of shape (1,); expected a number (at step 1 of its episode)"),
        (
            "ToyOldApi",
            "step() returned 4 values; Gymnasium's API (which hmp needs) returns (obs, reward, terminated, "
            "truncated, info), the old Gym API 4 values",
        ),
    ],
)
def test_what_an_environment_returns_wrongly_is_one_line(env, message, tmp_path, capsys):
    assert main(train_args(env, tmp_path / "run")) == 1
    err = one_error_line(capsys)
    assert f"environment gym:toy_envs:{env}-v0: {message}" in err and "no checkpoint was written yet" in err, err


def test_only_hmps_own_checks_are_bad_input(monkeypatch, capsys):
    assert main(["train", "--seeds", "0-99", "--print-config"]) == 2  # a check whose raise spans several lines
    assert "at most 32 train in one process" in one_error_line(capsys)
    monkeypatch.setattr(hmp.presets, "preset", lambda name: np.zeros(-1))  # a library's ValueError: a bug
    with pytest.raises(ValueError, match="negative dimensions"):
        main(["train", "--print-config"])


def test_eval_seed_out_of_range_names_the_flag(tiny_run, capsys):
    assert main(["eval", str(tiny_run), "--seed", "-1"]) == 2
    assert one_error_line(capsys) == "hmp: error: --seed must be in [0, 4294967295], got -1"
