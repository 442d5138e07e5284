"""Projection and tile binning (the first two stages of docs/method.md#rendering), each a pure function.

1. :func:`project` maps Gaussians to image-space splats (center ``(u, v)`` in pixels, screen radius
   ``r = f s / z`` with ``f = (fx + fy) / 2``, opacity, camera depth ``z``). Gaussians with
   ``z <= near`` or ``z >= far`` are culled.
2. :func:`bin_tiles` assigns splats to the tiles their square of half-width
   ``r sqrt(2 ln(255 o))`` overlaps and sorts every tile's list front to back. Lists live in one
   flat array of (tile, depth-rank) keys, so a tile's list may be of any length; its size, the
   *pair capacity*, is a static shape (see :func:`pair_capacity`). Renders use 8 x 8 tiles
   (:data:`FINE_TILE`), whose shorter lists cost less per pixel; a capped render cuts each of
   them where the capped render's truncated 16 x 16 list ends, so its image is that of the 16 x 16 tiles.

The one sort primitive, :func:`raem_jax._backend.sort_keys`, is backend-specific (a host sort on
CPU unless ``RAEM_HOST_SORT=0``, ``jnp.sort`` elsewhere); :func:`depth_order` builds a stable depth argsort from it.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._backend import sort_keys
from .._checks import check_positive_int, is_traced, pow2_ceil
from ..camera import Camera
from ..gaussians import Gaussians

__all__ = [
    "ALPHA_MAX",
    "ALPHA_MIN",
    "FINE_TILE",
    "MIN_PAIR_CAPACITY",
    "TILE",
    "TRANSMITTANCE_MIN",
    "ProjectedGaussians",
    "TileBins",
    "bin_tiles",
    "count_pairs",
    "default_pair_capacity",
    "depth_order",
    "pair_capacity",
    "project",
    "resolve_pair_capacity",
    "sort_keys",
]

#: Opacity cap of one contribution.
ALPHA_MAX = 0.99
#: Contributions below this alpha are skipped.
ALPHA_MIN = 1.0 / 255.0
#: A contribution that would bring the transmittance below this ends the pixel's list.
TRANSMITTANCE_MIN = 1e-4
#: Tile side in pixels.
TILE = 16
#: Tile side of the complete (uncapped) renders: lists of smaller tiles hold fewer splats per pixel,
#: and complete renders do not depend on the tiling (the 16 x 16 tiles define only truncation).
FINE_TILE = 8
#: Smallest pair capacity bucket.
MIN_PAIR_CAPACITY = 4096


class ProjectedGaussians(eqx.Module):
    """Image-space splats: centers (px), screen radii (px), opacities, camera depths (m), validity."""

    uv: Float[Array, "n 2"]
    radius: Float[Array, " n"]
    opacity: Float[Array, " n"]
    depth: Float[Array, " n"]
    valid: Bool[Array, " n"]


class TileBins(eqx.Module):
    """Front-to-back splat lists of every tile, packed in one flat array."""

    gaussian: Int[Array, " p"]  # splat index of each sorted pair
    start: Int[Array, " t"]  # first pair of each tile
    count: Int[Array, " t"]  # pairs kept for each tile (<= true count)
    true_count: Int[Array, " t"]  # full list length of each tile (before any truncation)
    tiles_x: int = eqx.field(static=True)
    tiles_y: int = eqx.field(static=True)
    tile: int = eqx.field(static=True, default=TILE)  # tile side in pixels
    width: int | None = eqx.field(static=True, default=None)  # image size (None: whole tiles)
    height: int | None = eqx.field(static=True, default=None)
    tile_capacity: int | None = eqx.field(static=True, default=None)  # 16 x 16 list cap, if any


# ---------------------------------------------------------------------------------- projection
def project(gaussians: Gaussians, camera: Camera) -> ProjectedGaussians:
    """Project Gaussians into the camera: ``u = fx x/z + cx``, ``v = fy y/z + cy``, ``r = f s / z``.

    The screen radius uses the mean focal length ``f = (fx + fy) / 2``. Inactive Gaussians and those
    with ``z <= near`` or ``z >= far`` are invalid (they touch no tile).
    """
    dtype = gaussians.dtype
    rot = camera.rotation.astype(dtype)
    trans = camera.translation.astype(dtype)
    fx, fy = camera.fx.astype(dtype), camera.fy.astype(dtype)
    cx, cy = camera.cx.astype(dtype), camera.cy.astype(dtype)
    m = gaussians.means
    # R p + t as three multiply-adds per row, fused, not a (n, 3) x (3, 3) matmul (a library call
    # on the CPU backend; timing in docs/benchmarks.md, "Where the code's choices are measured")
    x, y, z = (m[:, 0] * rot[i, 0] + m[:, 1] * rot[i, 1] + m[:, 2] * rot[i, 2] + trans[i] for i in range(3))
    valid = (gaussians.mask > 0.5) & (z > camera.near) & (z < camera.far)
    zs = jnp.where(valid, z, 1.0)
    u = fx * x / zs + cx
    v = fy * y / zs + cy
    radius = 0.5 * (fx + fy) * jnp.exp(gaussians.log_scales) / zs
    opacity = jax.nn.sigmoid(gaussians.logit_opacities)
    return ProjectedGaussians(jnp.stack([u, v], -1), radius, opacity, z, valid)


def _tile_rects(proj: ProjectedGaussians, tiles_x: int, tiles_y: int, tile: int = TILE):
    """Inclusive tile rectangle of every splat's opacity-aware square, and whether it touches any tile."""
    o = proj.opacity
    touches = proj.valid & (o > ALPHA_MIN)
    ext = proj.radius * jnp.sqrt(2.0 * jnp.log(jnp.maximum(255.0 * o, 1.0)))
    u, v = proj.uv[:, 0], proj.uv[:, 1]

    def span(center, n):
        lo = jnp.floor(jnp.clip((center - ext) / tile, -1.0, n)).astype(jnp.int32)
        hi = jnp.floor(jnp.clip((center + ext) / tile, -1.0, n)).astype(jnp.int32)
        return lo, hi

    x0, x1 = span(u, tiles_x)
    y0, y1 = span(v, tiles_y)
    finite = jnp.isfinite(u) & jnp.isfinite(v) & jnp.isfinite(ext)
    touches = touches & finite & (x1 >= 0) & (x0 < tiles_x) & (y1 >= 0) & (y0 < tiles_y)
    x0, x1 = jnp.clip(x0, 0, tiles_x - 1), jnp.clip(x1, 0, tiles_x - 1)
    y0, y1 = jnp.clip(y0, 0, tiles_y - 1), jnp.clip(y1, 0, tiles_y - 1)
    return x0, x1, y0, y1, touches


