"""Offscreen pictures of the robot from the MuJoCo model.

par4 selects a headless OpenGL back-end itself (see ``par4/__init__.py``):
OSMesa where Debian's ``libosmesa6`` is installed (``.ci/run`` installs it),
EGL otherwise; set ``MUJOCO_GL`` yourself to override.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from par4.model.robot import Robot

__all__ = ["render_pose", "render_still", "render_frames"]


def _camera(mujoco, robot: Robot):
    cam = mujoco.MjvCamera()
    cam.lookat[:] = (0.0, 0.0, -0.32)
    cam.distance = 2.1 * (robot.l_A + robot.l_B) / 1.15
    cam.azimuth = 120.0
    cam.elevation = -12.0
    return cam


def render_pose(plant, X, V=(0.0, 0.0, 0.0), width: int = 640, height: int = 480, renderer=None) -> np.ndarray:
    """An RGB image (height, width, 3) of the plant with the plate at X."""
    import mujoco

    plant.reset(X, V)
    own = renderer is None
    r = renderer or mujoco.Renderer(plant.model, height, width)
    try:
        r.update_scene(plant.data, camera=_camera(mujoco, plant.robot))
        return r.render().copy()
    finally:
        if own:
            r.close()


def _save_png(img: np.ndarray, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.imsave(path, img)


def render_still(path: str | Path, robot: Robot | None = None, X=(-0.15, 0.0, -0.53)) -> Path:
    """Write one PNG of the robot at plate position X."""
    from par4.plants.mujoco import MujocoPlant

    plant = MujocoPlant(robot or Robot())
    img = render_pose(plant, X)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _save_png(img, path)
    return path


def render_frames(result, directory: str | Path, n_frames: int = 50, width: int = 480, height: int = 360) -> list[Path]:
    """PNG frames ``frame_0000.png`` ... of a run's plate motion, evenly spaced in time.

    An animation can be made of them, e.g.
    ``ffmpeg -framerate 25 -i frame_%04d.png motion.mp4``.
    """
    import mujoco

    from par4.plants.mujoco import MujocoPlant

    robot = Robot.from_dict(result.config["robot"]) if result.config.get("robot") else Robot()
    plant = MujocoPlant(robot)
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    idx = np.linspace(0, len(result.t) - 1, min(n_frames, len(result.t))).round().astype(int)
    r = mujoco.Renderer(plant.model, height, width)
    out = []
    try:
        for j, i in enumerate(idx):
            img = render_pose(plant, result.X[i], result.V[i], width, height, renderer=r)
            p = d / f"frame_{j:04d}.png"
            _save_png(img, p)
            out.append(p)
    finally:
        r.close()
    return out
