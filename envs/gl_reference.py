"""MuJoCo's own OpenGL renderer driven by a project ``Rig``: the ground truth for ``envs.render``.

``GLRenderer(model, height, width)`` renders RGB, metric z-depth and geom segmentation of an
``mujoco.MjData`` for every camera of a ``Rig`` with ``mujoco.Renderer`` (``MUJOCO_GL=egl`` on a
display-less machine; this module sets it by default, which only helps if nothing imported mujoco
before it: set it before the first ``import mujoco`` of the process).

Camera conversion. A rig camera is OpenCV (x right, y down, z forward, ``cam2world``) with pinhole
``K``. MuJoCo's GL camera (``mjvGLCamera``) has a position, a forward and an up vector and a frustum
on its near plane. We start from a free camera (``mjCAMERA_FREE``) aimed along the rig camera's view
direction so that ``mjv_updateScene`` does its usual work, then overwrite the scene's GL cameras with
the exact rig pose (forward = +z_cv, up = -y_cv, so roll is kept) and the frustum from ``K``:
``top = near cy / fy``, ``bottom = -near (H - cy) / fy``, centre ``near (W/2 - cx) / fx``, half width
``near W / (2 fx)``. For square pixels and a centred principal point this is exactly a free camera
with ``fovy = 2 atan(H / (2 fy))``. The headlight, which MuJoCo places at the free camera, is moved
with it. Non-square pixels and off-centre principal points are therefore supported too (the tests
render one off-centre camera); a K with skew or a last row other than (0, 0, 1) raises ValueError.
GL samples pixel centres, so GL pixel (row i, column j) is the image point (j + 0.5, i + 0.5) of
envs/cameras.py once ``mujoco.Renderer`` has flipped the image to row 0 = top.

Outputs follow the project's conventions: rgb float32 in [0, 1] (V, H, W, 3) (GL's 8-bit values / 255),
depth (V, H, W) float32 metres of z-depth with GL's far-plane background mapped to 0, seg (V, H, W)
int32 MuJoCo geom id, -1 for background (and for non-geom objects, which our scenes do not draw).
Test scenes should turn shadows and multisampling off (``<visual><quality shadowsize="0"
offsamples="0"/>``); this helper also clears the shadow and reflection scene flags.
"""

from __future__ import annotations

import math
import os
from typing import NamedTuple

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from gem3d_jax.geometry.camera import Rig, validate_resolution, validate_rig  # noqa: E402


class GLObs(NamedTuple):
    """rgb (V,H,W,3) float32 [0,1]; depth (V,H,W) float32 metres (0 = background); seg (V,H,W) int32."""

    rgb: np.ndarray
    depth: np.ndarray
    seg: np.ndarray


def _check_K(K: np.ndarray, view: int) -> None:
    if abs(K[0, 1]) > 1e-6 or np.abs(K[2] - np.array([0.0, 0.0, 1.0])).max() > 1e-6 or abs(K[1, 0]) > 1e-6:
        raise ValueError(f"camera {view}: only skew-free pinhole K is supported, got {K.tolist()}")


