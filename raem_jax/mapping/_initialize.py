"""New Gaussians from an RGB-D view (docs/method.md#mapping): the first view's unprojection and later views' densification.

:func:`unproject` turns pixels of an RGB-D view into one Gaussian each: center
``x = (u + 0.5 - cx) z / fx``, ``y = (v + 0.5 - cy) z / fy`` in the camera frame (pixel index
(u, v), z-depth z), moved to the world frame; color from the pixel; ``sigma = stride z / f_mean``
(the footprint of the ``stride x stride`` pixels it stands for; one pixel at stride 1); opacity
logit 0. :func:`densify_mask` picks the pixels of a new view that the map does not explain yet.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Float, UInt8

from ..camera import Camera
from ..gaussians import Gaussians

__all__ = ["back_project", "densify_mask", "unproject"]


def back_project(camera: Camera, u, v, z) -> Float[np.ndarray, "... 3"]:
    """World points (float64) of pixel indices ``(u, v)`` at z-depth ``z``: the mapping's
    ``x = (u + 0.5 - cx) z / fx``, ``y = (v + 0.5 - cy) z / fy`` in the camera frame, moved to the world."""
    u, v, z = (np.asarray(a, dtype=np.float64) for a in (u, v, z))
    fx, fy, cx, cy = (float(np.asarray(x)) for x in (camera.fx, camera.fy, camera.cx, camera.cy))
    pc = np.stack([(u + 0.5 - cx) * z / fx, (v + 0.5 - cy) * z / fy, z], -1)
    c2w = np.asarray(camera.c2w, dtype=np.float64)
    return pc @ c2w[:3, :3].T + c2w[:3, 3]


def unproject(
    rgb: UInt8[np.ndarray, "h w 3"] | Float[np.ndarray, "h w 3"],
    depth: Float[np.ndarray, "h w"],
    camera: Camera,
    *,
    stride: int = 1,
    mask: Bool[np.ndarray, "h w"] | None = None,
    capacity: int | str | None = None,
    dtype=None,
    floor: Bool[np.ndarray, "h w"] | None = None,
) -> Gaussians:
    """One Gaussian per valid depth pixel (every ``stride``-th pixel in each axis), the first view's initialization.

    **Arguments:**

    - ``rgb``: uint8 (scaled to [0, 1]) or float in [0, 1].
    - ``depth``: z-depth in meters; 0 (or non-finite) is invalid and never unprojected.
    - ``camera``: the view's camera (one, not a batch).
    - ``stride``: keep every ``stride``-th pixel in each axis; sigma grows with it.
    - ``mask``: only pixels where it is True (on the full-resolution grid).
    - ``capacity``: pad the result with inactive slots (``"bucket"``: the next capacity bucket).
    - ``floor``: the pixels that see the floor (:func:`~raem_jax.mapping.floor_pixels`); the
      Gaussians born there are labelled floor. None: the result carries no labels.

    **Returns:** the new :class:`~raem_jax.Gaussians`, in row-major pixel order.
    """
    rgb = np.asarray(rgb)
    depth = np.asarray(depth, dtype=np.float64)
    h, w = camera.height, camera.width
    if camera.batch_shape:
        raise ValueError("unproject: expected one camera, got a batch")
    if rgb.shape != (h, w, 3) or depth.shape != (h, w):
        raise ValueError(f"unproject: rgb {rgb.shape} / depth {depth.shape} do not match the camera's {h} x {w}")
    for name, m in (("mask", mask), ("floor", floor)):
        if m is not None and np.shape(m) != (h, w):
            raise ValueError(f"unproject: {name} {np.shape(m)} does not match the camera's {h} x {w}")
    if not (isinstance(stride, (int, np.integer)) and stride >= 1):
        raise ValueError(f"unproject: stride must be a positive integer, got {stride!r}")
    color = rgb.astype(np.float64) / 255.0 if rgb.dtype == np.uint8 else rgb.astype(np.float64)
    vv, uu = np.mgrid[0:h:stride, 0:w:stride]
    z = depth[vv, uu]
    ok = np.isfinite(z) & (z > 0)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)[vv, uu]
    uu, vv, z = uu[ok], vv[ok], z[ok]
    means = back_project(camera, uu, vv, z)
    sigmas = stride * z / (0.5 * (float(np.asarray(camera.fx)) + float(np.asarray(camera.fy))))
    labels = None if floor is None else np.asarray(floor, bool)[vv, uu]
    return Gaussians.create(means, sigmas, None, color[vv, uu], capacity=capacity, dtype=dtype, floor=labels)


def densify_mask(
    silhouette: Float[np.ndarray, "h w"],
    rendered_depth: Float[np.ndarray, "h w"],
    depth: Float[np.ndarray, "h w"],
    *,
    silhouette_threshold: float = 0.5,
    depth_error_factor: float = 50.0,
    depth_error_cap: float | None = None,
) -> Bool[np.ndarray, "h w"]:
    """The pixels of a new view to add Gaussians at (docs/method.md#mapping), as SplaTAM does.

    A valid pixel (observed depth > 0) qualifies where the map's silhouette is below
    ``silhouette_threshold``, or where the map's surface lies behind the observation: rendered
    depth (``sum w z``) greater than the observed depth by more than ``depth_error_factor`` times
    the median absolute depth error over the valid pixels. Invalid pixels never qualify.

    ``depth_error_cap`` (meters; ``None``, SplaTAM's uncapped rule, by default) caps that threshold. When most
    of a view sees new surfaces in front of the map, the median error is itself one of them and the
    uncapped threshold admits none (``docs/mapping.md``).
    """
    depth = np.asarray(depth, dtype=np.float64)
    rendered = np.asarray(rendered_depth, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return valid
    error = np.where(valid, np.abs(rendered - depth), 0.0)
    median = float(np.median(error[valid]))
    threshold = depth_error_factor * median
    if depth_error_cap is not None:
        threshold = min(threshold, float(depth_error_cap))
    behind = (rendered > depth) & (error > threshold)
    return valid & ((np.asarray(silhouette) < silhouette_threshold) | behind)
