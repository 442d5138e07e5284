"""Ground truth from a mesh scene: RGB-D views, exact surface distances, free space.

- :class:`RGBDRenderer` renders RGB and z-depth with pyrender (offscreen EGL), one OpenGL context
  per scene reused for every view, exactly consistent with :class:`raem_jax.Camera` (docs/method.md#conventions).
- :func:`surface_distance` is the exact closest-point distance to the mesh triangles, without
  the floor faces by default (docs/method.md#risk): the ground truth ``d_hat_k`` of the evaluation.
- :func:`free_space` and :func:`supported` say where a camera may stand; the candidate poses built
  on them are in :mod:`raem_jax.candidates`.

Choices the paper leaves open (also in ``docs/groundtruth.md``):

- Color is rendered **unlit** by default (``lighting="flat"``): the stored vertex/face colors or
  texture, unchanged. Procedural scenes bake a fixed Lambertian shading into their colors and
  scanned meshes (Matterport3D, Replica) carry baked lighting, so a surface looks the same from
  every view, as a map with view-independent Gaussian colors assumes. ``lighting="lit"`` adds
  pyrender's PBR shading under fixed world lights, for meshes without baked shading.
- Both sides of every triangle are drawn (no back-face culling), as ray casting hits both sides.
- The multisample depth offset is measured once per renderer on a calibration plane (see
  :func:`measure_depth_sample_offset`); the depth pass is rendered with the principal point moved
  by that offset and the color pass with the true principal point.
"""

from __future__ import annotations

import os
import threading

import numpy as np
import trimesh
from jaxtyping import ArrayLike, Bool, Float, Real, UInt8

from ._checks import NestedList
from .camera import Camera
from .scenes import FLOOR_MARGIN, Scene
from .scenes import _geometry as geometry

__all__ = [
    "RGBDRenderer",
    "measure_depth_sample_offset",
    "surface_distance",
    "free_space",
    "supported",
    "CAMERA_HEIGHTS",
    "CLEARANCE",
]

#: Camera-robot heights above the floor for candidate poses (meters, docs/method.md#candidate-poses).
CAMERA_HEIGHTS = (0.5, 2.0)
#: Free-space clearance of candidate poses (meters, docs/method.md#candidate-poses).
CLEARANCE = 0.2

# One EGL context at a time: pyrender's contexts are made current on the calling thread.
_GL_LOCK = threading.RLock()


# pyrender.RenderFlags.FLAT | SKIP_CULL_FACES (kept numeric so that importing this module needs no GL).
_DEPTH_FLAGS = 4096 | 1024


