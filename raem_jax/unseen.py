"""Space near the path that no captured view has observed, and how much of it a candidate view would see.

A point is *observed* when some captured view saw through it: it lies in front of the view's
camera, projects into its image and is no deeper than the captured depth there plus ``margin``
(a pixel without a hit, depth 0, sees through up to the camera's far plane). The *unseen space*
is the space within ``radius`` of the path's polyline that no captured view observes. A
candidate's *coverage* is the share of its rays (a ``rays`` x ``rays`` grid of its pixels) that
cross unseen space before the first surface the map renders from the candidate (rendered
z-depth over silhouette, where the silhouette is >= 0.5; a ray without one runs out of the grid).
It values what the Fisher scores cannot: a surface the map does not have yet has no Gaussians,
hence no Fisher information.

Two representations of the observed space give the coverage (:func:`coverage_scores`):

- ``method="grid"`` (the default): a voxel grid over the path's bounding box grown by ``radius``,
  each voxel unseen-and-near-the-path by the test of its center (:func:`unseen_grid`), built
  once per selection; every ray sample reads its voxel.
- ``method="direct"``: every ray sample is tested against every captured view's depth map and
  against the path.

Both march the same samples (``voxel / 2`` apart along each ray, inside the grid's box); they
differ only by the grid's rounding of a sample to its voxel's center. The measurement behind
the default (cost and agreement) is in ``docs/benchmarks.md``, the choice in
``docs/policies.md``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Real

from . import fisher
from ._checks import Waypoints, check_gaussians, check_number, check_positive_int
from ._unseen import grid_lookup, march, near_path, observed_points, surface_depth
from .camera import Camera
from .gaussians import Gaussians
from .rendering import render

__all__ = ["MARGIN", "RADIUS", "RAYS", "VOXEL", "UnseenGrid", "coverage_scores", "observed", "unseen_grid"]

#: Defaults: the distance (m) from the path within which unseen space counts, the voxel side (m),
#: how far (m) behind a captured surface a point still counts as observed, and the rays per image
#: side of a candidate.
RADIUS, VOXEL, MARGIN, RAYS = 1.0, 0.1, 0.05, 32

#: Points per step of the grid's fill.
_POINT_CHUNK = 1 << 16


class UnseenGrid(eqx.Module):
    """A voxel grid over the path's box: which voxels lie near the path, and which of those no view observed.

    Voxel ``(i, j, k)`` spans ``lo + voxel (i, j, k)`` to ``lo + voxel (i + 1, j + 1, k + 1)``; its
    center decides both flags.
    """

    lo: Float[Array, " 3"]
    voxel: float = eqx.field(static=True)
    near: Bool[Array, "nx ny nz"]  # center within radius of the path
    unseen: Bool[Array, "nx ny nz"]  # near, and no captured view observes the center

    @property
    def hi(self) -> Float[Array, " 3"]:
        """The grid's far corner (m)."""
        return self.lo + self.voxel * jnp.asarray(self.near.shape, self.lo.dtype)

    @property
    def centers(self) -> Float[Array, "nx ny nz 3"]:
        """Every voxel's center (m)."""
        axes = [self.lo[a] + self.voxel * (jnp.arange(n, dtype=self.lo.dtype) + 0.5) for a, n in enumerate(self.near.shape)]
        return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), -1)


def _views(fn: str, cameras, depths, dtype):
    """Checked ``(stacked cameras, w2c, intrinsics (V, 4), depths (V, H, W))`` of the captured views."""
    cams = fisher.as_stacked(fn, cameras, dtype)
    d = np.asarray(depths)
    v = cams.batch_shape[0]
    if d.ndim == 2:
        d = d[None]
    if d.shape != (v, cams.height, cams.width):
        raise ValueError(f"{fn}: depths must have shape ({v}, {cams.height}, {cams.width}) (one z-depth image per captured view), got {d.shape}")
    if not np.all(np.isfinite(d)) or np.any(d < 0):
        raise ValueError(f"{fn}: depths must be finite and >= 0 (0: no hit)")
    intr = jnp.stack([cams.fx, cams.fy, cams.cx, cams.cy], -1)
    return cams, cams.w2c, intr, jnp.asarray(d, dtype)


def _path(fn: str, path, dtype) -> np.ndarray:
    p = np.asarray(path, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"{fn}: path must have shape (K, 3) with K >= 1, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{fn}: path contains NaN or inf")
    return p


