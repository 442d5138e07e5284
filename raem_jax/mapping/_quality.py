"""How well a fitted map reproduces a captured view, and how well the training views sampled its surfaces.

:func:`view_quality` renders the map from a view's camera and compares: color PSNR, and the L1 of
the rendered depth ``D = sum w z`` (what the loss fits) and of the expected depth ``D / S``
(``S`` the silhouette: the depth of the surface a pixel sees; the two differ by ``(1 - S) D / S``
where the map covers a pixel only partly).

:func:`surface_sampling` says, for every pixel of a view, how frontally any training view saw the
surface point that pixel sees. It separates what the fit got wrong from what no fit could know: an
isotropic Gaussian of one pixel's footprint (docs/method.md#mapping, ``sigma = z / f``) stands for a surface patch
``z / (f cos theta)`` long along the tilt, so a surface seen at ``cos theta < 0.5`` (more than 60
degrees from its normal) is sampled more than ``2 sigma`` apart and shows holes from any other view.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from jaxtyping import Bool, Float

from .._checks import check_number
from ..frames import FrameLike
from ..gaussians import Gaussians
from ..rendering import render
from ._initialize import back_project

__all__ = ["ViewQuality", "surface_normals", "surface_points", "surface_sampling", "view_quality"]


@dataclasses.dataclass(frozen=True)
class ViewQuality:
    """A map against one view: color PSNR (dB), mean depth errors (m) and the pixels each was taken over."""

    #: ``-10 log10`` of the mean squared color error (rgb in [0, 1]) over ``color_pixels``.
    psnr: float
    #: Mean ``|D - depth|`` over ``depth_pixels`` (the loss's unnormalized depth ``D = sum w z``).
    depth_l1: float
    #: Mean ``|D / S - depth|`` over the same pixels (the expected depth of the surface seen).
    expected_depth_l1: float
    color_pixels: int
    depth_pixels: int
    #: Mean ``|D - depth| / depth`` over the same pixels (far surfaces' errors scale with their depth).
    relative_depth_l1: float


def view_quality(
    gaussians: Gaussians,
    frame: FrameLike,
    *,
    where: Bool[np.ndarray, "h w"] | None = None,
    covered_only: bool = False,
    pair_capacity: int | None = None,
) -> ViewQuality:
    """Render ``gaussians`` from ``frame``'s camera and compare it with the frame.

    **Arguments:**

    - ``gaussians``: the fitted map.
    - ``frame``: the captured view (rgb uint8, z-depth with 0 = no hit, camera).
    - ``where``: only these pixels (e.g. ``surface_sampling(...) >= 0.5``); all when None.
    - ``covered_only``: only pixels the map covers (rendered silhouette > 0.5), as for held-out
      views.
    - ``pair_capacity``: the render's pair table (:func:`raem_jax.rendering.render`).

    **Returns:** a :class:`ViewQuality`. Color counts on the selected pixels, depth (absolute,
    relative to the observed depth, and of the expected depth) on those of them with observed depth.
    A mean over no pixel is NaN, with its pixel count 0.
    """
    h, w = frame.depth.shape
    select = np.ones((h, w), bool) if where is None else np.asarray(where, bool)
    if select.shape != (h, w):
        raise ValueError(f"view_quality: where must have the frame's shape {(h, w)}, got {select.shape}")
    out = render(gaussians, frame.camera, pair_capacity=pair_capacity)
    rgb, depth, sil = (np.asarray(x, np.float64) for x in (out.rgb, out.depth, out.silhouette))
    if covered_only:
        select = select & (sil > 0.5)
    observed = np.asarray(frame.depth, np.float64)
    valid = select & (observed > 0)
    target = np.asarray(frame.rgb, np.float64) / 255.0
    psnr = float(-10.0 * np.log10(np.mean((rgb[select] - target[select]) ** 2))) if select.any() else float("nan")
    expected = depth / np.maximum(sil, 1e-12)
    l1 = float(np.mean(np.abs(depth - observed)[valid])) if valid.any() else float("nan")
    l1_expected = float(np.mean(np.abs(expected - observed)[valid])) if valid.any() else float("nan")
    relative = float(np.mean((np.abs(depth - observed) / np.where(valid, observed, 1.0))[valid])) if valid.any() else float("nan")
    return ViewQuality(psnr, l1, l1_expected, int(select.sum()), int(valid.sum()), relative)


def _pose(camera) -> tuple[np.ndarray, np.ndarray]:
    """The camera's world-to-camera rotation and translation, float64."""
    w2c = np.asarray(camera.w2c, np.float64)
    return w2c[:3, :3], w2c[:3, 3]


def surface_points(frame: FrameLike) -> Float[np.ndarray, "h w 3"]:
    """World point each pixel sees (:func:`back_project` of every pixel at its depth), float64; NaN where depth is 0."""
    z = np.asarray(frame.depth, np.float64)
    v, u = np.mgrid[0 : z.shape[0], 0 : z.shape[1]]
    return np.where((z > 0)[..., None], back_project(frame.camera, u, v, z), np.nan)


