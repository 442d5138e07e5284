"""Pinhole cameras in the OpenCV convention (docs/method.md#conventions).

A :class:`Camera` holds intrinsics ``fx, fy, cx, cy`` (pixels) as float leaves, the 4x4
world-to-camera matrix ``w2c`` as a leaf, and the static image size and clip range. The camera
frame is OpenCV's: x right, y down, z forward. Pixel ``(u, v)`` has its center at
``(u + 0.5, v + 0.5)``, as in the 3DGS rasterizers.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import check_positive_int, float_leaf, is_traced

__all__ = [
    "Camera",
    "look_at",
    "stack_cameras",
    "unstack_cameras",
    "OPENGL_FROM_OPENCV",
]

#: ``c2w_gl = c2w_cv @ OPENGL_FROM_OPENCV`` (flip y and z), docs/method.md#conventions.
OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


class Camera(eqx.Module):
    """A pinhole camera: intrinsics in pixels, world-to-camera pose, static image size."""

    fx: Float[Array, "*batch"] = eqx.field(converter=float_leaf)
    fy: Float[Array, "*batch"] = eqx.field(converter=float_leaf)
    cx: Float[Array, "*batch"] = eqx.field(converter=float_leaf)
    cy: Float[Array, "*batch"] = eqx.field(converter=float_leaf)
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    w2c: Float[Array, "*batch 4 4"] = eqx.field(converter=float_leaf)
    near: float = eqx.field(static=True, default=0.01)
    far: float = eqx.field(static=True, default=100.0)

    def __check_init__(self):
        if not (isinstance(self.width, (int, np.integer)) and isinstance(self.height, (int, np.integer))):
            raise ValueError(f"Camera: width and height must be integers, got {self.width!r}, {self.height!r}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"Camera: image size must be positive, got {self.width} x {self.height}")
        if not (0.0 < float(self.near) < float(self.far)):
            raise ValueError(f"Camera: need 0 < near < far, got near={self.near}, far={self.far}")
        if self.w2c.shape[-2:] != (4, 4):
            raise ValueError(f"Camera: w2c must have shape (..., 4, 4), got {self.w2c.shape}")
        leaves = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "w2c": self.w2c}
        for name, leaf in leaves.items():
            if not is_traced(leaf) and not bool(np.all(np.isfinite(np.asarray(leaf)))):
                raise ValueError(f"Camera: {name} contains NaN or inf")
        for name in ("fx", "fy"):
            leaf = leaves[name]
            if not is_traced(leaf) and not bool(np.all(np.asarray(leaf) > 0)):
                raise ValueError(f"Camera: focal length {name} must be positive, got {np.asarray(leaf)}")

    # ------------------------------------------------------------------ geometry
    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading shape of a stacked camera (``()`` for a single one)."""
        return tuple(self.w2c.shape[:-2])

    @property
    def rotation(self) -> Float[Array, "*batch 3 3"]:
        """World-to-camera rotation R (x_cam = R x_world + t)."""
        return self.w2c[..., :3, :3]

    @property
    def translation(self) -> Float[Array, "*batch 3"]:
        """World-to-camera translation t."""
        return self.w2c[..., :3, 3]

    @property
    def c2w(self) -> Float[Array, "*batch 4 4"]:
        """Camera-to-world matrix (OpenCV axes), the rigid inverse of ``w2c``."""
        rt = jnp.swapaxes(self.rotation, -1, -2)
        t = -jnp.einsum("...ij,...j->...i", rt, self.translation)
        top = jnp.concatenate([rt, t[..., None]], axis=-1)
        bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], self.w2c.dtype), top.shape[:-2] + (1, 4))
        return jnp.concatenate([top, bottom], axis=-2)

    @property
    def position(self) -> Float[Array, "*batch 3"]:
        """Camera center in world coordinates (meters)."""
        return self.c2w[..., :3, 3]

    @property
    def intrinsics(self) -> Float[Array, "*batch 3 3"]:
        """The 3x3 intrinsics matrix K (pixel centers at +0.5, docs/method.md#conventions)."""
        z = jnp.zeros_like(self.fx)
        o = jnp.ones_like(self.fx)
        rows = [
            jnp.stack([self.fx, z, self.cx], -1),
            jnp.stack([z, self.fy, self.cy], -1),
            jnp.stack([z, z, o], -1),
        ]
        return jnp.stack(rows, -2)

    def c2w_opengl(self) -> Float[Array, "*batch 4 4"]:
        """Camera-to-world matrix in the OpenGL convention (x right, y up, z backward), as pyrender uses."""
        return self.c2w @ jnp.asarray(OPENGL_FROM_OPENCV, self.w2c.dtype)

    def world_to_camera(self, points: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
        """Transform world points (meters) into this camera's OpenCV frame."""
        return points @ self.rotation.T + self.translation

    def project(self, points: Float[Array, "... 3"]) -> tuple[Float[Array, "... 2"], Float[Array, "..."]]:
        """Pixel coordinates ``(u, v)`` (continuous, centers at +0.5) and z-depth of world points."""
        pc = self.world_to_camera(points)
        z = pc[..., 2]
        u = self.fx * pc[..., 0] / z + self.cx
        v = self.fy * pc[..., 1] / z + self.cy
        return jnp.stack([u, v], -1), z

    def pixel_rays(self, *, normalize: bool = True) -> tuple[Float[Array, "h w 3"], Float[Array, "h w 3"]]:
        """World-frame ray origins and directions through every pixel center.

        With ``normalize=False`` a direction has unit camera-z component, so the ray parameter of
        a hit is its z-depth; otherwise directions have unit length.
        """
        dtype = self.w2c.dtype
        u = jnp.arange(self.width, dtype=dtype) + 0.5
        v = jnp.arange(self.height, dtype=dtype) + 0.5
        uu, vv = jnp.meshgrid(u, v, indexing="xy")
        d_cam = jnp.stack([(uu - self.cx) / self.fx, (vv - self.cy) / self.fy, jnp.ones_like(uu)], -1)
        d_world = d_cam @ self.rotation  # R^T d, row form
        if normalize:
            d_world = d_world / jnp.linalg.norm(d_world, axis=-1, keepdims=True)
        origins = jnp.broadcast_to(self.position, d_world.shape)
        return origins, d_world

    @classmethod
    def from_opengl(cls, c2w_gl, *, fx, fy, cx, cy, width, height, near=0.01, far=100.0) -> "Camera":
        """Build a camera from an OpenGL camera-to-world pose (e.g. a pyrender or NeRF pose)."""
        c2w_cv = np.asarray(c2w_gl, dtype=float) @ OPENGL_FROM_OPENCV
        return cls(fx, fy, cx, cy, width, height, np.linalg.inv(c2w_cv), near, far)

    def scaled(self, factor: float) -> "Camera":
        """The same view at ``factor`` times the resolution (a lower-resolution proxy for ``factor < 1``)."""
        width = int(round(self.width * factor))
        height = int(round(self.height * factor))
        if width < 1 or height < 1:
            raise ValueError(f"Camera.scaled: factor {factor} gives an empty image")
        sx, sy = width / self.width, height / self.height
        return Camera(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height, self.w2c, self.near, self.far)


def look_at(
    eye,
    target,
    up=(0.0, 0.0, 1.0),
    *,
    width: int = 256,
    height: int = 256,
    fov_deg: float = 90.0,
    near: float = 0.01,
    far: float = 100.0,
) -> Camera:
    """A camera at ``eye`` looking at ``target``, image-up (camera -y) as close to ``up`` as possible.

    Horizontal field of view ``fov_deg``, square pixels (fy = fx), principal point at the image
    center. ``eye == target``, a forward direction parallel to ``up`` or an image size that is not
    a positive integer is a ``ValueError``.
    """
    width, height = check_positive_int("look_at", "width", width), check_positive_int("look_at", "height", height)
    eye = np.asarray(eye, dtype=float)
    target = np.asarray(target, dtype=float)
    up = np.asarray(up, dtype=float)
    for name, arr in (("eye", eye), ("target", target), ("up", up)):
        if arr.shape != (3,):
            raise ValueError(f"look_at: {name} must have shape (3,), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"look_at: {name} contains NaN or inf: {arr}")
    if not (0.0 < fov_deg < 180.0):
        raise ValueError(f"look_at: fov_deg must be in (0, 180), got {fov_deg}")
    forward = target - eye
    dist = np.linalg.norm(forward)
    if dist <= 1e-12:
        raise ValueError("look_at: eye and target coincide, the viewing direction is undefined")
    forward = forward / dist
    up_norm = np.linalg.norm(up)
    if up_norm <= 1e-12:
        raise ValueError("look_at: up must be a non-zero vector")
    right = np.cross(forward, up / up_norm)
    if np.linalg.norm(right) <= 1e-9:
        raise ValueError("look_at: forward direction is parallel to up, the image orientation is undefined")
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward])  # rows: camera x, y, z axes in world
    w2c = np.eye(4)
    w2c[:3, :3] = rot
    w2c[:3, 3] = -rot @ eye
    fx = 0.5 * width / np.tan(np.deg2rad(fov_deg) / 2.0)
    return Camera(fx, fx, width / 2.0, height / 2.0, width, height, w2c, near, far)


def stack_cameras(cameras: Sequence[Camera]) -> Camera:
    """Stack cameras of one image size into a batched Camera (leading axis C), for ``jax.vmap``."""
    cameras = list(cameras)
    if not cameras:
        raise ValueError("stack_cameras: need at least one camera")
    static = {(c.width, c.height, c.near, c.far) for c in cameras}
    if len(static) != 1:
        raise ValueError(f"stack_cameras: cameras differ in size or clip range: {sorted(static)}")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *cameras)


def unstack_cameras(cameras: Camera) -> list[Camera]:
    """The inverse of :func:`stack_cameras`."""
    n = cameras.batch_shape[0] if cameras.batch_shape else None
    if n is None:
        return [cameras]
    return [jax.tree.map(lambda x, i=i: x[i], cameras) for i in range(n)]