def _checked(fn: str, radius, voxel, margin):
    return (
        check_number(fn, "radius", radius, lo=0.0, lo_open=True),
        check_number(fn, "voxel", voxel, lo=0.0, lo_open=True),
        check_number(fn, "margin", margin, lo=0.0),
    )


def observed(
    points: Real[ArrayLike, "m 3"],
    cameras: Camera | Sequence[Camera],
    depths: Real[ArrayLike, "v h w"],
    *,
    margin: float = MARGIN,
) -> Bool[Array, " m"]:
    """Whether some captured view observes each point (the module docstring's test).

    **Arguments:**

    - ``points``: world points (M, 3), meters.
    - ``cameras``: the captured views (a list or a stacked camera, V views).
    - ``depths``: their captured z-depth images (V, H, W), meters, 0 = no hit.
    - ``margin``: how far behind the captured surface a point still counts as observed (m).

    **Returns:** bool (M,).
    """
    fn = "observed"
    margin = check_number(fn, "margin", margin, lo=0.0)
    pts = jnp.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{fn}: points must have shape (M, 3), got {pts.shape}")
    dtype = pts.dtype if jnp.issubdtype(pts.dtype, jnp.floating) else jnp.float32
    cams, w2c, intr, d = _views(fn, cameras, depths, dtype)
    return _observed_jit(pts.astype(dtype), w2c, intr, d, cams.near, cams.far, margin)


@jax.jit
def _observed_jit(points, w2c, intr, depths, near, far, margin):
    return observed_points(points, w2c, intr, depths, near, far, margin)