def _one_sided(points: np.ndarray, z: np.ndarray, axis: int) -> np.ndarray:
    """Difference of neighbouring points along image ``axis``, from the side with the smaller depth step."""
    step = np.diff(points, axis=axis)
    dz = np.nan_to_num(np.abs(np.diff(z, axis=axis)), nan=np.inf)  # a missing neighbour: never chosen
    ahead_pad, behind_pad = [(0, 0)] * 3, [(0, 0)] * 3
    ahead_pad[axis], behind_pad[axis] = (0, 1), (1, 0)
    ahead = np.pad(step, ahead_pad, constant_values=np.nan)  # x[i + 1] - x[i]
    behind = np.pad(step, behind_pad, constant_values=np.nan)  # x[i] - x[i - 1]
    dz_ahead = np.pad(dz, ahead_pad[:2], constant_values=np.inf)
    dz_behind = np.pad(dz, behind_pad[:2], constant_values=np.inf)
    return np.where((dz_ahead <= dz_behind)[..., None], ahead, behind)


def surface_normals(frame: FrameLike) -> Float[np.ndarray, "h w 3"]:
    """Unit normal of the surface each pixel sees, from its neighbours' points (NaN where undefined)."""
    points = surface_points(frame)
    depth = np.asarray(frame.depth, np.float64)
    z = np.where(depth > 0, depth, np.nan)
    n = np.cross(_one_sided(points, z, 1), _one_sided(points, z, 0))
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore"):
        return n / np.where(norm > 0, norm, np.nan)


def _interpolated_depth(depth: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Depth at continuous pixel coordinates from the four nearest pixel centers, bilinear in 1 / z.

    ``1 / z`` is affine in the pixel coordinates on a plane, so this is exact on planar surfaces
    (where the nearest pixel's depth is off by up to half a pixel's depth step, large at grazing
    angles); NaN where a corner lies outside the image or has no depth.
    """
    h, w = depth.shape
    inverse = np.where(depth > 0, 1.0 / np.where(depth > 0, depth, 1.0), np.nan)
    x, y = u - 0.5, v - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    total = np.zeros(u.shape)
    for dx, dy, weight in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, yi = x0 + dx, y0 + dy
        ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        total = total + weight * np.where(ok, inverse[np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)], np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        return 1.0 / total


def surface_sampling(
    frame: FrameLike,
    training: Sequence[FrameLike],
    *,
    atol: float = 0.01,
    rtol: float = 0.02,
) -> Float[np.ndarray, "h w"]:
    """``|cos theta|`` of the most frontal look any training view had at each pixel's surface point.

    The point a pixel sees is ``x`` (:func:`surface_points`), its normal ``n`` the cross product of
    differences to neighbouring points, each taken on the side with the smaller depth step (so a
    pixel at a depth edge keeps its own surface's normal). Training view ``t`` (camera center
    ``c_t``) saw ``x`` when ``x`` projects inside its image, in front of it, where its observed depth
    (the nearest pixel's, or interpolated in ``1 / z`` between the four nearest, exact on planes
    seen at grazing angles) equals ``x``'s z-depth in ``t`` to within ``atol + rtol z`` (meters).
    The value is ``max_t |n . (x - c_t)| / |x - c_t|`` over the views that saw ``x``.

    **Returns:** an (h, w) float64 array in [0, 1]; 0 where no training view saw the point, where
    the pixel has no depth, or where its normal is undefined (no valid neighbour on an axis).
    """
    for name, value in (("atol", atol), ("rtol", rtol)):
        check_number("surface_sampling", name, value, lo=0.0)
    points = surface_points(frame)
    normals = surface_normals(frame)
    best = np.zeros(points.shape[:2])
    known = ~np.isnan(points[..., 0]) & ~np.isnan(normals[..., 0])
    points, normals = np.nan_to_num(points), np.nan_to_num(normals)
    for view in training:
        cam = view.camera
        rot, t = _pose(cam)
        local = points @ rot.T + t
        z = local[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = float(cam.fx) * local[..., 0] / z + float(cam.cx)
            v = float(cam.fy) * local[..., 1] / z + float(cam.cy)
            inside = known & (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        u, v = np.where(inside, u, 0.5), np.where(inside, v, 0.5)
        observed = np.asarray(view.depth, np.float64)
        nearest = observed[v.astype(int), u.astype(int)]
        tol = atol + rtol * z
        seen = inside & (nearest > 0) & (np.abs(nearest - z) <= tol)
        seen |= inside & (np.abs(_interpolated_depth(observed, u, v) - z) <= tol)
        ray = points + rot.T @ t  # x - c_t, with c_t = -R^T t
        cos = np.abs(np.sum(ray * normals, -1)) / np.maximum(np.linalg.norm(ray, axis=-1), 1e-12)
        best = np.where(seen, np.maximum(best, cos), best)
    return best
