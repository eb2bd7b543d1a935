"""A --seeds group's checkpoints are atomic as a group: a kill at any point of the group write
leaves every seed at the previous group's env step or every seed at the new one, and resuming
(recover_group) finishes or undoes the write. Small trees stand in for whole checkpoints."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hmp import checkpoint, run_dir
from hmp.config import RunConfig, to_dict

REPO = Path(__file__).resolve().parents[1]
SEEDS = (0, 1, 2)
# The renames of one group write: each seed's pending file, the manifest (the commit), then each
# pending file into place. A kill "before rename k" covers the write before it too (temp files).
RENAMES = 2 * len(SEEDS) + 1


def tree(env_steps: int) -> dict:
    meta = {"finished": False, "config": to_dict(RunConfig()), "loop": {"env_steps": env_steps}}
    return {"meta": json.dumps(meta), "learner": {}, "replay": {}}


def runs(group: Path) -> list[Path]:
    folders = [group / f"seed_{s}" for s in SEEDS]
    for folder in folders:
        folder.mkdir(parents=True, exist_ok=True)
    return folders


def steps_on_disk(group: Path) -> set[int]:
    """After recovery (what `hmp train --resume` does first): every seed's checkpointed env step."""
    checkpoint.recover_group(runs(group))
    assert not list(group.glob("seed_*/checkpoint.next-*")) and not list(group.glob("seed_*/*.tmp"))
    return {checkpoint.load(run).env_steps for run in runs(group)}


class Killed(BaseException):
    """Stands in for SIGKILL: nothing after it runs (atomic_write's clean-up aside)."""


@pytest.mark.parametrize("kill_before", range(1, RENAMES + 2))  # RENAMES + 1: the write completes
def test_a_kill_before_any_rename_leaves_the_previous_group_or_the_new_one(tmp_path, monkeypatch, kill_before):
    group = tmp_path / "group"
    checkpoint.save_all(runs(group), [tree(1000)] * len(SEEDS))
    calls, replace = [], os.replace

    def killing_replace(source, target):
        calls.append(target)
        if len(calls) == kill_before:
            raise Killed
        replace(source, target)

    monkeypatch.setattr(os, "replace", killing_replace)
    try:
        checkpoint.save_all(runs(group), [tree(2000)] * len(SEEDS))
    except Killed:
        pass
    monkeypatch.setattr(os, "replace", replace)
    committed = kill_before > len(SEEDS) + 1  # the manifest's rename went through
    assert steps_on_disk(group) == ({2000} if committed else {1000})
    assert len(calls) == min(kill_before, RENAMES)


@pytest.mark.parametrize("kill_before", [len(SEEDS), len(SEEDS) + 2])  # before the commit; in the renames
def test_sigkill_in_a_real_process_then_resume_recovers(tmp_path, kill_before):
    """The same with a real kill: os._exit in a subprocess, no clean-up of any kind."""
    group = tmp_path / "group"
    checkpoint.save_all(runs(group), [tree(1000)] * len(SEEDS))
    script = (
        f"import os, sys\nsys.path.insert(0, {str(REPO / 'tests')!r})\n"
        "from test_checkpoint_group import SEEDS, runs, tree\nfrom hmp import checkpoint\n"
        "from pathlib import Path\nreplace, calls = os.replace, []\n"
        "def killing(source, target):\n"
        f"    calls.append(target)\n    if len(calls) == {kill_before}:\n        os._exit(9)\n"
        "    replace(source, target)\n"
        "os.replace = killing\n"
        "checkpoint.save_all(runs(Path(sys.argv[1])), [tree(2000)] * len(SEEDS))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script, str(group)],
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 9, done.stderr
    assert list(group.glob("seed_*/checkpoint.next-*"))  # the write was cut short
    assert steps_on_disk(group) == ({2000} if kill_before > len(SEEDS) + 1 else {1000})


def test_overwrite_clears_the_group_manifest_and_pending_files(tmp_path):
    group = tmp_path / "group"
    checkpoint.save_all(runs(group), [tree(1000)] * len(SEEDS))
    (group / "seed_0" / run_dir.PENDING.format("stale")).write_bytes(b"x")
    for run in runs(group):
        run_dir.clear(run)
    assert sorted(p.name for p in group.rglob("*") if p.is_file()) == []


def test_an_unreadable_manifest_is_refused(tmp_path):
    group = tmp_path / "group"
    (group / "seed_0").mkdir(parents=True)
    (group / run_dir.GROUP_MANIFEST).write_text("{")
    with pytest.raises(checkpoint.CheckpointError, match="checkpoints.json is not a readable checkpoint group"):
        checkpoint.recover_group(runs(group))