def _pyrender():
    """Import pyrender for offscreen EGL rendering (respects a PYOPENGL_PLATFORM set by the user)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyrender

    return pyrender


def _pyrender_mesh(pyrender, mesh: trimesh.Trimesh, *, lit: bool):
    """A pyrender mesh with flat (per-face) normals, opaque two-sided materials and precomputed bounds.

    pyrender 0.1.45 computes ``Mesh.bounds`` with ``np.infty``, which NumPy 2 removed; setting the
    bounds here avoids that path (``Scene.bounds`` and shadow set-up call it).
    """
    pm = pyrender.Mesh.from_trimesh(mesh, smooth=False)
    for prim in pm.primitives:
        mat = prim.material
        mat.alphaMode = "OPAQUE"
        mat.doubleSided = True
        if lit and hasattr(mat, "metallicFactor"):
            mat.metallicFactor = 0.0
            mat.roughnessFactor = 1.0
    pm._bounds = np.asarray(mesh.bounds, dtype=np.float64).copy()
    return pm


class RGBDRenderer:
    """Ground-truth RGB-D views of a scene (docs/method.md#scenes): ``render(camera) -> (rgb uint8, z-depth float32)``.

    One pyrender ``OffscreenRenderer`` (one EGL context) serves every view; the viewport follows the
    camera's image size. Depth is z-depth in meters with 0 where no surface is hit (or beyond
    ``camera.far``). Use as a context manager or call :meth:`close` to free the context.
    """

    def __init__(self, scene: Scene | trimesh.Trimesh, *, lighting: str = "flat", bg_color=(0, 0, 0)):
        if lighting not in ("flat", "lit"):
            raise ValueError(f"RGBDRenderer: lighting must be 'flat' or 'lit', got {lighting!r}")
        mesh = scene.mesh if isinstance(scene, Scene) else scene
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError("RGBDRenderer: need a Scene or a non-empty trimesh.Trimesh")
        pyrender = self._pr = _pyrender()
        self.lighting = lighting
        self._flags_color = pyrender.RenderFlags.SKIP_CULL_FACES
        if lighting == "flat":
            self._flags_color |= pyrender.RenderFlags.FLAT
        # Not RenderFlags.DEPTH_ONLY: in pyrender 0.1.45 that path always culls back faces (it ignores
        # SKIP_CULL_FACES and doubleSided), unlike ray casting; a flat color pass draws both sides.
        self._flags_depth = _DEPTH_FLAGS
        bg = np.asarray(list(bg_color) + [0.0], dtype=np.float64)[:4] / (255.0 if max(bg_color) > 1 else 1.0)
        self._scene = pyrender.Scene(ambient_light=np.full(3, 0.35 if lighting == "lit" else 0.0), bg_color=bg)
        self._scene.add(_pyrender_mesh(pyrender, mesh, lit=lighting == "lit"))
        if lighting == "lit":  # fixed world lights (not a head light), so shading is view-independent
            for direction, intensity in (((0.35, 0.55, 0.76), 2.5), ((-0.6, -0.3, 0.5), 1.0)):
                self._scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=intensity),
                                pose=_light_pose(np.asarray(direction, float)))
        self._camera = pyrender.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=0.01, zfar=100.0)
        self._camera_node = self._scene.add(self._camera, pose=np.eye(4))
        with _GL_LOCK:
            self._renderer = pyrender.OffscreenRenderer(64, 64)
        self._closed = False
        try:
            #: Offset (columns, rows) in pixels of the depth sample from the pixel center, measured here.
            self.depth_offset: tuple[float, float] = measure_depth_sample_offset(self._renderer)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Free the OpenGL context (idempotent); other renderers in the process keep working."""
        if not getattr(self, "_closed", True):
            with _GL_LOCK:
                _delete_offscreen(self._renderer)
            self._closed = True

    def __enter__(self) -> "RGBDRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: the context may already be gone
            pass

    # ------------------------------------------------------------------ rendering
    def _set_camera(self, camera: Camera, shift: tuple[float, float]) -> None:
        c = self._camera
        c.fx, c.fy = float(camera.fx), float(camera.fy)
        c.cx, c.cy = float(camera.cx) + shift[0], float(camera.cy) + shift[1]
        c.znear, c.zfar = float(camera.near), float(camera.far)
        self._scene.set_pose(self._camera_node, np.asarray(camera.c2w_opengl(), dtype=np.float64))

    def render(self, camera: Camera) -> tuple[UInt8[np.ndarray, "h w 3"], Float[np.ndarray, "h w"]]:
        """RGB (H, W, 3) uint8 and z-depth (H, W) float32 (0 = no hit) of one camera."""
        if self._closed:
            raise ValueError("RGBDRenderer.render: the renderer has been closed")
        if not isinstance(camera, Camera):
            raise ValueError(f"RGBDRenderer.render: expected a Camera, got {type(camera).__name__}")
        if camera.batch_shape != ():
            raise ValueError(f"RGBDRenderer.render: expected one camera, got a batch {camera.batch_shape}; use render_many")
        w2c = np.asarray(camera.w2c, dtype=np.float64)
        if not np.all(np.isfinite(w2c)):
            raise ValueError("RGBDRenderer.render: camera pose contains NaN or inf")
        rot = w2c[:3, :3]
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) <= 0:
            raise ValueError("RGBDRenderer.render: camera w2c is not a rigid transform (rotation not orthonormal)")
        r = self._renderer
        with _GL_LOCK:
            if (r.viewport_width, r.viewport_height) != (camera.width, camera.height):
                r.viewport_width, r.viewport_height = camera.width, camera.height
            du, dv = self.depth_offset
            self._set_camera(camera, (0.0, 0.0))
            color, depth = r.render(self._scene, flags=self._flags_color)
            if abs(du) > 1e-4 or abs(dv) > 1e-4:  # depth in its own pass, sample moved to the pixel center
                self._set_camera(camera, (du, dv))
                _, depth = r.render(self._scene, flags=self._flags_depth)
        rgb = np.ascontiguousarray(color[..., :3], dtype=np.uint8)
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        depth[~np.isfinite(depth)] = 0.0
        return rgb, depth

    def render_many(self, cameras: Camera) -> tuple[UInt8[np.ndarray, "c h w 3"], Float[np.ndarray, "c h w"]]:
        """Render a stacked camera (batch C) or a list of cameras: RGB (C, H, W, 3), depth (C, H, W)."""
        from .camera import unstack_cameras

        cams = list(cameras) if isinstance(cameras, (list, tuple)) else unstack_cameras(cameras)
        out = [self.render(c) for c in cams]
        return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])


