"""Videos of one episode (``unicycle eval --video K``), drawn by the envs' own renderer.

The frames are those of ``render_mode="rgb_array"`` (:class:`unicycle_env.render.Renderer`:
bodies, front-point and centroid trails, references, obstacles, the detection, conflict and
avoidance circles and the estimates, as the figures draw them), taken from the batched world
the episode is played in (:func:`unicycle_env.train.rollout.run_episodes`' ``on_step``), so the
video shows the very episode the run's rows measured.

Format: an MP4 (H.264) when moviepy (the ``video`` extra) and its ffmpeg are there, else an
animated GIF (Pillow, which matplotlib brings). Frames: one every ``1 / FPS`` s of simulated
time (the video plays in real time at :data:`FPS` frames per second), fewer for long episodes,
so that a video has at most :data:`MAX_FRAMES` frames (it then plays faster than real time);
the last frame shows how the episode ended (a contact, leaving the arena, or the horizon).
Written atomically (a temporary file in the same folder, then a rename).
"""

from __future__ import annotations

import importlib.util
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from unicycle_env.render import Renderer
    from unicycle_env.world import World

    from .progress import Progress

__all__ = ["FPS", "MAX_FRAMES", "video_format", "frame_stride", "EpisodeVideo"]

FPS = 25
"""Frames per second of a video [1/s]."""
MAX_FRAMES = 300
"""Most frames of one video [-] (12 s at :data:`FPS`): a longer episode is sped up."""


def video_format() -> str:
    """``"mp4"`` when moviepy is installed (the ``video`` extra), else ``"gif"``."""
    return "mp4" if importlib.util.find_spec("moviepy") is not None else "gif"


def frame_stride(steps: int, control_dt: float) -> int:
    """Control periods between two frames [-]: real time at :data:`FPS` frames per second,
    more for an episode of more than :data:`MAX_FRAMES` frames."""
    real_time = max(1, int(round(1.0 / (FPS * control_dt))))
    return max(real_time, math.ceil(steps / MAX_FRAMES))


class EpisodeVideo:
    """The ``on_step`` hook of :func:`unicycle_env.train.rollout.run_episodes` that films
    episode ``b`` of batch ``c`` (``b``: its index in the batch) every ``stride`` control
    periods; :meth:`finish` writes ``path`` (its suffix replaced by ``.mp4`` or ``.gif``, as
    :func:`video_format` says or ``fmt`` asks) and returns the path written."""

    def __init__(self, path: str | os.PathLike, c: int, b: int, stride: int = 1,
                 title: str = "", fmt: str | None = None,
                 progress: Progress | None = None) -> None:
        self.fmt = fmt or video_format()
        if self.fmt not in ("mp4", "gif"):
            raise ValueError(f"video format must be mp4 or gif, got {self.fmt!r}")
        self.path = Path(path).with_suffix("." + self.fmt)
        self.c, self.b, self.stride, self.title = c, b, max(1, int(stride)), title
        self.renderer: Renderer | None = None
        self.tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp.{self.fmt}")
        self.sink: _Mp4 | _Gif | None = None  # the open writer (frames go to it as drawn)
        self.k = 0  # control periods filmed
        self.drawn = -1  # the period of the last frame
        self.ended = False
        self.progress = progress  # counts the control periods filmed (None: silent)

    def __call__(self, c: int, world: World, running: np.ndarray) -> None:
        """Film the step just played (``on_step(c, world, running)``)."""
        if c != self.c or self.ended:
            return
        if self.renderer is None:  # the batch's reset: the first frame
            from unicycle_env.render import Renderer

            self.renderer = Renderer(world, mode="rgb_array", b=self.b)
            if self.title:
                self.renderer.fig.suptitle(self.title, fontsize=9)
            self._frame()
            return
        self.k += 1
        self.renderer.record()
        if self.progress is not None:
            self.progress.update_to(self.k)
        if not running[self.b]:  # the episode ended at this step: its last frame
            self.ended = True
            self._frame()
            if self.progress is not None:  # (ended before the horizon: all that was to film)
                self.progress.update_to(self.progress.total)
        elif self.k % self.stride == 0:
            self._frame()

    def _frame(self) -> None:
        assert self.renderer is not None
        frame = self.renderer.render()
        assert frame is not None  # an rgb_array renderer returns its frame
        h, w = frame.shape[:2]
        frame = np.ascontiguousarray(frame[:h - h % 2, :w - w % 2])  # H.264: even sizes
        if self.sink is None:
            self.sink = (_Mp4 if self.fmt == "mp4" else _Gif)(self.tmp, frame.shape)
        self.sink.add(frame)
        self.drawn = self.k

    def finish(self) -> Path:
        """Write the video (the last step filmed if it was not) and return its path."""
        if self.renderer is None:
            raise ValueError(f"episode {self.b} of batch {self.c} was not played: no video")
        tmp = self.tmp
        try:
            if self.drawn != self.k:
                self._frame()
            if self.sink is not None:
                self.sink.close()
            if not tmp.is_file() or tmp.stat().st_size == 0:
                raise OSError(f"the video {self.path} came out empty")
            os.replace(tmp, self.path)
        finally:
            self.close()
        return self.path

    def close(self) -> None:
        """Drop what was not written (an interrupted or failed video): no temporary file
        stays."""
        if self.progress is not None:
            self.progress.close()
        if self.sink is not None:
            self.sink.discard()
            self.sink = None
        if self.tmp.exists():
            self.tmp.unlink()


class _Mp4:
    """H.264 frames streamed to ffmpeg through moviepy's writer (moviepy 1 and 2 alike)."""

    def __init__(self, path: Path, shape: tuple) -> None:
        from moviepy.video.io.ffmpeg_writer import FFMPEG_VideoWriter

        self.writer: Any = FFMPEG_VideoWriter(str(path), (shape[1], shape[0]), FPS,
                                              codec="libx264",
                                              ffmpeg_params=["-pix_fmt", "yuv420p"])

    def add(self, frame: np.ndarray) -> None:
        self.writer.write_frame(frame)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    discard = close


class _Gif:
    """An animated GIF (Pillow), looping at :data:`FPS` frames per second; the frames are kept
    with a palette each (a byte per pixel) until it is written."""

    def __init__(self, path: Path, shape: tuple) -> None:
        self.path = path
        self.images: list[Any] = []

    def add(self, frame: np.ndarray) -> None:
        from PIL import Image

        self.images.append(Image.fromarray(frame).convert("P", palette=Image.Palette.ADAPTIVE))

    def close(self) -> None:
        if self.images:
            self.images[0].save(self.path, format="GIF", save_all=True,
                                append_images=self.images[1:],
                                duration=int(round(1000 / FPS)), loop=0)
            self.images = []

    def discard(self) -> None:
        self.images = []
