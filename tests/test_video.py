"""hmp eval --video: frames rendered offscreen (MUJOCO_GL, egl here and in CI), labelled with the
acting component, encoded to H.264 and read back; a rendering set-up that fails, an unknown
MUJOCO_GL and a path that cannot be written are one line each, before any episode runs."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import hmp.envs.base
import hmp.evaluate
from conftest import one_error_line
from hmp.cli import main
from hmp.video import BORDER, COLORS, label_frame


def test_label_frame_draws_the_acting_components_colour():
    frame = np.full((40, 60, 3), 7, np.uint8)
    out = label_frame(frame, component=2, num_components=4)
    for edge in (out[:BORDER], out[-BORDER:], out[:, :BORDER], out[:, -BORDER:]):
        assert (edge.reshape(-1, 3) == COLORS[2]).all()
    assert (out[BORDER + 2, BORDER + 2] == 7).all() and (frame == 7).all()  # inside untouched, input unchanged


def test_eval_writes_a_video_of_the_episodes(tiny_run, tmp_path, capsys):
    import imageio.v3 as iio

    out = tmp_path / "episode.mp4"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["eval", str(tiny_run), "--episodes", "1", "--video", str(out), "--video-frames", "12"]) == 0
    assert not [w for w in caught if "os.fork()" in str(w.message)]  # ffmpeg is started by fork and exec: no warning
    assert f"wrote {out} (12 frames of 240x320)" in capsys.readouterr().out
    frames = iio.imread(out)
    assert frames.shape == (12, 240, 320, 3)
    # The border survives compression as one of the component colours; the scene is not blank.
    border = frames[:, 1 : BORDER - 1, 40:280].reshape(12, -1, 3).mean(axis=1)
    distance = np.abs(border[:, None, :] - COLORS[None, :4].astype(float)).max(-1)  # [frames, components]
    assert (distance.min(-1) < 40).all(), distance.min(-1)
    assert frames[:, BORDER + 10 : -BORDER - 20, BORDER + 10 : -BORDER - 10].std() > 5


@pytest.fixture
def no_episodes(monkeypatch):
    """Fail the test if an evaluation episode starts."""

    def run_episodes(*args, **kwargs):
        raise AssertionError("an episode ran")

    monkeypatch.setattr(hmp.evaluate, "run_episodes", run_episodes)


def test_a_failing_renderer_is_one_line_saying_how_to_set_it_up(tiny_run, tmp_path, monkeypatch, capsys):
    def missing_library(self, height, width):  # what PyOpenGL raises where libOSMesa is not installed
        raise RuntimeError(
            "Attempt to call an undefined function OSMesaCreateContextExt: the library it belongs "
            "to was not found on this machine.\nCheck bool(OSMesaCreateContextExt) before calling."
        )

    monkeypatch.setattr(hmp.envs.base.ActionRepeat, "render", missing_library)
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    out = tmp_path / "v.mp4"
    assert main(["eval", str(tiny_run), "--episodes", "1", "--video", str(out)]) == 2
    err = one_error_line(capsys)
    assert "--video: offscreen rendering with MUJOCO_GL=osmesa failed (RuntimeError: Attempt to call" in err, err
    assert "apt-get install libosmesa6" in err and not out.exists()


@pytest.mark.parametrize("where, message", [("no/such/folder/v.mp4", "there is no folder"), (".", "is a folder")])
def test_a_video_path_that_cannot_be_written_is_refused_first(
    where, message, tiny_run, tmp_path, monkeypatch, no_episodes, capsys
):
    monkeypatch.chdir(tmp_path)
    assert main(["eval", str(tiny_run), "--episodes", "1", "--video", where]) == 2
    assert message in one_error_line(capsys)


def test_an_unknown_mujoco_gl_is_one_line(tiny_run, monkeypatch, capsys):
    monkeypatch.setenv("MUJOCO_GL", "bogus")
    assert main(["eval", str(tiny_run), "--episodes", "1"]) == 2
    assert one_error_line(capsys) == (
        "hmp: error: MUJOCO_GL=bogus is not a MuJoCo renderer; use egl (the default) or osmesa, or leave it unset"
    )
