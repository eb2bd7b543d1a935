"""Videos of evaluation episodes (``hmp eval RUN --video out.mp4``), rendered offscreen.

Each frame has a border in the colour of the component that acted at that step (the most probable
one under the mode, median and mean rules, the critic's pick under the critic rule, the drawn one
when sampling), and a strip along the bottom with one swatch per component, the acting one full
height: the paper's Figure 2 view, watched.
Rendering goes through MuJoCo's offscreen context, chosen the MuJoCo way by ``MUJOCO_GL``
(``egl``, the default here, or ``osmesa``).
"""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import numpy as np

from hmp.extras import require

# How to set up offscreen rendering on a headless Debian / Ubuntu machine (README, Installing).
SETUP = (
    "MUJOCO_GL=egl needs apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri, MUJOCO_GL=osmesa needs "
    "apt-get install libosmesa6"
)

# matplotlib's tab10, so that a component has the colour of hmp report's figures (without matplotlib).
COLORS = np.array(
    [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ],
    np.uint8,
)
BORDER, STRIP = 6, 10  # pixels


def label_frame(frame: np.ndarray, component: int, num_components: int) -> np.ndarray:
    """frame [H, W, 3] uint8 -> the same with the border and the component strip drawn in."""
    out = np.array(frame, np.uint8)
    color = COLORS[component % len(COLORS)]
    out[:BORDER], out[-BORDER:], out[:, :BORDER], out[:, -BORDER:] = color, color, color, color
    height, width = out.shape[:2]
    swatch = (width - 2 * BORDER) // max(num_components, 1)
    for i in range(num_components):
        top = height - BORDER - (STRIP if i == component else STRIP // 3)
        out[top : height - BORDER, BORDER + i * swatch : BORDER + (i + 1) * swatch] = COLORS[i % len(COLORS)]
    return out


class Recorder:
    """Wraps an environment and an evaluation policy (``run_episodes``'s): renders a frame after
    every reset and step, labelled with the component that chose the action, up to ``max_frames``."""

    def __init__(self, env, policy, num_components: int, size=(240, 320), max_frames: int = 1000):
        if not hasattr(env, "render"):
            raise ValueError(f"{env.spec.name} cannot render a video")
        self.env, self._policy, self.spec = env, policy, env.spec
        self.num_components, self.size, self.max_frames = num_components, size, max_frames
        self.frames, self._component = [], 0

    def policy(self, params, obs, key, t):
        action, component = self._policy(params, obs, key, t)
        self._component = int(component)
        return action, component

    def _capture(self) -> None:
        if len(self.frames) < self.max_frames:
            self.frames.append(label_frame(self._render(), self._component, self.num_components))

    def _render(self) -> np.ndarray:
        """A frame, or ValueError (one line) where offscreen rendering is not set up: its first
        frame is rendered at the first reset, before any episode runs."""
        try:
            return self.env.render(*self.size)
        except ValueError:  # hmp's own: an environment that cannot render
            raise
        except Exception as error:  # noqa: BLE001 (OpenGL, MuJoCo and dm_control raise many kinds)
            _quiet_renderer_cleanup()
            backend = os.environ.get("MUJOCO_GL", "egl")
            cause = str(error).strip().splitlines()[0] if str(error).strip() else ""
            raise ValueError(
                f"--video: offscreen rendering with MUJOCO_GL={backend} failed ({type(error).__name__}: "
                f"{cause[:200]}); {SETUP}"
            ) from None

    def reset(self):
        obs = self.env.reset()
        self._capture()
        return obs

    def step(self, action):
        step = self.env.step(action)
        self._capture()
        return step

    def write(self, path, fps: int = 30) -> int:
        """Encode the frames as H.264 (imageio's ffmpeg); returns the number of frames."""
        imageio = require("imageio", "video", "--video")
        require("imageio_ffmpeg", "video", "--video")
        with warnings.catch_warnings():  # imageio starts ffmpeg by fork and exec: JAX's fork warning does not apply
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
            with imageio.get_writer(str(path), fps=fps, codec="libx264", macro_block_size=1) as writer:
                for frame in self.frames:
                    writer.append_data(frame)
        return len(self.frames)


def _quiet_renderer_cleanup() -> None:
    """After a failed start, dm_control's half-made rendering context fails again when it is
    collected (its __del__ calls the same missing library); Python would print that as ~25 more
    lines after hmp's one. Those, and only those, are left out."""
    previous = sys.unraisablehook

    def hook(unraisable):
        if not getattr(unraisable.object, "__module__", "").startswith("dm_control"):
            previous(unraisable)

    sys.unraisablehook = hook


def check_target(path) -> None:
    """ValueError (one line) for a --video file that cannot be written, before any episode runs."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"--video {path} is a folder; give a file name, e.g. {path / 'episode.mp4'}")
    if not path.parent.is_dir():
        raise ValueError(f"--video {path}: there is no folder {path.parent}")
    if not os.access(path.parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise ValueError(f"--video {path}: cannot write there (permission denied)")
