"""Fast offscreen MuJoCo rendering for MetaWorld: every model in ONE OpenGL context, no multisampling, no shadows.

gymnasium's default MuJoCo renderer gives each env its own GL context at 4× multisampling with shadows and
reflections; on a software rasteriser (llvmpipe) that is ≈5–12 frames/s at 64×64. Here one process-wide GL
context (switching contexts costs more than a 64×64 frame) holds one `MjrContext` per model, and each frame is
`mjv_updateScene` + `mjr_render` + `mjr_readPixels` into a small viewport of the offscreen buffer.

Orientation: `mjr_readPixels` returns rows bottom-up; images are returned top-down like `mujoco.Renderer`.
A camera whose image "up" axis points down in the world (MetaWorld's `corner` camera, whose xyaxes give
y = (−0.2, −0.2, −1)) is additionally rotated by 180° (both axes flipped): the result is exactly what an upright
camera at the same pose renders (tests/envs/metaworld re-poses the camera to check). A vertical flip alone would
give the mirror image.
"""

from __future__ import annotations

import atexit
import logging
import weakref

import numpy as np

from vampo.envs.metaworld.gl import select_gl_backend

select_gl_backend()
logging.getLogger("OpenGL.acceleratesupport").setLevel(logging.WARNING)  # "no OpenGL_accelerate" is not news
import mujoco  # noqa: E402  (after MUJOCO_GL is chosen)

log = logging.getLogger(__name__)

_GL: dict[str, object] = {}  # the shared GL context ("ctx") once created
_LIVE: weakref.WeakSet = weakref.WeakSet()


def _gl_context():
    """The process-wide GL context, created on first use (renderers make it current before each use)."""
    if "ctx" not in _GL:
        backend = select_gl_backend() or "default (glfw)"
        make = getattr(mujoco, "GLContext", None)
        if make is None:
            raise RuntimeError(f"MuJoCo was imported with rendering disabled (MUJOCO_GL={backend})")
        try:
            ctx = make(64, 64)
            ctx.make_current()
        except Exception as e:  # any backend failure means: no rendering here
            raise RuntimeError(
                f"cannot create an OpenGL context with MUJOCO_GL={backend} ({type(e).__name__}: {e}); "
                "install EGL (libegl1) or OSMesa (libosmesa6) and set MUJOCO_GL=egl or osmesa"
            ) from e
        _GL["ctx"] = ctx
        # registered after the backend's own exit hook (EGL registers eglTerminate on its first context), so
        # it runs first: contexts are freed while the display still exists
        atexit.register(_free_all)
    return _GL["ctx"]


def gl_available() -> tuple[bool, str]:
    """(True, backend) if a GL context can be created here, else (False, why)."""
    try:
        _gl_context()
    except RuntimeError as e:
        return False, str(e)
    return True, select_gl_backend()


def _free_all() -> None:
    """Free every MjrContext, then the GL context, before the interpreter tears PyOpenGL down."""
    for r in list(_LIVE):
        r.close()
    ctx = _GL.pop("ctx", None)
    if ctx is not None:
        try:
            ctx.free()
        except Exception:  # best effort at exit
            pass


def camera_is_upside_down(model: mujoco.MjModel, data: mujoco.MjData, camera: str) -> bool:
    """Whether the camera's image-up axis (its local y) points below the horizon in the world."""
    cid = camera_id(model, camera)
    return bool(data.cam_xmat[cid].reshape(3, 3)[2, 1] < 0)  # z component of the camera's y axis


def camera_id(model: mujoco.MjModel, camera: str) -> int:
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cid < 0:
        names = [model.camera(i).name for i in range(model.ncam)]
        raise ValueError(f"camera {camera!r} not in the MetaWorld model (has {names})")
    return cid


def linear_depth(z: np.ndarray, model: mujoco.MjModel) -> np.ndarray:
    """Metric depth (m) from the reversed-Z depth buffer (`mjDEPTH_ZEROFAR`), as `mujoco.Renderer` computes it."""
    extent = model.stat.extent
    znear = np.float32(model.vis.map.znear * extent)
    zfar = np.float32(model.vis.map.zfar * extent)
    c = -(zfar + znear) / (zfar - znear)
    d = -(np.float32(2) * zfar * znear) / (zfar - znear)
    c, d = np.float32(-0.5) * c - np.float32(0.5), np.float32(-0.5) * d
    return (d / (z.astype(np.float64) + c)).astype(np.float32)


class ModelRenderer:
    """Renders one MjModel's cameras (any size up to the model's offscreen buffer) in the shared GL context.

    Sets `model.vis.quality.offsamples = 0` (no multisampling) before its MjrContext is made; shadows and
    reflections are off in its scene.
    """

    def __init__(self, model: mujoco.MjModel, max_size: int = 64):
        self._gl = _gl_context()
        self._gl.make_current()  # another renderer (e.g. gymnasium's) may have made its own context current
        self.model = model
        model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), max_size)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), max_size)
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._ids: dict[str, int] = {}
        _LIVE.add(self)

    def render(
        self, data: mujoco.MjData, camera: str, size: int, depth: bool = False, upright: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """RGB (size, size, 3) uint8, top row first, and depth (size, size) float32 in metres (or None).

        `upright=True` rotates the image by 180° (for cameras mounted upside down)."""
        if self._ctx is None:
            raise RuntimeError("render called after close")
        self._gl.make_current()  # ≈4 µs when already current; rendering in another context would fail
        cid = self._ids.get(camera)
        if cid is None:
            cid = self._ids[camera] = camera_id(self.model, camera)
        self._camera.fixedcamid = cid
        mujoco.mjv_updateScene(self.model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL,
                               self._scene)  # fmt: skip
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        rect = mujoco.MjrRect(0, 0, size, size)
        mujoco.mjr_render(rect, self._scene, self._ctx)
        rgb = np.empty((size, size, 3), np.uint8)
        z = np.empty((size, size), np.float32) if depth else None
        mujoco.mjr_readPixels(rgb, z, rect, self._ctx)
        # GL rows are bottom-up: [::-1] gives the image; upside-down cameras also flip columns (= rotate by 180°)
        rgb = rgb[:, ::-1] if upright else rgb[::-1]
        if z is not None:
            z = linear_depth(z[:, ::-1] if upright else z[::-1], self.model)
        return np.ascontiguousarray(rgb), z

    def close(self) -> None:
        if self._ctx is not None:
            try:
                self._ctx.free()
            except Exception:  # the GL context may already be gone at exit
                pass
            self._ctx = None
        _LIVE.discard(self)
