"""Candidate camera poses for next-best-view selection: where a candidate stands and where it looks.

A candidate stands at a random position near the path (stage 1) or near a point (stage 2: the
explored map's center), in free space and supported (:func:`raem_jax.groundtruth.free_space`,
:func:`raem_jax.groundtruth.supported`). Its heading is one of two rules:

- ``aim="random"`` (default): yaw uniform over the circle, pitch uniform in ``pitch_deg``; the pose
  is kept if it sees scene content (:func:`content_share`), so views that see no obstacle within
  a few meters (into open space, out of the scene, at bare floor) are redrawn.
- ``aim="anchor"``: look at obstacle surface near the anchor (the earlier rule, kept so that older
  tables stay reproducible). Around a single point, every candidate then looks at one patch.

The rule, the measurements behind the defaults and what each rule gives on the procedural suite
are in ``docs/candidates.md``.
"""

from __future__ import annotations

import functools

import numpy as np
import trimesh
from jaxtyping import ArrayLike, Float, Real

from ._checks import NestedList
from .camera import Camera, look_at
from .groundtruth import CAMERA_HEIGHTS, CLEARANCE, free_space, supported
from .scenes import Scene
from .scenes import _geometry as geometry

__all__ = [
    "sample_candidate_cameras",
    "content_share",
    "AIMS",
    "PITCH_DEG",
    "CONTENT_DEPTH",
    "MIN_CONTENT",
    "CONTENT_GRID",
]

#: The heading rules of :func:`sample_candidate_cameras`.
AIMS = ("random", "anchor")
#: Pitch range of random headings (degrees above the horizon; negative looks down).
PITCH_DEG = (-30.0, 10.0)
#: Content rule: the z-depth (m) within which obstacle surface counts as seen content.
CONTENT_DEPTH = 5.0
#: Content rule: the least share of the ray grid that must see obstacle surface.
MIN_CONTENT = 0.125
#: Content rule: the ray grid is ``CONTENT_GRID x CONTENT_GRID`` pixels, evenly spread over the image.
CONTENT_GRID = 8


def _generator(seed) -> np.random.Generator:
    """A numpy Generator from an int, a Generator, or a JAX PRNG key (typed or raw uint32)."""
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, (int, np.integer)):
        return np.random.default_rng(int(seed))
    import jax

    arr = seed
    if hasattr(arr, "dtype") and jax.dtypes.issubdtype(arr.dtype, jax.dtypes.prng_key):
        arr = jax.random.key_data(arr)
    arr = np.asarray(arr)
    if arr.dtype.kind not in "ui" or arr.size == 0:
        raise ValueError(f"seed must be an int, a numpy Generator or a JAX PRNG key, got {type(seed).__name__}")
    return np.random.default_rng([int(x) for x in arr.astype(np.uint64).ravel()])


