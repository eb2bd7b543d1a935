"""A feature whose optional extra is missing says so in one line, naming the pip install, with exit
status 2 and nothing written (the import is made to fail as if the package were not installed)."""

from __future__ import annotations

import sys

import pytest

from hmp.cli import main


@pytest.mark.parametrize(
    "module, argv, message",
    [
        (
            "metaworld",
            ["train", "--env", "metaworld:reach-v3", "--out", "{tmp}/mw"],
            'metaworld:<task> needs metaworld: pip install "hmp-jax[metaworld]"',
        ),
        (
            "mujoco_menagerie",
            ["train", "--env", "anymal:walk", "--out", "{tmp}/an"],
            'anymal:<task> needs mujoco_menagerie: pip install "hmp-jax[anymal]"',
        ),
        ("pandas", ["report", "{tmp}"], 'the report needs pandas: pip install "hmp-jax[report]"'),
        (
            "wandb",
            ["train", "--log", "wandb", "--out", "{tmp}/wb"],
            '--log wandb needs wandb: pip install "hmp-jax[wandb]"',
        ),
    ],
)
def test_missing_extra_is_one_line_naming_the_install(module, argv, message, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, module, None)  # `import module` now raises ImportError
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"hmp: error: {message}"], err
    assert list(tmp_path.iterdir()) == []


def test_missing_video_extra_before_any_episode(tiny_run, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    assert main(["eval", str(tiny_run), "--video", str(tmp_path / "v.mp4")]) == 2
    assert capsys.readouterr().err.strip() == 'hmp: error: --video needs imageio_ffmpeg: pip install "hmp-jax[video]"'
    assert not (tmp_path / "v.mp4").exists()