def _tile_grid(width: int, height: int, tile: int = TILE) -> tuple[int, int]:
    return -(-width // tile), -(-height // tile)


def count_pairs(proj: ProjectedGaussians, width: int, height: int, tile: int = TILE) -> Int[Array, ""]:
    """Number of (tile, splat) pairs: the sum of every splat's tile-rectangle area."""
    tiles_x, tiles_y = _tile_grid(width, height, tile)
    x0, x1, y0, y1, touches = _tile_rects(proj, tiles_x, tiles_y, tile)
    area = jnp.where(touches, (x1 - x0 + 1) * (y1 - y0 + 1), 0)
    return jnp.sum(area)


def _bucket(n: int) -> int:
    return max(MIN_PAIR_CAPACITY, pow2_ceil(n))


@jax.jit
def _max_pairs(gaussians: Gaussians, cameras: Camera) -> Int[Array, ""]:
    def one(cam):  # the 8 x 8 pairs; a truncated render's 16 x 16 pairs are never more
        return count_pairs(project(gaussians, cam), cam.width, cam.height, FINE_TILE)

    if cameras.batch_shape:
        return jnp.max(jax.vmap(one)(cameras))
    return one(cameras)


def pair_capacity(gaussians: Gaussians, cameras: Camera, *, headroom: float = 1.0) -> int:
    """The pair capacity that renders ``cameras`` (one or stacked) completely: a power-of-two bucket.

    Call it outside ``jit`` and pass the result as ``render(..., pair_capacity=...)`` to render
    completely inside a caller's ``jit``/``vmap``; ``headroom > 1`` leaves room for Gaussians that
    move or grow during optimization.

    **Arguments:**

    - ``gaussians``: the map.
    - ``cameras``: one :class:`~raem_jax.camera.Camera` or a stacked one.
    - ``headroom``: factor on the exact pair count before bucketing.

    **Returns:** a power of two >= :data:`MIN_PAIR_CAPACITY` (a Python int).
    """
    return _bucket(math.ceil(int(_max_pairs(gaussians, cameras)) * headroom))


#: Pairs per Gaussian slot of :func:`default_pair_capacity`.
DEFAULT_PAIRS_PER_SLOT = 8


def default_pair_capacity(gaussians: Gaussians) -> int:
    """The pair capacity used inside a caller's ``jit`` when none is given: 8 pairs per slot, bucketed."""
    return _bucket(DEFAULT_PAIRS_PER_SLOT * gaussians.capacity)


def resolve_pair_capacity(fn: str, gaussians: Gaussians, cameras: Camera, given: int | None) -> int:
    """The one rule for the static pair capacity of every entry point that bins tiles.

    ``given`` (the caller's ``pair_capacity`` argument): a positive integer, used as is (pairs beyond it are dropped; ``render`` counts the
    tiles that lost some in ``overflow``). Not given, called eagerly: the exact capacity of
    :func:`pair_capacity` (the largest of a stacked camera's views). Not given, inside a caller's
    ``jit``/``vmap`` (the list lengths are unknown while tracing): :func:`default_pair_capacity`;
    pass ``pair_capacity(gaussians, cameras)`` computed outside ``jit`` to be exact.
    """
    if given is not None:
        return check_positive_int(fn, "pair_capacity", given)
    if is_traced(gaussians, cameras):
        return default_pair_capacity(gaussians)
    return pair_capacity(gaussians, cameras)



def depth_order(depth: Float[Array, " n"], valid: Bool[Array, " n"]) -> Int[Array, " n"]:
    """Front-to-back order of splats (valid ones first), ties by index: a stable argsort of depth.

    An LSD radix sort whose passes are single-array 32-bit sorts of (digit, position) keys (cheaper
    on XLA's CPU backend than a key-value sort: ``docs/benchmarks.md``). Depths are compared on the 31-bit
    pattern of their float32 value, truncated to ``passes * (32 - ceil(log2 n))`` bits: exact for
    n <= 65536; to a relative 4e-6 (about 0.01 mm at 3 m) up to 2^19 splats and better than 1e-6
    up to 2^21 (three passes); depths closer than that are ordered by index.
    """
    n = depth.shape[0]
    pos_bits = max(1, (n - 1).bit_length())
    digit_bits = 32 - pos_bits
    if digit_bits < 8:
        raise ValueError(f"depth_order: {n} splats are too many for 32-bit sort keys")
    passes = 2 if n <= 2**19 else 3
    key_bits = min(31, passes * digit_bits)
    bits = jax.lax.bitcast_convert_type(jnp.abs(depth).astype(jnp.float32), jnp.uint32)  # 31 bits
    q = jnp.where(valid, bits >> (31 - key_bits), jnp.uint32(2**key_bits - 1))
    pos = jnp.arange(n, dtype=jnp.uint32)
    mask = jnp.uint32(2**pos_bits - 1)
    order = jnp.arange(n, dtype=jnp.int32)
    for shift in range(0, key_bits, digit_bits):
        digit = (q[order] >> shift) & jnp.uint32(2 ** min(digit_bits, key_bits - shift) - 1)
        order = order[(sort_keys((digit << pos_bits) | pos) & mask).astype(jnp.int32)]
    return order


def _pairs(proj: ProjectedGaussians, tiles_x: int, tiles_y: int, tile: int, capacity: int):
    """The (splat, tile) pairs in splat order, in ``capacity`` slots, with the splats' tile rectangles.

    Returns the splat and tile of every slot, whether the slot holds a pair, the rectangles and
    the total number of pairs (which may exceed ``capacity``; the pairs beyond it are dropped).
    """
    n = proj.depth.shape[0]
    rects = _tile_rects(proj, tiles_x, tiles_y, tile)
    x0, x1, y0, y1, touches = rects
    w = x1 - x0 + 1
    area = jnp.where(touches, w * (y1 - y0 + 1), 0)
    incl = jnp.cumsum(area)
    total = incl[-1] if n else jnp.zeros((), jnp.int32)
    excl = incl - area
    # Pair k belongs to the splat whose [excl, incl) range holds k: mark range starts, running max.
    ids = jnp.arange(n, dtype=jnp.int32)
    starts = jnp.zeros(capacity, jnp.int32).at[jnp.where(area > 0, excl, capacity)].max(ids, mode="drop")
    g = jax.lax.cummax(starts)
    k = jnp.arange(capacity, dtype=jnp.int32)
    local = k - excl[g]
    tx, ty = x0[g] + local % w[g], y0[g] + local // w[g]
    return g, tx, ty, k < total, rects, total


def _sorted_keys(tile_id, g, rank, used, n: int):
    """Ascending ``tile * n + rank`` keys of the used pair slots; unused slots sort last."""
    nn = jnp.uint32(max(n, 1))
    key = tile_id.astype(jnp.uint32) * nn + rank[g].astype(jnp.uint32)
    return sort_keys(jnp.where(used, key, jnp.uint32(2**32 - 1)))


def _list_bounds(key, n_tiles: int, nn):
    """First pair and pair count of every tile in a sorted key array."""
    bounds = jnp.searchsorted(key, jnp.arange(n_tiles + 1, dtype=jnp.uint32) * nn, method="scan_unrolled")
    bounds = bounds.astype(jnp.int32)
    return bounds[:-1], bounds[1:] - bounds[:-1]


def _rect_counts(rects, tiles_x: int, tiles_y: int):
    """Full per-tile list lengths from a 2D difference array of the splats' tile rectangles."""
    x0, x1, y0, y1, touches = rects
    one = touches.astype(jnp.int32)
    diff = jnp.zeros((tiles_y + 1, tiles_x + 1), jnp.int32)
    diff = diff.at[y0, x0].add(one).at[y0, x1 + 1].add(-one)
    diff = diff.at[y1 + 1, x0].add(-one).at[y1 + 1, x1 + 1].add(one)
    return jnp.cumsum(jnp.cumsum(diff, 0), 1)[:tiles_y, :tiles_x].reshape(-1)


def bin_tiles(
    proj: ProjectedGaussians,
    width: int,
    height: int,
    capacity: int,
    *,
    tile: int = FINE_TILE,
    tile_capacity: int | None = None,
) -> TileBins:
    """Front-to-back splat lists of ``tile`` x ``tile`` tiles, in ``capacity`` (tile, splat) slots.

    Pairs are sorted by tile, then by depth (ties: lower index first). With ``tile_capacity``,
    each list keeps only the splats among the first ``tile_capacity`` of its 16 x 16 tile's list
    (the capped render's truncation, whatever ``tile`` divides 16): the 16 x 16 lists are binned as well, and
    each finer list is cut at the depth rank of its 16 x 16 tile's last kept splat. Pairs beyond
    ``capacity`` are dropped; ``true_count`` keeps every list's full length, so that truncation
    is counted exactly.
    """
    if tile_capacity is not None and TILE % tile:
        raise ValueError(f"bin_tiles: a truncated list needs a tile size dividing {TILE}, got {tile}")
    tiles_x, tiles_y = _tile_grid(width, height, tile)
    n_tiles = tiles_x * tiles_y
    n = proj.depth.shape[0]
    if n_tiles * max(n, 1) >= 2**32 - 1:
        raise ValueError(
            f"bin_tiles: {n_tiles} tiles x {n} Gaussians overflows the 32-bit sort key; "
            "render at a lower resolution or in parts"
        )
    order = depth_order(proj.depth, proj.valid & (proj.opacity > ALPHA_MIN))
    rank = jnp.zeros(n, jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
    nn = jnp.uint32(max(n, 1))
    g, tx, ty, used, rects, total = _pairs(proj, tiles_x, tiles_y, tile, capacity)
    key = _sorted_keys(ty * tiles_x + tx, g, rank, used, n)
    gaussian = order[(key % nn).astype(jnp.int32)]
    start, count = _list_bounds(key, n_tiles, nn)
    # The sorted lists are complete unless the pairs overflowed the capacity.
    true_count = jnp.where(total <= capacity, count, _rect_counts(rects, tiles_x, tiles_y))

    if tile_capacity is not None:
        # A splat's 16 x 16 pairs are its pairs with the first of its tiles inside each 16 x 16 tile.
        k = TILE // tile
        coarse_x, coarse_y = -(-tiles_x // k), -(-tiles_y // k)
        x0, _, y0, _, _ = rects
        first = (tx == jnp.maximum(x0[g], tx - tx % k)) & (ty == jnp.maximum(y0[g], ty - ty % k))
        coarse_key = _sorted_keys((ty // k) * coarse_x + tx // k, g, rank, used & first, n)
        coarse_start, coarse_count = _list_bounds(coarse_key, coarse_x * coarse_y, nn)
        last = coarse_key[jnp.clip(coarse_start + tile_capacity - 1, 0, capacity - 1)] % nn
        limit = jnp.where(coarse_count > tile_capacity, last, nn - 1)  # largest depth rank kept
        ty, tx = np.divmod(np.arange(n_tiles), tiles_x)
        parent = jnp.asarray((ty // k) * coarse_x + tx // k, jnp.int32)
        query = jnp.arange(n_tiles, dtype=jnp.uint32) * nn + limit[parent]
        end = jnp.searchsorted(key, query, side="right", method="scan_unrolled").astype(jnp.int32)
        count = jnp.minimum(count, end - start)
    return TileBins(gaussian, start, count, true_count, tiles_x, tiles_y, tile, width, height, tile_capacity)