def _closest_on_polyline(path: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal distance (M,) from points ``xy`` to the path's polyline and the closest 3D path point (M, 3)."""
    if len(path) == 1:
        closest = np.broadcast_to(path[0], (len(xy), 3)).copy()
        return np.linalg.norm(xy - path[0, :2], axis=1), closest
    a, b = path[:-1], path[1:]
    ab = (b - a)[None, :, :2]
    ap = xy[:, None, :] - a[None, :, :2]
    denom = np.maximum(np.sum(ab**2, -1), 1e-18)
    t = np.clip(np.sum(ap * ab, -1) / denom, 0.0, 1.0)
    d = np.linalg.norm(ap - t[..., None] * ab, axis=-1)
    k = np.argmin(d, axis=1)
    rows = np.arange(len(xy))
    closest = a[k] + t[rows, k][:, None] * (b[k] - a[k])
    return d[rows, k], closest


def _surface_samples(scene: Scene, obstacles: trimesh.Trimesh, count: int = 20000) -> np.ndarray:
    """Area-uniform samples of the obstacle surface (fixed seed, cached on the scene)."""
    samples = scene._cache.get("surface_samples")
    if samples is None:
        samples, _ = trimesh.sample.sample_surface(obstacles, count, seed=0)
        samples = scene._cache["surface_samples"] = np.asarray(samples, dtype=np.float64)
    return samples


def _forward(yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Unit look directions (M, 3) of yaw and pitch in radians (yaw from +x towards +y, pitch above the horizon)."""
    return np.column_stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])


def _triangle_grid(scene: Scene) -> tuple:
    """A uniform grid over the mesh's bounds listing, per cell, the faces whose bounding box meets it (cached).

    Cells are 0.25 m (larger for meshes that would need more than 4 million cells); face boxes are
    padded by 1e-9 of a cell, so a face is listed in every cell that holds a point of it.
    """
    cached = scene._cache.get("triangle_grid")
    if cached is not None:
        return cached
    tris = np.asarray(scene.mesh.triangles, dtype=np.float64)
    lo_b, hi_b = scene.bounds
    cell = max(0.25, float(np.prod(hi_b - lo_b + 0.5) / 4e6) ** (1 / 3))
    lo = lo_b - cell
    shape = np.ceil((hi_b - lo) / cell).astype(np.int64) + 2
    pad = 1e-9 * cell
    c0 = np.floor((tris.min(1) - pad - lo) / cell).astype(np.int64)
    span = np.floor((tris.max(1) + pad - lo) / cell).astype(np.int64) - c0 + 1
    count = np.prod(span, axis=1)
    face = np.repeat(np.arange(len(tris)), count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    sx, sy = span[face, 0], span[face, 1]
    flat = np.ravel_multi_index((c0[face] + np.column_stack([k % sx, (k // sx) % sy, k // (sx * sy)])).T, shape)
    order = np.argsort(flat, kind="stable")
    start = np.searchsorted(flat[order], np.arange(np.prod(shape) + 1))
    grid = scene._cache["triangle_grid"] = (lo, cell, shape, start, face[order], tris)
    return grid


def _ray_triangle(tris: np.ndarray, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Ray parameter (P,) of each ray's hit on its triangle (P, 3, 3), inf where it misses (Moller-Trumbore)."""
    v0 = tris[:, 0]
    e1, e2 = tris[:, 1] - v0, tris[:, 2] - v0
    p = np.cross(directions, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-12
    inv = 1.0 / np.where(ok, det, 1.0)
    tv = origins - v0
    u = np.einsum("ij,ij->i", tv, p) * inv
    q = np.cross(tv, e1)
    v = np.einsum("ij,ij->i", directions, q) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    return np.where(ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0), t, np.inf)


def _first_hits_within(scene: Scene, origins: np.ndarray, directions: np.ndarray, t_max: float) -> tuple[np.ndarray, np.ndarray]:
    """First hit ``t <= t_max`` along ``origins + t * directions`` on the scene mesh and its face (inf and -1: none).

    :func:`raem_jax.scenes._geometry.first_hits` gives the same hits, but trimesh tests every face
    whose box meets a ray's box, about a thousand per ray in a room. Here all rays walk the cells
    of :func:`_triangle_grid` together, nearest first from where they enter its box (a 3D DDA),
    test only the faces listed in the cell they are in, and stop once they have a hit before the
    cell's exit, pass ``t_max`` or leave the box.
    """
    lo, cell, shape, start, faces, tris = _triangle_grid(scene)
    n = len(origins)
    best_t, best_f = np.full(n, np.inf), np.full(n, -1, dtype=np.int64)
    hi = lo + shape * cell
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = cell / np.abs(directions)  # inf along an axis the ray does not move on
        slab = np.minimum((lo - origins) / directions, (hi - origins) / directions)
        slab = np.where(directions != 0, slab, np.where((origins >= lo) & (origins <= hi), -np.inf, np.inf))
        t_in = np.maximum(slab.max(axis=1), 0.0)  # where the ray enters the grid's box (0: it starts inside)
        g = np.clip((origins + t_in[:, None] * directions - lo) / cell, 0.0, shape - 1e-9)
        idx = np.floor(g).astype(np.int64)
        t_next = t_in[:, None] + np.where(directions != 0, np.where(directions > 0, idx + 1 - g, g - idx) * delta, np.inf)
    step = np.sign(directions).astype(np.int64)
    ray = np.arange(n)
    while len(ray):
        inside = np.all((idx >= 0) & (idx < shape), axis=1)  # out of the grid's box: no face further on
        flat = np.ravel_multi_index(np.where(inside[:, None], idx, 0).T, shape)
        cnt = np.where(inside, start[flat + 1] - start[flat], 0)
        if cnt.sum():
            r = np.repeat(np.arange(len(ray)), cnt)
            f = faces[np.repeat(start[flat], cnt) + np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)]
            t = _ray_triangle(tris[f], origins[ray[r]], directions[ray[r]])
            better = (t <= t_max) & (t < best_t[ray[r]])
            order = np.lexsort((t[better], r[better]))
            r, f, t = r[better][order], f[better][order], t[better][order]
            first = np.ones(len(r), dtype=bool)
            first[1:] = r[1:] != r[:-1]
            best_t[ray[r[first]]], best_f[ray[r[first]]] = t[first], f[first]
        t_exit = t_next.min(axis=1)
        go = inside & (best_t[ray] > t_exit) & (t_exit <= t_max)
        ray, idx, t_next, delta, step = ray[go], idx[go], t_next[go], delta[go], step[go]
        axis, rows = np.argmin(t_next, axis=1), np.arange(len(ray))
        idx[rows, axis] += step[rows, axis]
        t_next[rows, axis] += delta[rows, axis]
    return best_t, best_f


def content_share(
    scene: Scene,
    eyes: Real[ArrayLike, "m 3"] | NestedList,
    forward: Real[ArrayLike, "m 3"] | NestedList,
    *,
    width: int = 256,
    height: int = 256,
    fov_deg: float = 90.0,
    near: float = 0.01,
    content_depth: float = CONTENT_DEPTH,
    grid: int = CONTENT_GRID,
) -> Float[np.ndarray, " m"]:
    """Share of a view's image that sees obstacle surface within ``content_depth``: the content rule.

    For a camera at ``eye`` looking along ``forward`` with image up as close to +z as possible
    (:func:`raem_jax.look_at`), rays are cast through a ``grid x grid`` set of pixels evenly
    spread over the image, pixel ``(u, v) = ((i + 1/2) W / grid, (j + 1/2) H / grid)``. A ray
    counts when its first hit on the scene mesh (floor included, so the floor occludes) is an
    obstacle face, i.e. not a floor face (:meth:`raem_jax.scenes.Scene.floor_faces`), at a z-depth
    in ``[near, content_depth]``. All views go through one ray cast.

    **Arguments:**

    - `scene`: the scene.
    - `eyes`: camera positions, shape ``(m, 3)``.
    - `forward`: look directions (need not be unit), shape ``(m, 3)``; none may be vertical.
    - `width`, `height`, `fov_deg`, `near`: the cameras' image size, horizontal field of view and
      near clip, as in :func:`raem_jax.look_at`.
    - `content_depth`: the z-depth (m) within which obstacle surface counts.
    - `grid`: rays per image side.

    **Returns:**

    The share in ``[0, 1]`` of each view's rays that see content, float64 of shape ``(m,)``.
    """
    eyes = np.asarray(eyes, dtype=np.float64).reshape(-1, 3)
    fwd = np.asarray(forward, dtype=np.float64).reshape(-1, 3)
    fwd = fwd / np.linalg.norm(fwd, axis=1, keepdims=True)
    right = np.cross(fwd, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(fwd, right)
    f = 0.5 * width / np.tan(np.deg2rad(fov_deg) / 2.0)
    x = ((np.arange(grid) + 0.5) * width / grid - width / 2.0) / f
    y = ((np.arange(grid) + 0.5) * height / grid - height / 2.0) / f
    xx, yy = (a.ravel() for a in np.meshgrid(x, y))
    # camera-frame rays (x, y, 1) in world coordinates: the ray parameter is the z-depth
    rays = xx[None, :, None] * right[:, None] + yy[None, :, None] * down[:, None] + fwd[:, None]
    t, face = _first_hits_within(scene, np.repeat(eyes, grid * grid, axis=0), rays.reshape(-1, 3), content_depth)
    seen = (face >= 0) & (t >= near)
    seen[seen] = ~scene.floor_faces()[face[seen]]
    return seen.reshape(len(eyes), grid * grid).mean(axis=1)


def _check_arguments(n, radius, heights, aim, pitch_deg, content_depth, min_content) -> tuple[float, float, float, float]:
    """The one-line ValueErrors of :func:`sample_candidate_cameras`; returns the height and pitch ranges."""
    name = "sample_candidate_cameras"
    if aim not in AIMS:
        raise ValueError(f"{name}: aim must be one of {AIMS}, got {aim!r}")
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"{name}: n must be a positive integer, got {n!r}")
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"{name}: radius must be positive, got {radius}")
    h_lo, h_hi = (float(h) for h in heights)
    if not (np.isfinite(h_lo) and np.isfinite(h_hi) and 0 < h_lo <= h_hi):
        raise ValueError(f"{name}: heights must satisfy 0 < min <= max, got {heights}")
    p_lo, p_hi = (float(p) for p in pitch_deg)
    if not (-90.0 <= p_lo <= p_hi <= 90.0) or (p_lo == p_hi and abs(p_lo) == 90.0):
        raise ValueError(f"{name}: pitch_deg must satisfy -90 <= min <= max <= 90 (not a vertical view only), got {pitch_deg}")
    if not (np.isfinite(content_depth) and content_depth > 0):
        raise ValueError(f"{name}: content_depth must be positive, got {content_depth}")
    if not (0.0 <= min_content <= 1.0):
        raise ValueError(f"{name}: min_content must be in [0, 1], got {min_content}")
    return h_lo, h_hi, p_lo, p_hi


