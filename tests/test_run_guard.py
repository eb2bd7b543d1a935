"""What a new user runs into with run folders: runs and --seeds groups never mixed in one folder,
a deleted seed folder noticed, `hmp export` never overwriting what it should not, short runs
saying what they did, signals in the last episode and the advice printed after a stop.

Training runs are short and never reach the learner (min_replay above their agent steps) unless
a test says so: mpo, action repeat 8, 125 agent steps per episode.
"""

from __future__ import annotations

import os
import shutil
import signal

import pytest

import hmp.loop
from conftest import CHECKPOINTED, one_error_line
from hmp import checkpoint, run_dir
from hmp.analysis.runs import find_runs
from hmp.cli import main


def train_args(out, steps=1000, seeds: str | None = None, settings=CHECKPOINTED) -> list[str]:
    args = ["train", "--preset", "mpo", "--steps", str(steps), "--no-progress", "--out", str(out)]
    args += ["--seeds", seeds] if seeds is not None else []
    for item in settings:
        args += ["--set", item]
    return args


def stopped_at_start(monkeypatch, signals=1):
    """Make the next training send itself ``signals`` SIGTERMs right after writing its first config.json."""
    write_config, calls = run_dir.write_config, []

    def then_signal(*args):
        write_config(*args)
        calls.append(args)
        for _ in range(signals if len(calls) == 1 else 0):
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(run_dir, "write_config", then_signal)


# ----- one folder, one run or one group ---------------------------------------------------------------


def test_a_single_run_into_a_seeds_folder_is_refused(tmp_path, capsys):
    group = tmp_path / "r5"
    assert main(train_args(group, seeds="0-1")) == 0
    capsys.readouterr()
    assert main(train_args(group)) == 2
    err = one_error_line(capsys)
    assert f"{group} holds a --seeds group (seed_0, seed_1)" in err and "--overwrite" in err, err
    assert not (group / run_dir.CONFIG).exists()
    assert len(find_runs(group)) == 2


def test_a_seeds_group_into_a_run_folder_is_refused(tmp_path, capsys):
    run = tmp_path / "s"
    assert main(train_args(run)) == 0
    capsys.readouterr()
    assert main(train_args(run, seeds="0-1")) == 2
    assert f"{run} already holds a run" in one_error_line(capsys)
    assert not (run / "seed_0").exists() and [r.path for r in find_runs(run)] == [run]


def test_overwrite_leaves_no_stale_seeds(tmp_path):
    group = tmp_path / "ow"
    assert main(train_args(group, seeds="0-1")) == 0
    assert main(train_args(group, seeds="5") + ["--overwrite"]) == 0
    assert [r.seed for r in find_runs(group)] == [5]
    assert not (group / "seed_0").exists() and not (group / "seed_1").exists()


def test_a_run_into_a_trial_being_trained_is_refused(tmp_path, capsys):
    trial = tmp_path / "sweep" / "dmc-cartpole-swingup" / "mpo"
    with run_dir.locked([trial / "seed_0"]):  # a sweep trial's training process, just started
        assert main(train_args(trial)) == 2
    assert f"{trial / 'seed_0'} is in use by process {os.getpid()}" in one_error_line(capsys)
    assert not (trial / run_dir.CONFIG).exists()


# ----- resuming a group ----------------------------------------------------------------------------------


def test_a_deleted_seed_folder_is_noticed_on_resume(tmp_path, monkeypatch, capsys):
    group = tmp_path / "g"
    stopped_at_start(monkeypatch)
    assert main(train_args(group, seeds="0-1")) == 128 + signal.SIGTERM
    monkeypatch.undo()
    shutil.rmtree(group / "seed_1")
    capsys.readouterr()
    assert main(["train", "--resume", str(group)]) == 2
    err = one_error_line(capsys)
    assert f"{group} was checkpointed as a group of seed_0, seed_1, but seed_1 is missing" in err, err
    assert not checkpoint.load(group / "seed_0").finished


def test_resuming_a_group_after_one_seed_names_the_seed_still_to_run(tmp_path, monkeypatch, capsys):
    group = tmp_path / "g"
    stopped_at_start(monkeypatch)
    assert main(train_args(group, seeds="0-1")) == 128 + signal.SIGTERM
    monkeypatch.undo()
    assert main(["train", "--resume", str(group / "seed_0")]) == 0
    capsys.readouterr()
    assert main(["train", "--resume", str(group)]) == 2
    err = one_error_line(capsys)
    assert f"hmp train --resume {group / 'seed_1'}" in err and f"{group / 'seed_0'}`" not in err, err
    assert main(["train", "--resume", str(group / "seed_1")]) == 0


