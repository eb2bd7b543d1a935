"""hmp eval --video: frames rendered offscreen (MUJOCO_GL, egl here and in CI), labelled with the
acting component, encoded to H.264 and read back."""
from __future__ import annotations

import numpy as np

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
    assert main(["eval", str(tiny_run), "--episodes", "1", "--video", str(out), "--video-frames", "12"]) == 0
    assert f"wrote {out} (12 frames of 240x320)" in capsys.readouterr().out
    frames = iio.imread(out)
    assert frames.shape == (12, 240, 320, 3)
    # The border survives compression as one of the component colours; the scene is not blank.
    border = frames[:, 1:BORDER - 1, 40:280].reshape(12, -1, 3).mean(axis=1)
    distance = np.abs(border[:, None, :] - COLORS[None, :4].astype(float)).max(-1)  # [frames, components]
    assert (distance.min(-1) < 40).all(), distance.min(-1)
    assert frames[:, BORDER + 10:-BORDER - 20, BORDER + 10:-BORDER - 10].std() > 5