def _delete_offscreen(renderer) -> None:
    """Free an OffscreenRenderer without ``eglTerminate``.

    pyrender 0.1.45's ``OffscreenRenderer.delete`` terminates the EGL display, which every context
    of the process shares, so deleting one renderer breaks all others (``eglMakeCurrent`` fails
    with EGL_BAD_DISPLAY). Here only this renderer's GL objects and context are destroyed.
    """
    platform = getattr(renderer, "_platform", None)
    if platform is None:
        return
    if type(platform).__name__ != "EGLPlatform":  # other platforms: pyrender's own clean-up
        renderer.delete()
        return
    from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglDestroyContext, eglMakeCurrent

    platform.make_current()
    renderer._renderer.delete()
    display, context = platform._egl_display, platform._egl_context
    eglMakeCurrent(display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)
    if context is not None:
        eglDestroyContext(display, context)
    platform._egl_context = None
    platform._egl_display = None
    renderer._renderer = None
    renderer._platform = None


def _light_pose(direction: np.ndarray) -> np.ndarray:
    """Pose of a pyrender directional light shining along ``-direction`` (it shines along its -z)."""
    z = direction / np.linalg.norm(direction)
    x = np.cross((0.0, 0.0, 1.0), z)
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0])
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    return pose


def measure_depth_sample_offset(renderer, *, size: int = 128) -> tuple[float, float]:
    """Where pyrender's depth read-back samples a pixel: offset (columns, rows) in pixels from its center.

    pyrender resolves its 4x multisampled depth buffer by keeping one sample (docs/method.md#scenes). Two
    calibration planes, tilted along the image x and y axes, are rendered with an unshifted
    camera; their inverse depth is linear in the pixel coordinate, so the mean difference to the
    exact inverse depth at pixel centers, over the slope, is the sample offset. The offset is a
    property of the driver's sample pattern, independent of image size; a value within 0.01 px of
    the 1/16-pixel grid of standard sample patterns is snapped to it (Mesa: (-0.125, +0.375)).
    """
    pr = _pyrender()
    f, c = size / 2.0, size / 2.0
    z0, tilt = 1.0, 0.5  # plane z = z0 + tilt * x (camera frame): depths 0.67 to 2 m
    s = np.arange(size) + 0.5
    offsets = []
    for axis in (0, 1):
        # the tilted coordinate spans [-0.9, 3] (depth 0.55 to 2.5 m), the other [-3, 3]: beyond the 90 deg view
        lo, hi = np.array([-3.0, -3.0]), np.array([3.0, 3.0])
        lo[axis], hi[axis] = -0.9, 3.0
        corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        pts = np.column_stack([corners, np.zeros(4)])
        pts[:, 2] = z0 + tilt * pts[:, axis]  # OpenCV camera frame: x right, y down, z forward
        gl = pts * np.array([1.0, -1.0, -1.0])  # the same points in the OpenGL camera frame
        plane = trimesh.Trimesh(gl, [[0, 1, 2], [0, 2, 3]], process=False)
        scene = pr.Scene(bg_color=np.zeros(4))
        scene.add(_pyrender_mesh(pr, plane, lit=False))
        scene.add(pr.IntrinsicsCamera(f, f, c, c, znear=0.01, zfar=100.0), pose=np.eye(4))
        with _GL_LOCK:
            renderer.viewport_width, renderer.viewport_height = size, size
            _, depth = renderer.render(scene, flags=_DEPTH_FLAGS)
        if not np.all(depth > 0):
            raise RuntimeError("measure_depth_sample_offset: the calibration plane does not cover the image")
        inv = 1.0 / depth.astype(np.float64)
        inv = inv.mean(axis=axis)  # average over the untilted image axis: a function of the tilted one
        # exact: 1/z(p) = (1 - tilt * (p - c) / f) / z0 at continuous pixel coordinate p
        slope = -tilt / (f * z0)
        exact = (1.0 - tilt * (s - c) / f) / z0
        offsets.append(float(np.mean(inv - exact) / slope))
    # Sample positions lie on the 1/16-pixel grid of the standard MSAA patterns: snap within 0.01 px.
    du, dv = (round(o * 16) / 16 if abs(o * 16 - round(o * 16)) < 0.16 else o for o in offsets)
    if not (abs(du) <= 0.5 and abs(dv) <= 0.5):
        raise RuntimeError(f"measure_depth_sample_offset: implausible depth sample offset ({du:.3f}, {dv:.3f}) px")
    return du, dv