class GLRenderer:
    """mujoco.Renderer wrapper for rigs. Use as a context manager or call ``close()``.

    model: mujoco.MjModel; height, width: image size in pixels (<= the model's offscreen buffer,
    ``<visual><global offwidth offheight>``).
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int):
        validate_resolution(height, width)
        self.model = model
        self.height, self.width = int(height), int(width)
        if not hasattr(mujoco, "Renderer"):  # mujoco imports without it when its GL bindings fail to (e.g. no PyOpenGL)
            raise RuntimeError("mujoco.Renderer is missing: MuJoCo's OpenGL renderer could not be imported (it needs "
                               "PyOpenGL and an EGL/OSMesa/GLFW library for MUJOCO_GL="
                               f"{os.environ.get('MUJOCO_GL', '')!r})")
        self._r = mujoco.Renderer(model, self.height, self.width)
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.near = float(model.vis.map.znear * model.stat.extent)
        self.far = float(model.vis.map.zfar * model.stat.extent)

    def close(self) -> None:
        if self._r is not None:
            self._r.close()
            self._r = None

    def __enter__(self) -> "GLRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _set_view(self, data: mujoco.MjData, K: np.ndarray, c2w: np.ndarray) -> None:
        H, W = self.height, self.width
        R = c2w[:3, :3].astype(np.float64)
        eye = c2w[:3, 3].astype(np.float64)
        fwd, up = R[:, 2], -R[:, 1]
        cam = self._cam
        cam.lookat[:] = eye + fwd
        cam.distance = 1.0
        cam.azimuth = math.degrees(math.atan2(fwd[1], fwd[0]))
        cam.elevation = math.degrees(math.asin(float(np.clip(fwd[2], -1.0, 1.0))))
        scn = self._r.scene
        # No shadows or reflections (the ray caster has neither).
        scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._r.update_scene(data, cam)
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        n = self.near
        for v in range(2):
            gc = scn.camera[v]
            gc.pos[:] = eye
            gc.forward[:] = fwd
            gc.up[:] = up
            gc.frustum_near = n
            gc.frustum_far = self.far
            gc.frustum_top = n * cy / fy
            gc.frustum_bottom = -n * (H - cy) / fy
            gc.frustum_center = n * (0.5 * W - cx) / fx
            gc.frustum_width = n * W / (2.0 * fx)
            gc.orthographic = 0
        for i in range(scn.nlight):
            if scn.lights[i].headlight:
                scn.lights[i].pos[:] = eye
                scn.lights[i].dir[:] = fwd

    def render(self, data: mujoco.MjData, rig: Rig) -> GLObs:
        """Renders every view of ``rig`` for the poses in ``data`` (run mj_forward/mj_kinematics first)."""
        K = np.asarray(rig.K, np.float64)
        c2w = np.asarray(rig.cam2world, np.float64)
        validate_rig(K, c2w)
        if self._r is None:
            raise RuntimeError("GLRenderer used after close()")
        V, H, W = K.shape[0], self.height, self.width
        rgb = np.zeros((V, H, W, 3), np.float32)
        depth = np.zeros((V, H, W), np.float32)
        seg = np.full((V, H, W), -1, np.int32)
        r = self._r
        for v in range(V):
            _check_K(K[v], v)
            self._set_view(data, K[v], c2w[v])
            r.disable_depth_rendering()
            r.disable_segmentation_rendering()
            rgb[v] = r.render().astype(np.float32) / 255.0
            r.enable_depth_rendering()
            dist = r.render().astype(np.float32)  # linear z-depth; far plane where nothing was drawn
            r.disable_depth_rendering()
            r.enable_segmentation_rendering()
            s = r.render()
            r.disable_segmentation_rendering()
            is_geom = s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
            seg[v] = np.where(is_geom, s[..., 0], -1)
            depth[v] = np.where((dist < self.far * (1.0 - 1e-4)) & (seg[v] >= 0), dist, 0.0)
        return GLObs(rgb=rgb, depth=depth, seg=seg)

    def render_rgb(self, data: mujoco.MjData, rig: Rig) -> np.ndarray:
        """(V,H,W,3) uint8 RGB only (for benchmarks)."""
        K = np.asarray(rig.K, np.float64)
        c2w = np.asarray(rig.cam2world, np.float64)
        validate_rig(K, c2w)
        out = np.zeros((K.shape[0], self.height, self.width, 3), np.uint8)
        for v in range(K.shape[0]):
            _check_K(K[v], v)
            self._set_view(data, K[v], c2w[v])
            self._r.render(out=out[v])
        return out

    def render_depth(self, data: mujoco.MjData, rig: Rig) -> np.ndarray:
        """(V,H,W) float32 linear depth (far plane where nothing was hit; for benchmarks)."""
        K = np.asarray(rig.K, np.float64)
        c2w = np.asarray(rig.cam2world, np.float64)
        validate_rig(K, c2w)
        out = np.zeros((K.shape[0], self.height, self.width), np.float32)
        self._r.enable_depth_rendering()
        try:
            for v in range(K.shape[0]):
                _check_K(K[v], v)
                self._set_view(data, K[v], c2w[v])
                self._r.render(out=out[v])
        finally:
            self._r.disable_depth_rendering()
        return out


def render_gl(model: mujoco.MjModel, data: mujoco.MjData, rig: Rig, height: int, width: int) -> GLObs:
    """One-shot helper: GLRenderer(model, height, width).render(data, rig), closing the context."""
    with GLRenderer(model, height, width) as r:
        return r.render(data, rig)


# Errors that mean "no OpenGL context can be made here" (no EGL device or driver, no GL library): mujoco's EGL
# backend raises ImportError / RuntimeError with "EGL" in the message, MuJoCo itself a FatalError from gladLoadGL.
_NO_GL_ERRORS = (ImportError, RuntimeError, mujoco.FatalError)


def gl_unavailable() -> str | None:
    """Why MuJoCo's OpenGL renderer cannot run in this process (the error creating a 4 x 4 context for a one-sphere
    model), or None when it can. Only context-creation errors that name (E)GL count; any other error propagates."""
    model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom type="sphere" size="0.1"/></worldbody></mujoco>')
    try:
        GLRenderer(model, 4, 4).close()
    except _NO_GL_ERRORS as e:
        if "GL" not in str(e):
            raise
        return f"{type(e).__name__}: {e}"
    return None
