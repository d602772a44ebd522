"""A video of a run from MuJoCo's offscreen renderer: MP4 (H.264) or animated GIF.

MP4 goes through the ffmpeg binary that the ``imageio-ffmpeg`` wheel ships
(no system ffmpeg needed); GIF through Pillow.  Frames are drawn by
:class:`par4.viz.render.Scene` (floor, lights, scale bar) at evenly spaced
times of the run, with the run's time in the corner.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from par4.errors import ConfigError
from par4.viz.render import Scene, label_image, robot_of

__all__ = ["write_video", "FORMATS"]

#: File endings write_video accepts.
FORMATS = (".mp4", ".gif")


def write_video(
    result,
    path: str | Path,
    *,
    fps: int = 30,
    speed: float = 0.25,
    width: int = 640,
    height: int = 480,
    max_frames: int = 600,
) -> Path:
    """Write a video of a run's plate motion.

    Parameters
    ----------
    result : SimulationResult
    path : path ending in ``.mp4`` or ``.gif``
    fps : int
        Frames per second of the file.
    speed : float
        Simulated seconds per second of video (0.25: a 1 s run lasts 4 s).
    width, height : int
        Frame size [px]; for MP4 both are rounded up to even numbers.
    max_frames : int
        Upper bound on the number of frames.

    Returns
    -------
    Path of the file written.
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in FORMATS:
        raise ConfigError(f"video file {str(p)!r}: expected a name ending in {' or '.join(FORMATS)}")
    if not (isinstance(fps, int) and fps > 0):
        raise ConfigError(f"fps = {fps!r}: expected a positive integer")
    if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
        raise ConfigError(f"speed = {speed!r}: expected a positive number")
    if len(result.t) == 0:
        raise ConfigError("result has no samples: nothing to film")
    if ext == ".mp4":
        width, height = width + width % 2, height + height % 2
    span = float(result.t[-1] - result.t[0])
    n = int(min(max_frames, max(2, math.ceil(span / speed * fps) + 1)))
    times = result.t[0] + np.linspace(0.0, span, n)
    idx = np.clip(np.searchsorted(result.t, times, side="right") - 1, 0, len(result.t) - 1)
    p.parent.mkdir(parents=True, exist_ok=True)
    with Scene(robot_of(result), width, height, label=False) as scene:
        frames = (_stamp(scene.render(result.X[i], result.V[i]), result.t[i], speed) for i in idx)
        if ext == ".mp4":
            _mp4(frames, p, fps, width, height)
        else:
            _gif(frames, p, fps)
    return p


def _stamp(img: np.ndarray, t: float, speed: float) -> np.ndarray:
    long = img.shape[1] >= 560
    return label_image(
        img,
        f"t = {t:.3f} s ({speed:g}x)   "
        + ("scale bar 0.5 m, blocks and floor squares 10 cm" if long else "bar 0.5 m, squares 10 cm"),
    )


def _mp4(frames, path: Path, fps: int, width: int, height: int) -> None:
    try:
        import imageio_ffmpeg
    except ImportError:  # pragma: no cover - a dependency
        raise ImportError("MP4 needs imageio-ffmpeg: pip install imageio-ffmpeg") from None
    w = imageio_ffmpeg.write_frames(
        str(path),
        (width, height),
        fps=fps,
        codec="libx264",
        pix_fmt_out="yuv420p",
        quality=7,
        macro_block_size=2,
        ffmpeg_log_level="error",
    )
    w.send(None)
    try:
        for f in frames:
            w.send(np.ascontiguousarray(f))
    finally:
        w.close()


def _gif(frames, path: Path, fps: int) -> None:
    from PIL import Image

    ims = [Image.fromarray(f).quantize(colors=128, method=Image.Quantize.MEDIANCUT) for f in frames]
    ims[0].save(path, save_all=True, append_images=ims[1:], duration=int(round(1000 / fps)), loop=0, optimize=True)
