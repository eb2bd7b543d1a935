"""--log tensorboard and --log wandb: what metrics.csv holds, read back from what they wrote."""

from __future__ import annotations

import csv
import json
import sys

import numpy as np

from conftest import TINY
from hmp.cli import main

ARGS = [
    "--env",
    "dmc:cartpole-swingup",
    "--preset",
    "hmp-nc",
    "--steps",
    "1200",
    "--no-progress",
    "--set",
    "eval_every=600",
    "--set",
    "eval_episodes=1",
] + [a for item in TINY for a in ("--set", item)]


def csv_rows(run):
    return list(csv.DictReader(open(run / "metrics.csv")))


def test_tensorboard_event_files_hold_every_metrics_column(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "tb"
    assert main(["train", "--out", str(run), "--log", "tensorboard"] + ARGS) == 0
    events = EventAccumulator(str(run / "tensorboard"), size_guidance={"scalars": 0, "histograms": 0}).Reload()
    rows = csv_rows(run)
    columns = [c for c in rows[-1] if c != "env_steps" and rows[-1][c] != ""]
    assert set(columns) <= set(events.Tags()["scalars"]) and "train_resp_1" in columns
    for column in ("eval_return", "eval_return_sample", "critic_loss", "kl/c0.mean"):
        logged = {e.step: e.value for e in events.Scalars(column)}
        want = {int(r["env_steps"]): float(r[column]) for r in rows if r[column] != ""}
        assert logged.keys() == want.keys()
        np.testing.assert_allclose([logged[s] for s in want], list(want.values()), rtol=1e-6)
    usage = events.Histograms("eval_usage")[-1]
    assert usage.step == 1200
    np.testing.assert_allclose(
        usage.histogram_value.bucket, [float(rows[-1][f"eval_usage_{i}"]) for i in range(2)], rtol=1e-6
    )


def test_wandb_runs_offline_with_the_config(tmp_path, monkeypatch):
    """Offline by default (nothing sent); the run's record file holds the config and every row's
    values (W&B's records are protobuf, whose strings are stored as they are: the keys, the
    config's values and each value as JSON text)."""
    monkeypatch.delenv("WANDB_MODE", raising=False)
    monkeypatch.setenv("WANDB_SILENT", "true")
    run = tmp_path / "wb"
    assert main(["train", "--out", str(run), "--log", "wandb"] + ARGS) == 0
    records = list((run / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(records) == 1
    data = records[0].read_bytes()
    for text in ("hmp-nc", "dmc:cartpole-swingup", "epsilon_mean"):  # the config
        assert text.encode() in data, text
    for row in csv_rows(run):
        for column in ("eval_return", "eval_return_sample"):
            assert column.encode() in data and json.dumps(float(row[column])).encode() in data, (column, row[column])


def test_missing_logger_extra_is_one_line_before_anything_is_written(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)
    run = tmp_path / "none"
    assert main(["train", "--out", str(run), "--log", "tensorboard"] + ARGS) == 2
    err = capsys.readouterr().err.strip()
    assert err == 'hmp: error: --log tensorboard needs tensorboardX: pip install "hmp-jax[tensorboard]"'
    assert not run.exists()
