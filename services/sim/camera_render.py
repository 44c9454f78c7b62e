"""One-pass offscreen rendering of a MuJoCo camera: colour and metric depth from the same frame.

mujoco.Renderer draws the scene once per output (colour, then depth); on a CPU rasterizer
(Mesa llvmpipe under MUJOCO_GL=egl) the draw dominates the sim's cost, so this reads both
buffers of a single draw. It also renders per-pixel geom ids for the class render.
RenderWorker runs it on its own thread so that drawing overlaps the physics.
"""
from __future__ import annotations

import queue
import threading
from concurrent.futures import Future
from typing import Any, Callable, Optional

import mujoco
import numpy as np


class OffscreenCamera:
    """Owns a GL context: create, use and close it on one thread."""

    def __init__(self, model: mujoco.MjModel, camera: str, width: int, height: int, max_geom: int = 10000):
        self.model, self.width, self.height = model, width, height
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = model.camera(camera).id
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), np.uint8)
        self._depth = np.empty((height, width), np.float32)
        extent = model.stat.extent
        self._znear, self._zfar = model.vis.map.znear * extent, model.vis.map.zfar * extent

    def _draw(self, data: mujoco.MjData) -> None:
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL,
                               self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._context)

    def rgb_depth(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(RGB uint8 [H, W, 3], depth along the optical axis in metres float32 [H, W]), top row first."""
        self._draw(data)
        mujoco.mjr_readPixels(self._rgb, self._depth, self._rect, self._context)
        # The depth buffer holds window z in [0, 1] of a standard perspective projection.
        n, f = self._znear, self._zfar
        depth = (n * f / (f - self._depth.astype(np.float64) * (f - n))).astype(np.float32)
        return np.flipud(self._rgb).copy(), np.flipud(depth).copy()

    def geom_ids(self, data: mujoco.MjData) -> np.ndarray:
        """int32 [H, W]: the geom id seen at each pixel, -1 where no geom is (sky)."""
        flags = self._scene.flags
        saved = flags.copy()
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            self._draw(data)
            mujoco.mjr_readPixels(self._rgb, None, self._rect, self._context)
        finally:
            flags[:] = saved
        rgb = np.flipud(self._rgb).astype(np.int64)
        segid = rgb[..., 0] + (rgb[..., 1] << 8) + (rgb[..., 2] << 16)  # scene geom index + 1, 0 = none
        n = self._scene.ngeom
        lookup = np.full(n + 1, -1, np.int32)
        for i in range(n):
            g = self._scene.geoms[i]
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lookup[g.segid + 1] = g.objid
        segid[(segid < 0) | (segid > n)] = 0
        return lookup[segid]

    def close(self) -> None:
        if self._gl is not None:
            self._gl.make_current()
            self._context.free()
            self._gl.free()
            self._gl = None


class RenderWorker:
    """A thread that owns an OffscreenCamera and renders snapshots of the robot's state.

    MuJoCo's rendering calls release the GIL, so frames are drawn while the physics thread goes
    on stepping and publishing. Each job carries its own copy of qpos; the worker poses its own
    MjData with it (kinematics only), so no state is shared between the threads.
    """

    def __init__(self, model: mujoco.MjModel, camera: str, width: int, height: int):
        self.model = model
        self._data = mujoco.MjData(model)
        self._jobs: "queue.Queue[Optional[tuple]]" = queue.Queue()
        self._started = threading.Event()
        self._error: Optional[BaseException] = None
        self._thread = threading.Thread(target=self._run, args=(camera, width, height), name="sim:render", daemon=True)
        self._thread.start()
        self._started.wait()
        if self._error is not None:
            raise RuntimeError(f"offscreen rendering is unavailable: {self._error}") from self._error

    def _run(self, camera: str, width: int, height: int) -> None:
        try:
            cam = OffscreenCamera(self.model, camera, width, height)
        except BaseException as exc:  # no GL: reported to the constructor
            self._error = exc
            self._started.set()
            return
        self._started.set()
        try:
            while True:
                job = self._jobs.get()
                if job is None:
                    return
                fn, qpos, future = job
                if not future.set_running_or_notify_cancel():
                    continue
                try:
                    self._data.qpos[:] = qpos
                    mujoco.mj_kinematics(self.model, self._data)
                    mujoco.mj_camlight(self.model, self._data)
                    future.set_result(fn(cam, self._data))
                except BaseException as exc:
                    future.set_exception(exc)
        finally:
            cam.close()

    def submit(self, fn: Callable[[OffscreenCamera, mujoco.MjData], Any], qpos: np.ndarray) -> Future:
        """Run fn(camera, data posed at qpos) on the render thread."""
        future: Future = Future()
        self._jobs.put((fn, np.array(qpos, copy=True), future))
        return future

    def close(self) -> None:
        if self._thread.is_alive():
            self._jobs.put(None)
            self._thread.join(timeout=10)