# --------------------------------------------------------------------------- geometry queries
def _points(points, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise ValueError(f"{name}: points must have shape (..., 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name}: points contain NaN or inf")
    return p


def surface_distance(
    scene: Scene, points: Real[ArrayLike, "*n 3"] | NestedList, *, include_floor: bool = False, floor_margin: float = FLOOR_MARGIN
) -> Float[np.ndarray, "*n"]:
    """Exact distance from each point to the scene's surface (closest point on the triangles).

    By default the floor faces (all vertices at or below ``floor_height + floor_margin``, docs/method.md#risk)
    are left out: the ground-truth obstacle distance ``d_hat_k`` of the evaluation. Returns float64.
    """
    p = _points(points, "surface_distance")
    mesh = scene.mesh if include_floor else scene.obstacle_mesh(floor_margin)
    return geometry.closest_distance(mesh, p.reshape(-1, 3)).reshape(p.shape[:-1])


def free_space(scene: Scene, points: Real[ArrayLike, "*n 3"] | NestedList, clearance: float = CLEARANCE) -> Bool[np.ndarray, "*n"]:
    """Points at least ``clearance`` from every surface, floor included (no inside test: scans are not watertight)."""
    if not (np.isfinite(clearance) and clearance >= 0):
        raise ValueError(f"free_space: clearance must be a non-negative number, got {clearance}")
    return surface_distance(scene, points, include_floor=True) >= clearance


def supported(scene: Scene, points: Real[ArrayLike, "*n 3"] | NestedList, floor_margin: float = FLOOR_MARGIN) -> Bool[np.ndarray, "*n"]:
    """Points above the floor whose straight drop first meets a floor face: a robot can stand below them.

    This keeps candidate poses inside the scene (outside a room there is no floor) and off tables
    and shelves, without an inside test.
    """
    p = _points(points, "supported")
    flat = p.reshape(-1, 3)
    down = np.broadcast_to(np.array([0.0, 0.0, -1.0]), flat.shape)
    _, face = geometry.first_hits(scene.mesh, flat, down)
    floor = scene.floor_faces(floor_margin)
    ok = (face >= 0) & (flat[:, 2] > scene.floor_height)
    ok[ok] = floor[face[ok]]
    return ok.reshape(p.shape[:-1])
