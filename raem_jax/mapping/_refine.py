"""Refinement: the coarse Gaussians that a new, finer view supersedes.

A Gaussian is born with one pixel's footprint ``sigma = z / f`` of the view that created it, and
Adam on log sigma (1e-3) changes that by about 6 % in 60 iterations. The risk reads sigma
(``AV@R = d - kappa sigma``, kappa about 1.75 at eps = 0.1), so a surface first seen from far keeps
coarse Gaussians that set the risk however close a later view comes. Refinement lets the later
view replace them: before it densifies, the Gaussians it supersedes are removed, and the densify
rule (silhouette below its threshold where they stood) refills the surface with Gaussians of the
view's own footprint.

For a new view (focal length ``f``, the mean of fx and fy; observed z-depth ``D``) and an active
Gaussian ``i`` (center ``mu_i``, sigma ``sigma_i``) whose center projects to pixel ``p_i`` at
depth ``z_i`` with image radius ``r_i = f sigma_i / z_i``, write ``x_p`` for the surface point the
pixel sees and ``n_p`` for its normal (:func:`~raem_jax.mapping.surface_points`,
:func:`~raem_jax.mapping.surface_normals`). With ``c`` the refine factor (default 2), ``i`` is

- *coarse* for the view: ``D(p_i) > 0`` and ``sigma_i > c D(p_i) / f`` (more than ``c`` of the
  view's pixel footprints there);
- *whole in view*: ``z_i`` beyond the near plane and the disk of radius ``3 r_i`` around its
  projection inside the image, so every surface it stands for is one the view can refill;
- *on the surface*: ``|n_p . (mu_i - x_p)| <= 2 sigma_i``, the observed surface passes within two
  sigma of its center (measured along the ray, ``|z_i - D(p_i)|``, where the normal is undefined).

Rule ``"supersede"`` removes the Gaussians that are all three. Rule ``"naive"`` (for comparison)
removes every coarse Gaussian whose center projects into the image with ``|z_i - D(p_i)| <=
2 sigma_i``: it also removes Gaussians only partly in view (the surface outside the image is left
without them), and its distance along the ray keeps the Gaussians of a thin surface that the view
sees from below at a shallow angle (``docs/mapping.md``, "Refinement", has the measurements).

Why two sigma along the normal: behind a finer surface at distance ``d``, a coarse Gaussian ``delta``
further away has ``AV@R = d + delta - kappa sigma``, lower than the fine Gaussians' ``d - kappa
sigma_fine`` while ``delta < kappa (sigma - sigma_fine)``; two sigma covers that for
``kappa <= 2`` (``eps >= 0.05``), so no coarse Gaussian that the view resolves keeps the risk, and
a surface two sigma or more behind the observed one (a wall behind an obstacle, the far side of a
thin wall) keeps its Gaussians.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool

from .._checks import check_number
from ..frames import FrameLike
from ..gaussians import Gaussians
from ._quality import surface_normals, surface_points

__all__ = ["RULES", "superseded_by"]

#: The refinement rules (``MappingConfig.refine``): none, the naive one, the default.
RULES = ("off", "naive", "supersede")
#: The image-space extent (in image radii) that must lie inside the view.
WHOLE_RADII = 3.0
#: The surface must pass within this many sigma of a superseded Gaussian's center.
SURFACE_SIGMAS = 2.0


def superseded_by(gaussians: Gaussians, frame: FrameLike, *, rule: str = "supersede", factor: float = 2.0) -> Bool[np.ndarray, " n"]:
    """The active Gaussians that ``frame`` supersedes (the module docstring states the rules).

    **Arguments:**

    - ``gaussians``: the map before the view densifies.
    - ``frame``: the new view (z-depth with 0 = no hit, camera).
    - ``rule``: ``"supersede"``, ``"naive"`` or ``"off"`` (nothing is superseded).
    - ``factor``: the refine factor ``c`` (> 1).

    **Returns:** a boolean (N,) NumPy array, True for the Gaussians to remove (never an inactive
    slot).
    """
    if rule not in RULES:
        raise ValueError(f"superseded_by: rule must be one of {', '.join(map(repr, RULES))}, got {rule!r}")
    factor = check_number("superseded_by", "factor", factor, lo=1.0, lo_open=True)
    active = np.asarray(gaussians.active_bool)
    if rule == "off" or not active.any():
        return np.zeros(active.shape, bool)
    cam = frame.camera
    f = 0.5 * (float(np.asarray(cam.fx)) + float(np.asarray(cam.fy)))
    means = np.asarray(gaussians.means, np.float64)
    uv, z = (np.asarray(x, np.float64) for x in cam.project(gaussians.means))
    sigma = np.asarray(gaussians.sigmas, np.float64)
    depth = np.asarray(frame.depth, np.float64)
    h, w = depth.shape
    ahead = active & (z > float(cam.near))
    z_safe = np.where(ahead, z, 1.0)
    u, v = np.where(ahead, uv[:, 0], -1.0), np.where(ahead, uv[:, 1], -1.0)
    if rule == "naive":
        seen = ahead & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    else:
        r = WHOLE_RADII * f * sigma / z_safe
        seen = ahead & (u - r >= 0) & (u + r <= w) & (v - r >= 0) & (v + r <= h)
    ui = np.where(seen, np.floor(u), 0).astype(int).clip(0, w - 1)
    vi = np.where(seen, np.floor(v), 0).astype(int).clip(0, h - 1)
    observed = np.where(seen, depth[vi, ui], 0.0)
    coarse = (observed > 0) & (sigma > factor * observed / f)
    along_ray = np.abs(z_safe - observed)
    if rule == "naive":
        return seen & coarse & (along_ray <= SURFACE_SIGMAS * sigma)
    normal = surface_normals(frame)[vi, ui]
    across = np.abs(np.sum(normal * (means - surface_points(frame)[vi, ui]), axis=-1))
    gap = np.where(np.isnan(across), along_ray, across)
    return seen & coarse & (gap <= SURFACE_SIGMAS * sigma)