@functools.partial(jax.jit, static_argnames=("chunk",))
def _fill(centers, path, radius, w2c, intr, depths, near, far, margin, *, chunk: int):
    m = centers.shape[0]
    n = -(-m // chunk)
    pts = jnp.concatenate([centers, jnp.zeros((n * chunk - m, 3), centers.dtype)]).reshape(n, chunk, 3)

    def one(c):
        close = near_path(c, path, radius)
        return close, close & ~observed_points(c, w2c, intr, depths, near, far, margin)

    close, unseen = jax.lax.map(one, pts)
    return close.reshape(-1)[:m], unseen.reshape(-1)[:m]


def unseen_grid(
    path: Waypoints,
    cameras: Camera | Sequence[Camera],
    depths: Real[ArrayLike, "v h w"],
    *,
    radius: float = RADIUS,
    voxel: float = VOXEL,
    margin: float = MARGIN,
    dtype=None,
) -> UnseenGrid:
    """The voxel grid of the unseen space within ``radius`` of the path (:class:`UnseenGrid`).

    The grid spans the path's bounding box grown by ``radius``, in voxels of side ``voxel``; each
    voxel is near the path and unseen by the test of its center (:func:`observed`).

    **Arguments:**

    - ``path``: the waypoints (K, 3), meters.
    - ``cameras``, ``depths``, ``margin``: the captured views, as for :func:`observed`.
    - ``radius``: the distance from the path's polyline within which space counts (m).
    - ``voxel``: the voxel side (m).
    - ``dtype``: of the grid's coordinates (default: JAX's default float).

    **Returns:** an :class:`UnseenGrid`.
    """
    fn = "unseen_grid"
    radius, voxel, margin = _checked(fn, radius, voxel, margin)
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    p = _path(fn, path, dtype)
    return _grid(fn, p, _views(fn, cameras, depths, dtype), radius, voxel, margin, dtype)


def _grid(fn: str, p: np.ndarray, views, radius: float, voxel: float, margin: float, dtype) -> UnseenGrid:
    """:func:`unseen_grid` of checked arguments; ``views`` as :func:`_views` returns them."""
    cams, w2c, intr, d = views
    lo = p.min(0) - radius
    dims = tuple(int(math.ceil((hi - l) / voxel - 1e-9)) for l, hi in zip(lo, p.max(0) + radius))
    if math.prod(dims) > 1 << 26:
        raise ValueError(f"{fn}: {dims} voxels of {voxel} m; use a larger voxel")
    empty = UnseenGrid(jnp.asarray(lo, dtype), voxel, jnp.zeros(dims, bool), jnp.zeros(dims, bool))
    centers = empty.centers.reshape(-1, 3)
    close, unseen = _fill(centers, jnp.asarray(p, dtype), radius, w2c, intr, d, cams.near, cams.far, margin, chunk=min(_POINT_CHUNK, centers.shape[0]))
    return UnseenGrid(empty.lo, voxel, close.reshape(dims), unseen.reshape(dims))


@functools.partial(jax.jit, static_argnames=("pair_cap", "rays", "n_samples", "direct"))
def _chunk_coverage(gaussians, cams, lo, hi, step, grid, voxel, path, radius, views, margin, *, pair_cap, rays, n_samples, direct):
    w2c, intr, depths, near, far = views
    if direct:
        lookup = lambda pts: near_path(pts, path, radius) & ~observed_points(pts, w2c, intr, depths, near, far, margin)  # noqa: E731
    else:
        lookup = grid_lookup(grid, lo, voxel)

    def one(c):
        out = render(gaussians, c, pair_capacity=pair_cap)
        return march(c, surface_depth(out.depth, out.silhouette), lo, hi, step, n_samples, rays, lookup)

    return jax.lax.map(one, cams)


def coverage_scores(
    gaussians: Gaussians,
    candidates: Camera | Sequence[Camera],
    path: Waypoints,
    cameras: Camera | Sequence[Camera],
    depths: Real[ArrayLike, "v h w"],
    *,
    radius: float = RADIUS,
    voxel: float = VOXEL,
    margin: float = MARGIN,
    rays: int = RAYS,
    method: str = "grid",
    scale: float = 1.0,
    chunk: int = fisher.DEFAULT_CHUNK,
    pair_capacity: int | None = None,
) -> Float[Array, " c"]:
    """Each candidate's share of rays that cross unseen space near the path before its first rendered surface.

    A ray counts when one of its samples (``voxel / 2`` apart, inside the grid's box, in front of
    the map's rendered surface at its pixel) is unseen and within ``radius`` of the path (module
    docstring); the score is the counted rays over ``rays^2``, in [0, 1].

    **Arguments:**

    - ``gaussians``: the map (its rendered depth and silhouette give each ray's first surface).
    - ``candidates``: the candidate views (a list or a stacked camera).
    - ``path``: the waypoints (K, 3), meters.
    - ``cameras``, ``depths``: the captured views and their z-depth images (V, H, W), 0 = no hit.
    - ``radius``, ``voxel``, ``margin``: as for :func:`unseen_grid`.
    - ``rays``: rays per image side (a ``rays`` x ``rays`` grid of pixels of the scored image).
    - ``method``: ``"grid"`` (samples read the voxel grid) or ``"direct"`` (samples tested against
      the captured views).
    - ``scale``: render the candidates at this fraction of their resolution.
    - ``chunk``: candidates per compiled chunk (speed and memory only).
    - ``pair_capacity``: static size of the tile lists (:func:`raem_jax.rendering.resolve_pair_capacity`).

    **Returns:** the scores (C,), one per candidate in order.
    """
    fn = "coverage_scores"
    check_gaussians(fn, gaussians)
    if method not in ("grid", "direct"):
        raise ValueError(f"{fn}: method must be 'grid' or 'direct', got {method!r}")
    check_positive_int(fn, "rays", rays)
    check_number(fn, "scale", scale, lo=0.0, lo_open=True)
    dtype = gaussians.dtype
    radius, voxel, margin = _checked(fn, radius, voxel, margin)
    p = _path(fn, path, dtype)
    captured = _views(fn, cameras, depths, dtype)
    grid = _grid(fn, p, captured, radius, voxel, margin, dtype)
    caps, w2c, intr, d = captured
    cams, cap = fisher.scoring_cameras(fn, gaussians, candidates, scale, pair_capacity)
    if rays > min(cams.width, cams.height):
        raise ValueError(f"{fn}: rays ({rays}) must not exceed the scored image's side ({cams.width} x {cams.height})")
    step = grid.voxel / 2
    n_samples = int(math.ceil(float(jnp.linalg.norm(grid.hi - grid.lo)) / step))
    views = (w2c, intr, d, caps.near, caps.far)
    p = jnp.asarray(p, dtype)
    parts = fisher.map_chunks(
        lambda c, _: _chunk_coverage(
            gaussians, c, grid.lo, grid.hi, step, grid.unseen, grid.voxel, p, radius, views, margin,
            pair_cap=cap, rays=rays, n_samples=n_samples, direct=method == "direct",
        ),
        cams, chunk, fn_name=fn,
    )  # fmt: skip
    return jnp.concatenate(parts)[: cams.batch_shape[0]]
