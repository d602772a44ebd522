"""Offscreen pictures of the robot from the MuJoCo model.

The picture is drawn from a copy of the plant's model dressed for viewing: a
light gradient background, a floor of 10 cm squares, a key light with
shadows, and a scale bar of five 10 cm blocks on the floor (labelled in the
image's corner).  Only world geoms, lights and textures are added, so the
copy has the plant's joints and its ``qpos`` layout; each pose is solved on
the plant and copied across.

The OpenGL back-end is ``MUJOCO_GL`` where it is set (``osmesa``, ``egl`` or
``glfw``); otherwise GLFW where there is a display, OSMesa where Debian's
``libosmesa6`` is installed (``.ci/run`` installs it), EGL otherwise.  par4
makes its own offscreen context of that back-end (:class:`Offscreen`) instead
of setting ``MUJOCO_GL`` for MuJoCo's ``Renderer``: the process's environment
is left as it was (MuJoCo's OSMesa and EGL modules write ``PYOPENGL_PLATFORM``
when they are imported; par4 puts the variable back as it found it).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from par4.errors import ConfigError
from par4.model.robot import Robot

__all__ = [
    "Scene",
    "Offscreen",
    "gl_backend",
    "render_pose",
    "render_still",
    "render_frames",
    "SCALE_BAR",
    "label_image",
    "robot_of",
]

#: The back-ends :func:`gl_backend` chooses from, with the MuJoCo module that has each one's ``GLContext``.
GL_BACKENDS = {"osmesa": "mujoco.osmesa", "egl": "mujoco.egl", "glfw": "mujoco.glfw"}


def gl_backend() -> str:
    """The OpenGL back-end to render with: ``MUJOCO_GL`` if set, else glfw with a display, osmesa, egl."""
    import os
    from ctypes.util import find_library

    from par4.errors import ConfigError

    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        if chosen not in GL_BACKENDS:
            raise ConfigError(f"MUJOCO_GL={chosen!r}: par4 renders with one of {', '.join(GL_BACKENDS)}")
        return chosen
    if os.environ.get("DISPLAY"):
        return "glfw"
    return "osmesa" if find_library("OSMesa") else "egl"


def _gl_context_class(backend: str):
    """``GLContext`` of MuJoCo's module for ``backend``, imported with ``PYOPENGL_PLATFORM`` put back after."""
    import importlib
    import os

    saved = os.environ.get("PYOPENGL_PLATFORM")
    try:
        return importlib.import_module(GL_BACKENDS[backend]).GLContext
    except (ImportError, AttributeError, OSError) as exc:
        raise RuntimeError(
            f"cannot render: MuJoCo's {backend} OpenGL back-end does not load ({exc}); install Debian's libosmesa6 "
            "(software rendering) or set MUJOCO_GL to a back-end this machine has (osmesa, egl, glfw)"
        ) from exc
    finally:
        if saved is None:
            os.environ.pop("PYOPENGL_PLATFORM", None)
        else:
            os.environ["PYOPENGL_PLATFORM"] = saved


class Offscreen:
    """An offscreen MuJoCo renderer on a GL context par4 makes itself (:func:`gl_backend`).

    The same calls as ``mujoco.Renderer`` for what par4 draws (``update_scene``
    with a camera, ``render`` to an RGB array, ``close``), and the same
    pixels: the scene, the context and the read-back are MuJoCo's
    (``mjv_updateScene``, ``mjr_render``, ``mjr_readPixels``); only the GL
    context is chosen here rather than from ``MUJOCO_GL`` at MuJoCo's import.
    """

    def __init__(self, model, height: int, width: int, max_geom: int = 10000):
        import mujoco

        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ConfigError(
                f"image {width}x{height} larger than the model's offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}"
            )
        self._mj, self._model = mujoco, model
        self.width, self.height = width, height
        self._gl = _gl_context_class(gl_backend())(width, height)
        self._gl.make_current()
        self._scene = mujoco.MjvScene(model=model, maxgeom=max_geom)
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)

    def update_scene(self, data, camera) -> None:
        mj = self._mj
        mj.mjv_updateScene(self._model, data, self._option, None, camera, mj.mjtCatBit.mjCAT_ALL.value, self._scene)

    def render(self) -> np.ndarray:
        """RGB image (height, width, 3), uint8, top row first."""
        self._gl.make_current()
        self._mj.mjr_render(self._rect, self._scene, self._context)
        out = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._mj.mjr_readPixels(out, None, self._rect, self._context)
        return np.flipud(out)

    def close(self) -> None:
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown: the context may be gone already
            pass


