"""Several seeds in one process: vectorised training matches separate runs, --seeds folders, resume.

The runs are tiny (TINY, action repeat 8: 125 agent steps per cartpole episode, 2000 env steps).
Episodes of every seed end together on the Control Suite, so checkpoints come at every episode end;
on ANYmal, whose episodes end at a fall, checkpoints capture the episodes under way.
"""

from __future__ import annotations

import csv
import json
import os
import signal

import jax
import numpy as np
import pytest

import hmp.loop
from conftest import TINY
from hmp import checkpoint, run_dir
from hmp.cli import main, parse_seeds
from hmp.config import RunConfig
from hmp.envs.anymal import AnymalEnv
from hmp.envs.base import ActionRepeat
from hmp.overrides import apply_overrides
from hmp.presets import preset

SETTINGS = TINY + [
    "eval_every=1000",
    "eval_episodes=1",
    "action_repeat=8",
    "learner.min_replay=50",
    "checkpoint_every=1000",
]
ARGS = ["--env", "dmc:cartpole-swingup", "--preset", "hmp-nc", "--steps", "2000", "--no-progress"]
for _item in SETTINGS:
    ARGS += ["--set", _item]


def config(seed: int) -> RunConfig:
    base = RunConfig(env="dmc:cartpole-swingup", preset="hmp-nc", seed=seed, steps=2000, agent=preset("hmp-nc"))
    return apply_overrides(base, SETTINGS)


def final_params(run) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree.leaves(run_dir.load_params(run))]


def rows(run) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "wall_time_s"} for row in csv.DictReader(open(run / "metrics.csv"))]


@pytest.fixture(scope="module")
def separate(tmp_path_factory):
    """Seeds 3 and 5, each trained alone."""
    folder = tmp_path_factory.mktemp("separate")
    for seed in (3, 5):
        hmp.loop.train_seed(config(seed), folder / f"seed_{seed}", progress=False)
    return folder


def test_vectorised_seeds_match_separate_runs(separate, tmp_path):
    hmp.loop.train_seeds([config(3), config(5)], [tmp_path / "seed_3", tmp_path / "seed_5"], progress=False)
    for seed in (3, 5):
        alone, together = separate / f"seed_{seed}", tmp_path / f"seed_{seed}"
        for a, b in zip(final_params(alone), final_params(together), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
        rows_alone, rows_together = rows(alone), rows(together)
        assert [r["env_steps"] for r in rows_alone] == [r["env_steps"] for r in rows_together] == ["0", "1000", "2000"]
        for ra, rb in zip(rows_alone, rows_together):
            assert ra.keys() == rb.keys() and ra["updates"] == rb["updates"]
            for key in ra:
                a, b = (float(row[key] or "nan") for row in (ra, rb))  # empty: no learner call yet
                np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4, err_msg=key)
    # The seeds really differ from each other (the comparison above is not between copies).
    assert not np.allclose(final_params(tmp_path / "seed_3")[0], final_params(tmp_path / "seed_5")[0])


