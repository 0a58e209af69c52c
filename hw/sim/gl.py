"""Offscreen MuJoCo rendering of one fixed camera: colour, metric depth and geom segmentation.

:class:`GLView` owns a GL context, an ``MjrContext`` and an ``MjvScene``; every call must come
from the thread that created it (GL contexts are thread-bound); one thread may own several
(each call makes its own context current). It renders whatever model and
data it is handed, so the same code serves a camera rendering in a thread of the simulating
process and one rendering in a child process from a copy of the state
(:mod:`hw.sim.render_process`).
"""

from __future__ import annotations

import mujoco
import numpy as np
import numpy.typing as npt

from hw.types import Float32Array, UInt8Array

Int32Array = npt.NDArray[np.int32]


class GLView:
    """One camera's GL context and scene."""

    def __init__(self, model: mujoco.MjModel, cam_id: int, width: int, height: int) -> None:
        self.width, self.height = width, height
        self.gl = mujoco.GLContext(width, height)
        self.gl.make_current()
        self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_50)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        self.con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self.scene = mujoco.MjvScene(model, maxgeom=4000)
        self.opt = mujoco.MjvOption()
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.cam.fixedcamid = cam_id
        self.rect = mujoco.MjrRect(0, 0, width, height)
        self.rgb = np.empty((height, width, 3), dtype=np.uint8)
        self.raw = np.empty((height, width), dtype=np.float32)
        self.closed = False

    def update_scene(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Copy the model and data into the scene (needs no GL context)."""
        mujoco.mjv_updateScene(model, data, self.opt, None, self.cam, mujoco.mjtCatBit.mjCAT_ALL, self.scene)

    def upload_texture(self, model: mujoco.MjModel, tex: int) -> None:
        self.gl.make_current()
        mujoco.mjr_uploadTexture(model, self.con, tex)

    def render(self) -> tuple[UInt8Array, Float32Array]:
        """Colour and metric depth (metres along the optical axis, 0 where nothing was drawn)
        of the current scene, top row first; new arrays."""
        self.gl.make_current()  # one thread may draw several views
        mujoco.mjr_render(self.rect, self.scene, self.con)
        mujoco.mjr_readPixels(self.rgb, self.raw, self.rect, self.con)
        near = np.float32(self.scene.camera[0].frustum_near)
        far = np.float32(self.scene.camera[0].frustum_far)
        c_coef = -(far + near) / (far - near)
        d_coef = -(np.float32(2) * far * near) / (far - near)
        c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)
        d_coef = np.float32(-0.5) * d_coef
        raw = self.raw
        # reversed-Z buffer: float32 keeps ~1e-7 relative precision over [near, far]
        with np.errstate(divide="ignore"):
            depth = np.float32(d_coef) / (raw + np.float32(c_coef))
        depth[raw <= 0.0] = 0.0  # nothing rendered there (the far plane)
        return np.flipud(self.rgb).copy(), np.flipud(depth).copy()

    def segmentation(self) -> Int32Array:
        """Geom id per pixel (-1: no geom) of the current scene."""
        self.gl.make_current()
        flags = self.scene.flags.copy()
        try:
            self.scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
            self.scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
            mujoco.mjr_render(self.rect, self.scene, self.con)
            mujoco.mjr_readPixels(self.rgb, None, self.rect, self.con)
        finally:
            np.copyto(self.scene.flags, flags)
        img = self.rgb.astype(np.uint32)
        segid = img[:, :, 0] + (img[:, :, 1] << 8) + (img[:, :, 2] << 16)
        ngeom = int(self.scene.ngeom)
        lut = np.full(ngeom + 2, -1, dtype=np.int32)
        for i in range(ngeom):
            g = self.scene.geoms[i]
            if g.segid != -1 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = g.objid
        segid = np.minimum(segid, ngeom + 1)
        out: Int32Array = np.flipud(lut[segid]).copy()
        return out

    def close(self) -> None:
        """Free the GL resources (idempotent)."""
        if self.closed:
            return
        self.closed = True
        try:
            self.gl.make_current()
            self.con.free()
        finally:
            self.gl.free()