#: Length of the scale bar on the floor [m] (five alternating 10 cm blocks).
SCALE_BAR = 0.5


def _floor_z(robot: Robot) -> float:
    return -0.74 * (robot.l_A + robot.l_B)


def dress(xml: str, robot: Robot, width: int = 1280, height: int = 960) -> str:
    """The plant's MJCF with a background, floor, lights and scale bar, for viewing only."""
    z = _floor_z(robot)
    reach = 1.6 * (robot.R_b + robot.l_A + robot.l_B)
    visual = (
        f'<visual><global offwidth="{width}" offheight="{height}"/>'
        '<headlight ambient="0.25 0.25 0.25" diffuse="0.3 0.3 0.3" specular="0.05 0.05 0.05"/>'
        '<quality shadowsize="4096" offsamples="4"/><map znear="0.05" shadowclip="2.5"/></visual>'
        '<asset><texture name="sky" type="skybox" builtin="gradient" rgb1="1 1 1" rgb2="0.82 0.86 0.92" '
        'width="256" height="256"/>'
        '<texture name="grid" type="2d" builtin="checker" rgb1="0.86 0.86 0.86" rgb2="0.7 0.7 0.73" '
        'width="256" height="256"/>'
        '<material name="floor" texture="grid" texrepeat="5 5" texuniform="true" reflectance="0.05"/>'
        "</asset>"
    )
    xml = re.sub(r"<visual>.*?</visual>", visual, xml, count=1, flags=re.S)
    # the plant's own overhead light: no shadow (its coarse shadow map speckles the base's top)
    xml = re.sub(r"<light (?![^>]*castshadow)", '<light castshadow="false" ', xml)
    # across the camera's line of sight (azimuth 120 deg), in front of the robot
    d = np.array([np.cos(np.pi / 6), np.sin(np.pi / 6)])
    c0 = 0.55 * (robot.R_b + robot.l_A) * np.array([0.5, -np.sqrt(3) / 2])
    blocks = []
    for i in range(5):
        c = "0.1 0.1 0.1 1" if i % 2 == 0 else "0.98 0.98 0.98 1"
        p = c0 + (0.1 * i - 0.2) * d
        blocks.append(
            f'<geom type="box" pos="{float(p[0])!r} {float(p[1])!r} {z + 0.006!r}" size="0.05 0.02 0.006" '
            f'euler="0 0 {float(np.pi / 6)!r}" rgba="{c}" contype="0" conaffinity="0" mass="0"/>'
        )
    world = (
        f'<light name="key" pos="0.8 -1.0 1.6" dir="-0.4 0.5 -1" directional="false" castshadow="true" cutoff="70" '
        f'diffuse="0.35 0.35 0.35" specular="0.1 0.1 0.1"/>'
        f'<light name="fill" pos="-1.2 1.0 0.8" dir="0.6 -0.5 -0.6" directional="true" castshadow="false" '
        f'diffuse="0.15 0.15 0.17"/>'
        f'<geom name="floor" type="plane" pos="0 0 {z!r}" size="{reach!r} {reach!r} 0.05" material="floor" '
        f'contype="0" conaffinity="0" mass="0"/>' + "".join(blocks)
    )
    return xml.replace("<worldbody>", "<worldbody>" + world, 1)


def _camera(mujoco, robot: Robot):
    cam = mujoco.MjvCamera()
    cam.lookat[:] = (0.0, 0.0, 0.5 * _floor_z(robot) + 0.06)
    cam.distance = 2.3 * (robot.l_A + robot.l_B) / 1.15
    cam.azimuth = 120.0
    cam.elevation = -16.0
    return cam


