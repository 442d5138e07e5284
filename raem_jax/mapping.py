"""Scene fitting (SPEC 5), SplaTAM-style. This module holds its first step, the initialization.

:func:`unproject` turns an RGB-D view into one Gaussian per valid depth pixel: center
``x = (u + 0.5 - cx) z / fx``, ``y = (v + 0.5 - cy) z / fy`` in the camera frame (pixel index
(u, v), z-depth z), moved to the world frame; color from the pixel; ``sigma = z / f_mean`` (one
pixel's footprint); opacity logit 0.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float, UInt8

from .camera import Camera
from .gaussians import Gaussians

__all__ = ["unproject"]


def unproject(
    rgb: UInt8[np.ndarray, "h w 3"] | Float[np.ndarray, "h w 3"],
    depth: Float[np.ndarray, "h w"],
    camera: Camera,
    *,
    stride: int = 1,
    capacity: int | str | None = None,
    dtype=None,
) -> Gaussians:
    """One Gaussian per valid depth pixel (every ``stride``-th pixel in each axis), SPEC 5's init.

    ``rgb`` is uint8 (scaled to [0, 1]) or float in [0, 1]; depth 0 (or non-finite) is invalid.
    ``capacity`` pads the result with inactive slots (``"bucket"``: the next capacity bucket).
    """
    rgb = np.asarray(rgb)
    depth = np.asarray(depth, dtype=np.float64)
    h, w = camera.height, camera.width
    if camera.batch_shape:
        raise ValueError("unproject: expected one camera, got a batch")
    if rgb.shape != (h, w, 3) or depth.shape != (h, w):
        raise ValueError(f"unproject: rgb {rgb.shape} / depth {depth.shape} do not match the camera's {h} x {w}")
    if not (isinstance(stride, (int, np.integer)) and stride >= 1):
        raise ValueError(f"unproject: stride must be a positive integer, got {stride!r}")
    color = rgb.astype(np.float64) / 255.0 if rgb.dtype == np.uint8 else rgb.astype(np.float64)
    vv, uu = np.mgrid[0:h:stride, 0:w:stride]
    z = depth[vv, uu]
    ok = np.isfinite(z) & (z > 0)
    uu, vv, z = uu[ok], vv[ok], z[ok]
    fx, fy, cx, cy = (float(np.asarray(x)) for x in (camera.fx, camera.fy, camera.cx, camera.cy))
    pc = np.stack([(uu + 0.5 - cx) * z / fx, (vv + 0.5 - cy) * z / fy, z], -1)
    c2w = np.asarray(camera.c2w, dtype=np.float64)
    means = pc @ c2w[:3, :3].T + c2w[:3, 3]
    sigmas = z / (0.5 * (fx + fy))
    return Gaussians.create(means, sigmas, None, color[vv, uu], capacity=capacity, dtype=dtype)
