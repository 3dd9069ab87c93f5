"""Offscreen rendering of the scene cameras: RGB, metric depth, semantic and instance ids.

One OpenGL context per environment; the MuJoCo render context is rebuilt when the scene is.
Depth and segmentation come from the same render pass: MuJoCo's segmentation mode writes ids as
colours and fills the depth buffer as usual, so a second pass for depth would be wasted (depth
~1.5 ms and segmentation ~1.8 ms per camera as separate passes, measured on this setup).
"""

from __future__ import annotations

import numpy as np

from geosem_common.schema import DEPTH_RANGE

# MuJoCo cameras look along -z with y up; OpenCV cameras look along +z with y down.
_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


def intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """Pinhole matrix for square pixels, principal point at the image centre.

    cx = (W - 1) / 2 so that integer pixel indices are pixel centres: pixel (u, v) sees the ray
    ((u - cx) / fx, (v - cy) / fy, 1) in OpenCV camera axes.
    """
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


class CameraRig:
    """Renders named cameras of the current model at a square resolution."""

    def __init__(self, resolution: int, cameras: tuple[str, ...]):
        import mujoco  # loaded with the first renderer, not when the CLI imports sim (about 0.5 s)

        self._mj = mujoco
        self.resolution = resolution
        self.cameras = tuple(cameras)
        self._gl = mujoco.GLContext(resolution, resolution)
        self._gl.make_current()
        self._ctx = None
        self._rect = mujoco.MjrRect(0, 0, resolution, resolution)
        self._rgb = np.empty((resolution, resolution, 3), np.uint8)
        self._ids = np.empty((resolution, resolution, 3), np.uint8)
        self._depth = np.empty((resolution, resolution), np.float32)

    def set_model(self, model, geom_class: np.ndarray, geom_instance: np.ndarray,
                  site_class: np.ndarray | None = None, site_instance: np.ndarray | None = None) -> None:
        """Attach a freshly compiled model and its per-geom class and instance tables; the sites
        MuJoCo draws are background unless per-site tables are given."""
        mj = self._mj
        self._gl.make_current()
        if self._ctx is not None:
            self._ctx.free()
        self.model = model
        self._ctx = mj.MjrContext(model, mj.mjtFontScale.mjFONTSCALE_100.value)
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        self._ctx.readDepthMap = mj.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mj.MjvScene(model, maxgeom=1000)
        self._option = mj.MjvOption()
        self._cams = {}
        for name in self.cameras:
            cam = mj.MjvCamera()
            cam.type = mj.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = model.camera(name).id
            self._cams[name] = cam
        self._geom_class = geom_class
        self._geom_instance = geom_instance
        self._near = float(model.vis.map.znear * model.stat.extent)
        self._far = float(model.vis.map.zfar * model.stat.extent)
        self._site_class, self._site_instance = site_class, site_instance
        self._geom_type = int(mj.mjtObj.mjOBJ_GEOM)  # ints: comparing to the enum is ~300x slower
        self._site_type = int(mj.mjtObj.mjOBJ_SITE)

    def intrinsics(self, name: str) -> np.ndarray:
        fovy = float(self.model.cam_fovy[self.model.camera(name).id])
        return intrinsics(fovy, self.resolution, self.resolution)

    def extrinsics(self, data, name: str) -> np.ndarray:
        """Camera-to-base transform (4, 4) in OpenCV camera axes; the base frame is the world frame."""
        cid = self.model.camera(name).id
        out = np.eye(4)
        out[:3, :3] = data.cam_xmat[cid].reshape(3, 3) @ _MJ_TO_CV
        out[:3, 3] = data.cam_xpos[cid]
        return out

    def render(self, data, name: str, rgb: bool = True, maps: bool = True) -> dict[str, np.ndarray]:
        """rgb (H, W, 3) uint8; depth (H, W) float32 m; seg (H, W) uint8; instance (H, W) int16."""
        mj = self._mj
        self._gl.make_current()
        scene = self._scene
        mj.mjv_updateScene(self.model, data, self._option, None, self._cams[name],
                           mj.mjtCatBit.mjCAT_ALL.value, scene)
        out = {}
        if rgb:
            mj.mjr_render(self._rect, scene, self._ctx)
            mj.mjr_readPixels(self._rgb, None, self._rect, self._ctx)
            out["rgb"] = np.flipud(self._rgb).copy()  # GL rows run bottom-up
        if maps:
            scene.flags[mj.mjtRndFlag.mjRND_SEGMENT] = 1
            scene.flags[mj.mjtRndFlag.mjRND_IDCOLOR] = 1
            try:
                mj.mjr_render(self._rect, scene, self._ctx)
                mj.mjr_readPixels(self._ids, self._depth, self._rect, self._ctx)
            finally:
                scene.flags[mj.mjtRndFlag.mjRND_SEGMENT] = 0
                scene.flags[mj.mjtRndFlag.mjRND_IDCOLOR] = 0
            out["depth"] = np.flipud(self._linear_depth(self._depth))
            seg, inst = self._decode_ids(np.flipud(self._ids))
            out["seg"], out["instance"] = seg, inst
        return out

    def _linear_depth(self, buf: np.ndarray) -> np.ndarray:
        """Reverse-Z depth buffer (1 at near, 0 at far) to metres along the optical axis."""
        near, far = self._near, self._far
        b = buf.astype(np.float64)
        # glFrustum's projection, remapped for reverse Z (as MuJoCo's own Renderer does):
        # z_ndc in [1, 0] <-> depth in [near, far].
        c = -(far + near) / (far - near)
        d = -(2 * far * near) / (far - near)
        c, d = -0.5 * c - 0.5, -0.5 * d
        depth = d / (b + c)
        return np.clip(depth, *DEPTH_RANGE).astype(np.float32)

    def _decode_ids(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Id colours -> scene geom index -> model geom -> (class, instance); 0 / -1 for background."""
        seg_id = ids[..., 0].astype(np.int32) | (ids[..., 1].astype(np.int32) << 8) | (
            ids[..., 2].astype(np.int32) << 16)  # (H, W): scene geom index + 1, 0 = background
        scene = self._scene
        n = scene.ngeom
        cls_of = np.zeros(n + 1, np.uint8)
        inst_of = np.full(n + 1, -1, np.int16)
        for i in range(n):
            g = scene.geoms[i]
            if g.segid >= 0 and g.objtype == self._geom_type:
                cls_of[g.segid + 1] = self._geom_class[g.objid]
                inst_of[g.segid + 1] = self._geom_instance[g.objid]
            elif g.segid >= 0 and g.objtype == self._site_type and self._site_class is not None:
                cls_of[g.segid + 1] = self._site_class[g.objid]
                inst_of[g.segid + 1] = self._site_instance[g.objid]
        seg_id = np.minimum(seg_id, n)
        return cls_of[seg_id], inst_of[seg_id]

    def close(self) -> None:
        if self._ctx is not None:
            self._gl.make_current()
            self._ctx.free()
            self._ctx = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None
