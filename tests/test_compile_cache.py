"""The persistent compilation cache that ``hmp train`` and ``hmp sweep`` turn on by default."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from hmp import compile_cache

TRAIN = [
    "-m",
    "hmp.cli",
    "train",
    "--env",
    "dmc:cartpole-swingup",
    "--preset",
    "mpo",
    "--steps",
    "500",
    "--no-progress",
    "--set",
    "eval_every=500",
    "--set",
    "eval_episodes=1",
    "--set",
    "learner.min_replay=100",
    "--set",
    "critic.layers=[32,32]",
    "--set",
    "learner.batch_size=8",
    "--set",
    "mpo.num_samples=4",
]


def test_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("HMP_COMPILE_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compile_cache.cache_folder() == tmp_path / "hmp" / "jax"
    monkeypatch.setenv("HMP_COMPILE_CACHE", str(tmp_path / "mine"))
    assert compile_cache.cache_folder() == tmp_path / "mine"
    for off in ("off", "0", ""):
        monkeypatch.setenv("HMP_COMPILE_CACHE", off)
        assert compile_cache.cache_folder() is None


def run_train(tmp_path, out, environ):
    env = {k: v for k, v in environ.items() if not k.startswith("JAX_")}  # the suite's own cache aside
    return subprocess.run(
        [sys.executable, *TRAIN, "--out", str(out)], env=env, capture_output=True, text=True, cwd=tmp_path, timeout=600
    )


def test_train_fills_the_cache_and_off_leaves_it_empty(tmp_path):
    import os

    cache = tmp_path / "cache"
    result = run_train(tmp_path, tmp_path / "a", dict(os.environ, HMP_COMPILE_CACHE=str(cache)))
    assert result.returncode == 0, result.stderr
    assert any(Path(cache).iterdir())  # compiled programs written for the next run
    result = run_train(
        tmp_path, tmp_path / "b", dict(os.environ, HMP_COMPILE_CACHE="off", XDG_CACHE_HOME=str(tmp_path / "xdg"))
    )
    assert result.returncode == 0, result.stderr
    assert not (tmp_path / "xdg" / "hmp").exists()