def sample_candidate_cameras(
    scene: Scene,
    n: int,
    *,
    around: str | Real[ArrayLike, "3"] | NestedList = "path",
    radius: float = 2.0,
    heights: tuple[float, float] = CAMERA_HEIGHTS,
    clearance: float = CLEARANCE,
    seed=0,
    width: int = 256,
    height: int = 256,
    fov_deg: float = 90.0,
    near: float = 0.01,
    far: float = 100.0,
    aim: str = "random",
    pitch_deg: tuple[float, float] = PITCH_DEG,
    content_depth: float = CONTENT_DEPTH,
    min_content: float = MIN_CONTENT,
    n_targets: int = 128,
    max_rounds: int = 200,
) -> Camera:
    """``n`` candidate cameras (stacked, batch ``(n,)``) near the path or a point that see scene content.

    The sampling rule, seeded by ``seed`` (int, numpy Generator or JAX key), in rounds of
    ``max(64, 2 n)`` proposals:

    1. Position: uniform over the horizontal region within ``radius`` of the anchor set (the
       path's polyline for ``around="path"``, else the given 3D point), at a height uniform in
       ``floor_height + heights``.
    2. Keep it if it is in free space (``clearance`` from every surface, floor included) and
       supported (:func:`raem_jax.groundtruth.supported`: the drop below it meets the floor, so it
       is inside the scene and not above furniture).
    3. Heading, with image up as close to +z as possible (:func:`raem_jax.look_at`):

       - ``aim="random"``: yaw uniform in ``[0, 2 pi)``, pitch uniform in ``pitch_deg``; the
         pose is kept if at least ``min_content`` of an 8 x 8 ray grid through its image first
         hits obstacle surface (not floor) within the z-depth ``content_depth``
         (:func:`content_share`). The defaults, 5 m and 1/8, were measured on the procedural
         suite (``docs/candidates.md``): they reject 3 % of the proposals (views out of the
         scene, into open space), which see a critical obstacle half as often as the
         views kept; a nearer depth or a larger share rejects views of the obstacles near the
         path as well, and skews yaw towards nearby walls.
       - ``aim="anchor"``: look at a point of the obstacle surface drawn from the ``n_targets``
         surface samples nearest to the anchor (the closest path point, or the given point),
         visible from the camera, at least 0.25 m away and not steeper than 72 degrees from
         horizontal; a position without such a target is dropped. ``pitch_deg``,
         ``content_depth`` and ``min_content`` play no part.

    **Arguments:**

    - `scene`: the scene (mesh, floor height, path).
    - `n`: how many cameras.
    - `around`: ``"path"`` (within ``radius`` of the path) or a 3D point (e.g. the explored map's center).
    - `radius`: horizontal distance (m) from the anchor.
    - `heights`: camera heights above the floor (m), ``(low, high)``.
    - `clearance`: free-space distance (m) to every surface.
    - `seed`: an int, a NumPy Generator or a JAX key.
    - `width`, `height`, `fov_deg`, `near`, `far`: the cameras' intrinsics and clip range (:func:`raem_jax.look_at`).
    - `aim`: the heading rule, ``"random"`` or ``"anchor"``.
    - `pitch_deg`: pitch range (degrees, negative looks down) of random headings, within ``[-90, 90]``.
    - `content_depth`: the z-depth (m) within which a random heading must see obstacle surface.
    - `min_content`: the least share of the ray grid that must see it, in ``[0, 1]`` (0 keeps every heading).
    - `n_targets`: surface samples nearest to the anchor that an aimed camera may look at.
    - `max_rounds`: proposal rounds before giving up.

    **Returns:**

    A stacked :class:`~raem_jax.camera.Camera` of batch shape ``(n,)``.

    Raises a ``ValueError`` naming the argument for bad arguments (before any work), and one saying
    how many were found when ``max_rounds`` rounds do not give ``n``.
    """
    h_lo, h_hi, p_lo, p_hi = _check_arguments(n, radius, heights, aim, pitch_deg, content_depth, min_content)
    if isinstance(around, str):
        if around != "path":
            raise ValueError(f"sample_candidate_cameras: around must be 'path' or a 3D point, got {around!r}")
        anchors = scene.path
        if len(anchors) == 0:
            raise ValueError(f"sample_candidate_cameras: scene {scene.name!r} has no path; pass around=<3D point>")
    else:
        point = np.asarray(around, dtype=np.float64)
        if point.shape != (3,) or not np.all(np.isfinite(point)):
            raise ValueError(f"sample_candidate_cameras: around must be 'path' or a finite 3D point, got {around!r}")
        anchors = point[None]
    rng = _generator(seed)
    obstacles = scene.obstacle_mesh()
    if len(obstacles.faces) == 0:
        raise ValueError(f"sample_candidate_cameras: scene {scene.name!r} has no obstacle surface to look at")
    if aim == "anchor":
        aimer = _anchor_aim(scene, obstacles, n_targets)
    else:
        view = dict(width=width, height=height, fov_deg=fov_deg, near=near, content_depth=min(content_depth, far))
        aimer = functools.partial(_random_aim, scene, pitch=np.deg2rad((p_lo, p_hi)), view=view, min_content=min_content)
    lo = anchors[:, :2].min(0) - radius
    hi = anchors[:, :2].max(0) + radius
    eyes, targets, found = [], [], 0
    batch = max(64, 2 * n)
    for _ in range(max_rounds):
        xy = rng.uniform(lo, hi, (batch, 2))
        z = scene.floor_height + rng.uniform(h_lo, h_hi, batch)
        dist, closest = _closest_on_polyline(anchors, xy)
        pos = np.column_stack([xy, z])[dist <= radius]
        closest = closest[dist <= radius]
        if len(pos) == 0:
            continue
        ok = free_space(scene, pos, clearance)
        ok[ok] = supported(scene, pos[ok])
        pos, closest = pos[ok], closest[ok]
        if len(pos) == 0:
            continue
        pos, target = aimer(rng, pos, closest)
        eyes.append(pos[: n - found])
        targets.append(target[: n - found])
        found += len(eyes[-1])
        if found == n:
            cams = [look_at(e, t, (0.0, 0.0, 1.0), width=width, height=height, fov_deg=fov_deg, near=near, far=far)
                    for e, t in zip(np.concatenate(eyes), np.concatenate(targets))]
            return _stack(cams)
    raise ValueError(
        f"sample_candidate_cameras: found only {found} of {n} candidates in scene {scene.name!r} after "
        f"{max_rounds} rounds (radius {radius} m, heights {heights}, clearance {clearance} m, aim {aim!r})"
    )