class Scene:
    """A plant and its dressed copy: pose the plant, draw the copy.

    Parameters
    ----------
    robot : Robot
    width, height : int
        Image size [px].
    label : bool
        Write the scale bar's length in the bottom-left corner.
    """

    def __init__(self, robot: Robot | None = None, width: int = 640, height: int = 480, label: bool = True):
        import mujoco

        from par4.plants.mujoco import MujocoPlant

        self.mj = mujoco
        self.robot = robot or Robot()
        self.plant = MujocoPlant(self.robot)
        self.model = mujoco.MjModel.from_xml_string(
            dress(self.plant.xml, self.robot, max(width, 640), max(height, 480))
        )
        if self.model.nq != self.plant.model.nq:  # pragma: no cover - the dressing adds no joints
            raise RuntimeError("the dressed model's joints differ from the plant's")
        self.data = mujoco.MjData(self.model)
        self.width, self.height, self.label = width, height, label
        self.renderer = Offscreen(self.model, height, width)
        self.camera = _camera(mujoco, self.robot)

    def render(self, X, V=(0.0, 0.0, 0.0)) -> np.ndarray:
        """RGB image (height, width, 3), uint8, with the plate at X."""
        self.plant.reset(X, V)
        self.data.qpos[:] = self.plant.data.qpos
        self.data.qvel[:] = 0.0
        self.mj.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, camera=self.camera)
        img = self.renderer.render().copy()
        if not self.label:
            return img
        text = (
            f"scale bar {SCALE_BAR:g} m (black and white blocks 10 cm); floor squares 10 cm"
            if self.width >= 560
            else f"bar {SCALE_BAR:g} m, squares 10 cm"
        )
        return label_image(img, text)

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def label_image(img: np.ndarray, text: str) -> np.ndarray:
    """The image with ``text`` written in its lower-left corner (Pillow)."""
    from PIL import Image, ImageDraw, ImageFont

    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    size = max(10, img.shape[0] // 36)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        font = ImageFont.load_default()
    x, y = 8, img.shape[0] - size - 10
    box = draw.textbbox((x, y), text, font=font)
    draw.rectangle((box[0] - 4, box[1] - 3, box[2] + 4, box[3] + 3), fill=(255, 255, 255))
    draw.text((x, y), text, fill=(20, 20, 20), font=font)
    return np.asarray(im)


def render_pose(plant, X, V=(0.0, 0.0, 0.0), width: int = 640, height: int = 480, renderer=None) -> np.ndarray:
    """An RGB image (height, width, 3) of the bare plant model with the plate at X (no floor or labels)."""
    import mujoco

    plant.reset(X, V)
    own = renderer is None
    r = renderer or Offscreen(plant.model, height, width)
    try:
        r.update_scene(plant.data, camera=_camera(mujoco, plant.robot))
        return r.render().copy()
    finally:
        if own:
            r.close()


def _save_png(img: np.ndarray, path: Path) -> None:
    from PIL import Image

    Image.fromarray(img).save(path)


def render_still(
    path: str | Path, robot: Robot | None = None, X=(-0.15, 0.0, -0.53), width: int = 640, height: int = 480
) -> Path:
    """Write one PNG of the robot at plate position X, with floor, lights and scale bar."""
    with Scene(robot, width, height) as scene:
        img = scene.render(X)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _save_png(img, path)
    return path


def robot_of(result) -> Robot:
    """The robot a saved result was run with (Table 1 when its configuration has none)."""
    return Robot.from_dict(result.config["robot"]) if result.config.get("robot") else Robot()


def render_frames(result, directory: str | Path, n_frames: int = 50, width: int = 480, height: int = 360) -> list[Path]:
    """PNG frames ``frame_0000.png`` ... of a run's plate motion, evenly spaced in time.

    ``par4 render --video`` (:func:`par4.viz.video.write_video`) makes a video directly.
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    idx = np.linspace(0, len(result.t) - 1, min(n_frames, len(result.t))).round().astype(int)
    out = []
    with Scene(robot_of(result), width, height) as scene:
        for j, i in enumerate(idx):
            p = d / f"frame_{j:04d}.png"
            _save_png(scene.render(result.X[i], result.V[i]), p)
            out.append(p)
    return out
