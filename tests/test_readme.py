"""Every example in README.md, docs/USAGE.md and the results page docs/results/README.md runs: the
fenced ```bash and ```python blocks are read from the documents themselves, so an example cannot
break unseen.

Each `hmp` command line runs through ``hmp.cli.main`` in a scratch folder where ``runs/x`` is a
finished tiny run (tests/conftest.py) and ``observations.npy`` a batch of its observations, with
what would take minutes or hours replaced by the same command's checks:

- ``hmp train`` (new runs: 100k steps and more) with ``--print-config``: the whole config is
  resolved and validated and the environment made, as before any training;
- ``hmp sweep`` up to its trials: arguments, experiment, tasks, its folder (the trials do not run);
- ``hmp report`` of a sweep on that sweep's folder holding the tiny run as one trial; of a study
  (*.toml) up to its figures: the study file read against its runs or record.

Python blocks run as they stand, in that folder, with the tests' tiny network sizes added to any
``hmp.train(...)`` or ``hmp.cli.main(["train", ...])`` they make. Lines with placeholders (``<domain>``, ``...``) are
templates, not run (a test keeps them few); other programs (pip, python benchmarks/) are not run,
but examples/run_exported_policy.py is, as the README calls it.
"""

from __future__ import annotations

import re
import shlex
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

import hmp.analysis.study
import hmp.cli
from conftest import TINY
from hmp import sweep, training

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCUMENTS = (README, REPO / "docs" / "USAGE.md", REPO / "docs" / "results" / "README.md")
EXAMPLE = REPO / "examples" / "run_exported_policy.py"


def blocks(language: str) -> list[str]:
    return [
        block
        for document in DOCUMENTS
        for block in re.findall(rf"^```{language}\n(.*?)^```", document.read_text(), flags=re.S | re.M)
    ]


def command_lines() -> list[list[str]]:
    """Each command of the README's bash blocks as argv, environment assignments (VAR=value) first."""
    lines = []
    for block in blocks("bash"):
        for line in block.splitlines():
            words = shlex.split(line, comments=True)
            if words:
                lines.append(words)
    return lines


def split_environment(words: list[str]) -> tuple[dict, list[str]]:
    assignments = {}
    while words and re.fullmatch(r"[A-Z_]+=.*", words[0]):
        name, _, value = words.pop(0).partition("=")
        assignments[name] = value
    return assignments, words


def is_template(words: list[str]) -> bool:
    return any("<" in w or w == "..." for w in words)


# Each distinct command line once: the README's quick start repeats some of docs/USAGE.md's.
HMP = list(
    {shlex.join(words): words for words in command_lines() if split_environment(list(words))[1][:1] == ["hmp"]}.values()
)
RUNNABLE = [words for words in HMP if not is_template(words)]


@pytest.fixture
def scratch(tiny_run, tmp_path, monkeypatch):
    """The folder the examples run in: runs/x a finished run, observations.npy, tests/ on the path."""
    shutil.copytree(tiny_run, tmp_path / "runs" / "x")
    obs = hmp.envs.make_env("dmc:cartpole-swingup").reset()
    np.save(tmp_path / "observations.npy", np.stack([obs, obs + 0.1]))
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(REPO / "tests"))
    return tmp_path


def run_command(words: list[str], monkeypatch) -> int:
    """One README command line through hmp.cli.main, as the module docstring says; paths of the
    repository (docs/..., tests/...) are read where they are."""
    environment, words = split_environment(list(words))
    for name, value in environment.items():
        monkeypatch.setenv(name, str((REPO / value).resolve()) if name == "MENAGERIE_ROOT" else value)
    argv = [str(REPO / w) if not Path(w).exists() and "/" in w and (REPO / w).exists() else w for w in words[1:]]
    if argv[0] == "train" and "--resume" not in argv:
        argv.append("--print-config")
    if argv[0] == "sweep":
        monkeypatch.setattr(sweep, "_run", lambda spec, out, jobs, args: 0)
    if argv[0] == "report" and argv[1].endswith(".toml"):
        monkeypatch.setattr(hmp.analysis.study, "write_study", read_study_only)
    elif argv[0] == "report" and not Path(argv[1]).exists():  # a sweep's folder, as its sweep would fill it
        shutil.copytree("runs/x", Path(argv[1]) / "dmc-cartpole-swingup" / "hmp-nkcd" / "seed_0")
    return hmp.cli.main(argv)


def read_study_only(study_file, out, *, runs=None, **kwargs):
    """write_study up to its figures: the record restored and the study file read against it."""
    from hmp.analysis.record import restore

    if runs is not None and Path(runs).is_file():
        restore(runs, Path("restored"))
        runs = Path("restored")
    hmp.analysis.study.read_study(study_file, runs)
    return Path(out) / "study.md"


@pytest.mark.parametrize("words", RUNNABLE, ids=[shlex.join(w)[:80] for w in RUNNABLE])
def test_readme_command(words, scratch, monkeypatch, capsys):
    assert run_command(words, monkeypatch) == 0, capsys.readouterr().err


def test_templates_are_few_and_every_subcommand_is_run():
    """Lines with placeholders are not run: they stay the exception, and every command is run somewhere
    (the README's quick start alone runs the commands a user starts with)."""
    assert len(HMP) - len(RUNNABLE) <= 4, [shlex.join(w) for w in HMP if is_template(w)]
    run = {split_environment(list(w))[1][1] for w in RUNNABLE}
    assert {"train", "eval", "export", "sweep", "report", "envs", "presets", "experiments"} <= run
    quick_start = README.read_text().split("## Quick start")[1].split("\n## ")[0]
    for command in ("train", "eval", "export", "sweep", "report"):
        assert f"hmp {command} " in quick_start, command


def test_readme_runs_the_exported_policy_example(scratch, monkeypatch):
    lines = [w for w in command_lines() if w[:2] == ["python", "examples/run_exported_policy.py"]]
    assert lines, "the README shows how to run examples/run_exported_policy.py"
    assert hmp.cli.main(["export", "runs/x", "--out", "policy.jaxexport"]) == 0
    for words in lines:
        monkeypatch.setattr(sys, "argv", [str(EXAMPLE), *words[2:]])
        exec(compile(EXAMPLE.read_text(), str(EXAMPLE), "exec"), {"__name__": "__main__"})
        if len(words) > 4:  # it saved the actions of the two observations
            assert np.load(words[4]).shape == (2, 1)


@pytest.mark.parametrize("block", blocks("python"), ids=lambda b: b.splitlines()[-1][:60])
def test_readme_python_block(block, scratch, monkeypatch):
    main, train, statuses = hmp.cli.main, training.train, []

    def tiny_main(argv):
        if argv[:1] == ["train"]:
            argv = argv + [a for item in TINY + ["eval_episodes=1"] for a in ("--set", item)]
        statuses.append(main(argv))
        return statuses[-1]

    def tiny_train(*args, **kwargs):  # hmp.train, and hmp.cli.main's train
        if kwargs.get("resume") is None:
            kwargs["sets"] = [*TINY, "eval_episodes=1", *kwargs.get("sets", ())]
        return train(*args, **kwargs)

    monkeypatch.setattr(hmp.cli, "main", tiny_main)
    monkeypatch.setattr(training, "train", tiny_train)
    try:
        exec(compile(block, "a documented example", "exec"), {"__name__": "__main__"})
    except SystemExit as exit_:
        assert exit_.code in (0, None), f"the example exited with status {exit_.code}"
    finally:
        hmp.envs._REGISTERED.clear()
    assert all(status == 0 for status in statuses), statuses  # what hmp.cli.main returned, used or not