def test_cli_seeds_writes_one_folder_per_seed_and_resumes_after_sigterm(separate, tmp_path, monkeypatch, capsys):
    group = tmp_path / "group"
    calls = {"n": 0}
    make_env = hmp.loop.make_env

    def make(name, seed=0, action_repeat=1):  # SIGTERM from inside the first seed's 100th env.step
        env = make_env(name, seed, action_repeat)
        if seed == 3:
            step = env.step

            def step_and_signal(action):
                calls["n"] += 1
                if calls["n"] == 100:
                    os.kill(os.getpid(), signal.SIGTERM)
                return step(action)

            env.step = step_and_signal
        return env

    monkeypatch.setattr(hmp.loop, "make_env", make)
    assert main(["train", "--seeds", "3,5", "--out", str(group)] + ARGS) == 128 + signal.SIGTERM
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith(f"hmp train --resume {group}")
    for seed in (3, 5):
        saved = checkpoint.load(group / f"seed_{seed}")
        assert saved.env_steps == 1000 and not saved.finished and saved.config.seed == seed
    monkeypatch.undo()

    assert main(["train", "--resume", str(group), "--no-progress"]) == 0
    for seed in (3, 5):
        run = group / f"seed_{seed}"
        assert json.loads((run / "config.json").read_text())["run"]["seed"] == seed
        assert checkpoint.load(run).finished
        assert [r["env_steps"] for r in rows(run)] == ["0", "1000", "2000"]
        for a, b in zip(final_params(separate / f"seed_{seed}"), final_params(run), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    assert main(["train", "--resume", str(group)]) == 0
    assert "already finished" in capsys.readouterr().out


def test_config_file_round_trip(tmp_path, capsys):
    assert main(["train", "--print-config"] + ARGS) == 0
    (tmp_path / "config.json").write_text(capsys.readouterr().out)
    assert main(["train", "--config", str(tmp_path / "config.json"), "--seed", "7", "--print-config"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["seed"] == 7 and data["preset"] == "hmp-nc" and data["action_repeat"] == 8
    assert data["agent"]["components"][1]["kind"] == "categorical"


@pytest.mark.parametrize(
    "spec, seeds", [("0-4", [0, 1, 2, 3, 4]), ("0,3,7", [0, 3, 7]), ("0-2,9", [0, 1, 2, 9]), ("5", [5])]
)
def test_parse_seeds(spec, seeds):
    assert parse_seeds(spec) == seeds


@pytest.mark.parametrize(
    "args, message",
    [
        (["--seeds", "0-"], "expected ranges and numbers"),
        (["--seeds", "1,1"], "distinct"),
        (["--seeds", "0-2", "--seed", "1"], "not both"),
        (["--config", "/nonexistent.json"], "--config /nonexistent.json"),
    ],
)
def test_bad_seed_and_config_flags(args, message, capsys):
    assert main(["train"] + args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err


def test_seeds_must_share_their_config():
    with pytest.raises(ValueError, match="share one config"):
        hmp.loop.check_group([config(0), apply_overrides(config(1), ["critic.learning_rate=1e-3"])])


ANYMAL_SETTINGS = TINY + [
    "eval_every=800",
    "eval_episodes=1",
    "checkpoint_every=400",
    "learner.min_replay=50",
    "learner.steps_per_update=8",
    "critic.retrace_steps=4",
]  # few, short updates
ANYMAL = ["--env", "anymal:walk", "--preset", "hmp-nc", "--steps", "800", "--no-progress"]
for _item in ANYMAL_SETTINGS:
    ANYMAL += ["--set", _item]


def short_anymal(signal_seed=None, signal_at=None):
    """hmp.loop's make_env with ANYmal episodes of 150 agent steps (evaluations stay short), and,
    for ``signal_seed``, a SIGTERM from inside its training env's ``signal_at``-th step."""
    calls = []

    def make(name, seed=0, action_repeat=1):
        env = ActionRepeat(AnymalEnv(name.split(":")[1], seed, episode_steps=150), action_repeat)
        if seed == signal_seed and not calls:  # the training env (made before the evaluation env)
            calls.append(0)
            step = env.step

            def step_and_signal(action):
                calls[0] += 1
                if calls[0] == signal_at:
                    os.kill(os.getpid(), signal.SIGTERM)
                return step(action)

            env.step = step_and_signal
        return env

    return make


def test_anymal_seeds_checkpoint_mid_episode_and_resume_exactly(tmp_path, monkeypatch, capsys):
    """Two ANYmal seeds (their episodes end at different steps, on a fall): a checkpoint is written
    at the step after a SIGTERM, with an episode under way, not at the next moment both seeds are
    between episodes; the resumed group is bit-identical to the uninterrupted one."""
    reference, group = tmp_path / "reference", tmp_path / "group"
    monkeypatch.setattr(hmp.loop, "make_env", short_anymal())
    assert main(["train", "--seeds", "3,5", "--out", str(reference)] + ANYMAL) == 0
    # The agent step to stop after: one where an episode is under way, between the checkpoint
    # due at env step 400 and the evaluation at 800 (replay index k holds agent step k + 1).
    ends = [checkpoint.load(reference / f"seed_{seed}").replay["end"] for seed in (3, 5)]
    assert ends[0].tobytes() != ends[1].tobytes()  # the seeds' episodes end at different steps
    signal_at = int(np.random.default_rng().choice([k for k in range(210, 390) if min(e[k - 1] for e in ends) == 0]))
    monkeypatch.setattr(hmp.loop, "make_env", short_anymal(3, signal_at))
    assert main(["train", "--seeds", "3,5", "--out", str(group)] + ANYMAL) == 128 + signal.SIGTERM
    assert (
        capsys.readouterr()
        .err.strip()
        .splitlines()[-1]
        .startswith(f"hmp: stopped by SIGTERM at env step {2 * signal_at},")
    )
    saved = [checkpoint.load(group / f"seed_{seed}") for seed in (3, 5)]
    assert [c.env_steps for c in saved] == [2 * signal_at] * 2  # the step it was asked for
    # The episode under way is saved with its observation; a seed whose episode ended there has none.
    assert [c.meta["obs"] is None for c in saved] == [bool(e[signal_at - 1]) for e in ends]

    monkeypatch.setattr(hmp.loop, "make_env", short_anymal())
    assert main(["train", "--resume", str(group), "--no-progress"]) == 0
    for seed in (3, 5):
        a, b = reference / f"seed_{seed}", group / f"seed_{seed}"
        assert (a / "params.msgpack").read_bytes() == (b / "params.msgpack").read_bytes()
        assert rows(a) == rows(b)
        ca, cb = checkpoint.load(a), checkpoint.load(b)
        assert ca.replay["reward"].tobytes() == cb.replay["reward"].tobytes()
        assert ca.meta["env"] == cb.meta["env"]