def test_a_run_stopped_before_its_first_checkpoint_is_not_offered_a_resume(tmp_path, monkeypatch, capsys):
    run = tmp_path / "x"
    stopped_at_start(monkeypatch, signals=2)  # the second stops at once: no checkpoint
    assert main(train_args(run)) == 128 + signal.SIGTERM
    monkeypatch.undo()
    assert "no checkpoint was written yet; start again with --overwrite" in capsys.readouterr().err
    assert main(train_args(run)) == 2
    err = one_error_line(capsys)
    assert "--overwrite" in err and "--resume" not in err, err
    assert main(train_args(run) + ["--overwrite"]) == 0


# ----- the end of a run ----------------------------------------------------------------------------------


def test_the_final_policy_is_evaluated_when_steps_is_not_a_multiple_of_eval_every(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(train_args(run, steps=1200)) == 0
    assert [row["env_steps"] for row in checkpoint.load(run).meta["loop"]["rows"]] == [0, 1000, 1200]
    assert "final eval return" in (out := capsys.readouterr().out) and "at 1200 env steps" in out, out


def test_a_run_too_short_to_learn_says_so(tmp_path, capsys):
    assert main(train_args(tmp_path / "run")) == 0
    out = capsys.readouterr().out
    assert (
        "the learner never runs: 125 agent steps (steps / action_repeat) do not reach learner.min_replay 1000" in out
    ), out
    assert "0 learner updates" in out, out


def test_sigterm_in_the_last_episode_finishes_the_run(tmp_path, monkeypatch, capfd):
    act = hmp.loop._Training.act

    def act_then_signal(self):
        act(self)
        if self.counters.agent_steps == 200:  # in the second and last episode (125 agent steps each)
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(hmp.loop._Training, "act", act_then_signal)
    run = tmp_path / "run"
    assert main(train_args(run, steps=2000)) == 0
    assert "came during the last episode: the run finished" in capfd.readouterr().err  # os.write, as in a handler
    assert run_dir.finished(run) and (run / run_dir.PARAMS).is_file() and (run / run_dir.FINISHED).is_file()
    assert checkpoint.load(run).finished


# ----- hmp export ----------------------------------------------------------------------------------------


@pytest.fixture
def run_copy(tiny_run, tmp_path):
    target = tmp_path / "run"
    shutil.copytree(tiny_run, target)
    return target


def test_export_never_overwrites_a_run_file(run_copy, capsys):
    params = (run_copy / run_dir.PARAMS).read_bytes()
    for args in ([], ["--overwrite"]):
        assert main(["export", str(run_copy), "--out", str(run_copy / run_dir.PARAMS), *args]) == 2
        assert "is a file of the run folder" in one_error_line(capsys)
    assert (run_copy / run_dir.PARAMS).read_bytes() == params


def test_export_asks_before_overwriting_and_refuses_a_folder(run_copy, tmp_path, capsys):
    out = tmp_path / "policy.jaxexport"
    out.write_text("someone's file")
    assert main(["export", str(run_copy), "--out", str(out)]) == 2
    assert f"{out} exists; give --overwrite to replace it" in one_error_line(capsys)
    assert out.read_text() == "someone's file"
    assert main(["export", str(run_copy), "--out", str(out), "--overwrite"]) == 0
    capsys.readouterr()
    assert main(["export", str(run_copy), "--out", "."]) == 2
    assert "--out . is a folder; give a file name" in one_error_line(capsys)


def test_the_progress_bar_shows_one_rate_and_no_nan(tmp_path, capfd):
    settings = [item.replace("action_repeat=8", "action_repeat=2") for item in CHECKPOINTED]
    args = [a for a in train_args(tmp_path / "run", settings=settings) if a != "--no-progress"]
    assert main(args) == 0  # 500 agent steps, one episode: the bar's return at agent step 250 is before its end
    bar = capfd.readouterr().err
    assert "ret=-" in bar and "nan" not in bar, bar
    assert "env step/s" in bar and "sps=" not in bar, bar  # tqdm's rate alone