def _stack(cams: list[Camera]) -> Camera:
    """:func:`raem_jax.stack_cameras` of cameras with one set of intrinsics, converted to arrays once (not per camera)."""
    c, n = cams[0], len(cams)
    intrinsics = (np.full(n, np.asarray(v)) for v in (c.fx, c.fy, c.cx, c.cy))
    return Camera(*intrinsics, c.width, c.height, np.stack([np.asarray(k.w2c) for k in cams]), c.near, c.far)


def _anchor_aim(scene: Scene, obstacles: trimesh.Trimesh, n_targets: int):
    """The ``aim="anchor"`` rule: ``(rng, pos, closest) -> (kept positions, their targets)``."""
    from scipy.spatial import cKDTree

    surface = _surface_samples(scene, obstacles)
    tree = scene._cache.get("surface_tree")
    if tree is None:
        tree = scene._cache["surface_tree"] = cKDTree(surface)
    k_targets = min(n_targets, len(surface))

    def aim(rng: np.random.Generator, pos: np.ndarray, closest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        _, idx = tree.query(closest, k=k_targets)
        idx = np.asarray(idx).reshape(len(pos), -1)
        pick = idx[np.arange(len(pos)), rng.integers(0, idx.shape[1], len(pos))]
        target = surface[pick]
        ray = target - pos
        length = np.linalg.norm(ray, axis=1)
        steep = np.abs(ray[:, 2]) > 0.95 * np.maximum(length, 1e-12)
        good = (length >= 0.25) & ~steep
        t, _ = geometry.first_hits(scene.mesh, pos[good], ray[good])
        vis = np.zeros(len(pos), dtype=bool)
        vis[good] = t >= 1.0 - 1e-3 / np.maximum(length[good], 1e-3)
        return pos[vis], target[vis]

    return aim


def _random_aim(
    scene: Scene, rng: np.random.Generator, pos: np.ndarray, closest: np.ndarray, *, pitch: np.ndarray, view: dict, min_content: float
) -> tuple[np.ndarray, np.ndarray]:
    """The ``aim="random"`` rule: uniform yaw and pitch (radians), kept where the view sees content."""
    yaw = rng.uniform(0.0, 2.0 * np.pi, len(pos))
    fwd = _forward(yaw, rng.uniform(pitch[0], pitch[1], len(pos)))
    keep = np.hypot(fwd[:, 0], fwd[:, 1]) > 1e-9  # a vertical view has no image up
    if min_content > 0:
        keep[keep] = content_share(scene, pos[keep], fwd[keep], **view) >= min_content
    return pos[keep], pos[keep] + fwd[keep]
