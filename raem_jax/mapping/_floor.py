"""Floor labels at creation: which pixels of a view see the floor.

A ground robot drives on the floor, so the risk leaves floor Gaussians out. Their centers' height
alone does not say which they are: a map's floor splats sit a few mm above any height margin once
fitting has moved them (or when they were born on a pixel seen at a tilt). The view that creates a
Gaussian knows better: its pixel saw a surface point ``x`` with a normal ``n``. The pixel is floor
when

    |x_z - floor_height| <= tolerance    and    n_z >= cos(max_tilt),

with ``x`` the pixel's back-projection (:func:`~raem_jax.mapping.surface_points`) and ``n`` its
surface normal from the neighbouring points (:func:`~raem_jax.mapping.surface_normals`, each
difference taken on the side with the smaller depth step), turned to face the camera
(``n . (c - x) > 0``, ``c`` the camera center), so that the top of a surface faces up and the
underside of one faces down. A pixel without depth, or whose normal is undefined (no valid
neighbour along an image axis), is not floor.

The mapper labels each new Gaussian with its pixel's value (:attr:`raem_jax.Gaussians.floor`) and
never changes the label afterwards.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool

from .._checks import check_number
from ..frames import FrameLike
from ._quality import surface_normals, surface_points

__all__ = ["floor_pixels"]


def floor_pixels(
    frame: FrameLike,
    floor_height: float,
    *,
    tolerance: float = 0.05,
    max_tilt_deg: float = 30.0,
) -> Bool[np.ndarray, "h w"]:
    """The pixels of ``frame`` whose observed surface is floor: at the floor's height and facing up.

    **Arguments:**

    - ``frame``: a view (z-depth with 0 = no hit, camera).
    - ``floor_height``: the floor's z in the world frame (m).
    - ``tolerance``: how far (m) the surface point may lie from ``floor_height``, either side.
    - ``max_tilt_deg``: the largest angle between the surface normal and straight up (+z).

    **Returns:** an (h, w) boolean array: ``|x_z - floor_height| <= tolerance`` and
    ``n_z >= cos(max_tilt)`` with the normal turned towards the camera; False where the pixel has no
    depth or no normal.
    """
    fn = "floor_pixels"
    height = check_number(fn, "floor_height", floor_height)
    tol = check_number(fn, "tolerance", tolerance, lo=0.0)
    tilt = check_number(fn, "max_tilt_deg", max_tilt_deg, lo=0.0, hi=90.0, hi_open=True)
    points = surface_points(frame)
    normals = surface_normals(frame)
    center = np.asarray(frame.camera.position, np.float64)
    known = ~np.isnan(points[..., 0]) & ~np.isnan(normals[..., 0])
    points, normals = np.nan_to_num(points), np.nan_to_num(normals)
    facing = np.sign(np.sum(normals * (center - points), axis=-1))
    up = facing * normals[..., 2]
    return known & (np.abs(points[..., 2] - height) <= tol) & (up >= np.cos(np.deg2rad(tilt)))
