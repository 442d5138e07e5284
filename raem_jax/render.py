"""Differentiable tile-based splatting of isotropic Gaussians (SPEC 4), in pure JAX.

The renderer has three stages, each a pure function:

1. :func:`project` maps Gaussians to image-space splats (center ``(u, v)`` in pixels, screen radius
   ``r = f s / z`` with ``f = (fx + fy) / 2``, opacity, camera depth ``z``). Gaussians with
   ``z <= near`` or ``z >= far`` are culled.
2. :func:`bin_tiles` assigns splats to the tiles their square of half-width
   ``r sqrt(2 ln(255 o))`` overlaps and sorts every tile's list front to back. Lists live in one
   flat array of (tile, depth-rank) keys, so a tile's list may be of any length; its size, the
   *pair capacity*, is a static shape (see :func:`pair_capacity`). Renders use 8 x 8 tiles
   (:data:`FINE_TILE`), whose shorter lists cost less per pixel; a capped render cuts each of
   them where SPEC 4's truncated 16 x 16 list ends, so its image is that of the 16 x 16 tiles.
3. :func:`composite` blends per-splat features front to back for every pixel of a block of tiles
   at once, scanning the tile lists slot by slot in chunks until every pixel has ended (the 1e-4
   transmittance rule) or the lists are exhausted; tiles are sorted by list length into blocks
   that stop on their own. Its custom VJP rebuilds the transmittance backwards from its final
   value, as the reference CUDA rasterizers do; the same reverse traversal
   (:func:`reverse_traversal`) gives Fisher diagonals and any other per-slot reduction, and the
   forward one (:func:`forward_traversal`) folds any per-pixel reduction (ray entropy, EIG scores)
   through a slot function.

:func:`render` chains them into ``RenderOutput(rgb, depth, silhouette, overflow)``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .camera import Camera
from .gaussians import Gaussians

__all__ = [
    "ALPHA_MAX",
    "ALPHA_MIN",
    "FINE_TILE",
    "TILE",
    "TRANSMITTANCE_MIN",
    "ProjectedGaussians",
    "RenderOutput",
    "TileBins",
    "ForwardContext",
    "Traversal",
    "SlotContext",
    "bin_tiles",
    "composite",
    "count_pairs",
    "depth_order",
    "forward_traversal",
    "pair_capacity",
    "project",
    "render",
    "render_features",
    "reverse_traversal",
    "sort_keys",
    "tiles_to_image",
]

#: Opacity cap of one contribution.
ALPHA_MAX = 0.99
#: Contributions below this alpha are skipped.
ALPHA_MIN = 1.0 / 255.0
#: A contribution that would bring the transmittance below this ends the pixel's list.
TRANSMITTANCE_MIN = 1e-4
#: Tile side in pixels.
TILE = 16
#: Slots composited per iteration of the traversal loop (unrolled inside it).
CHUNK = 16
#: Tile side of the complete (uncapped) renders: lists of smaller tiles hold fewer splats per pixel,
#: and complete renders do not depend on the tiling (the 16 x 16 tiles define only truncation).
FINE_TILE = 8
#: Pixels per block of tiles in the traversals: tiles are sorted by list length and processed in
#: blocks of about this many pixels, each block's loop ending with its own longest list.
BLOCK_PIXELS = 8192
#: Smallest pair capacity bucket.
MIN_PAIR_CAPACITY = 4096


class RenderOutput(eqx.Module):
    """A rendered view: color, z-depth and silhouette images, and the truncated-tile count."""

    rgb: Float[Array, "*batch h w 3"]
    depth: Float[Array, "*batch h w"]
    silhouette: Float[Array, "*batch h w"]
    overflow: Int[Array, "*batch"]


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


class Traversal(eqx.Module):
    """Per-pixel state left by the forward traversal, enough to run it backwards."""

    transmittance: Float[Array, "t q"]  # final transmittance T of each of a tile's q pixels
    end: Int[Array, "t q"]  # slots composited before the pixel's list ended
    length: Int[Array, " t"]  # slots scanned per tile (list length, capped)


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
    # R p + t as three fused multiply-adds per row (a (n, 3) x (3, 3) matmul runs as a library call,
    # measured 10 ms for 4e5 Gaussians on the CPU backend against well under 1 ms fused)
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
    return max(MIN_PAIR_CAPACITY, 1 << max(int(n) - 1, 0).bit_length())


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
    """
    return _bucket(math.ceil(int(_max_pairs(gaussians, cameras)) * headroom))


def _host_sort(keys: Array) -> Array:
    return jax.pure_callback(
        lambda a: np.sort(np.asarray(a), axis=-1),
        jax.ShapeDtypeStruct(keys.shape, keys.dtype),
        keys,
        vmap_method="broadcast_all",
    )


def sort_keys(keys: Int[Array, " n"]) -> Int[Array, " n"]:
    """Ascending sort of one unsigned-integer key array (the renderer's only sort primitive).

    On the CPU backend it runs NumPy's vectorized sort through a host callback, measured 10x
    faster than XLA's comparator sort (1.5 ms against 15 ms for 262,144 keys on the 2-core
    machine); on every other backend it is ``jnp.sort``. Equal keys are identical, so both give
    the same result.
    """
    return jax.lax.platform_dependent(keys, cpu=_host_sort, default=jnp.sort)


def depth_order(depth: Float[Array, " n"], valid: Bool[Array, " n"]) -> Int[Array, " n"]:
    """Front-to-back order of splats (valid ones first), ties by index: a stable argsort of depth.

    An LSD radix sort whose passes are single-array 32-bit sorts of (digit, position) keys, several
    times cheaper on XLA's CPU backend than a key-value sort. Depths are compared on the 31-bit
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
    (SPEC 4's truncation, whatever ``tile`` divides 16): the 16 x 16 lists are binned as well, and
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


# ---------------------------------------------------------------------------------- traversal
def _pixel_grid(bins: "TileBins", dtype) -> tuple[Array, Array]:
    """Pixel-center coordinates (t, tile^2) of every tile's pixels, row-major within the tile."""
    tile = bins.tile
    iy, ix = np.divmod(np.arange(tile * tile), tile)
    ty, tx = np.divmod(np.arange(bins.tiles_x * bins.tiles_y), bins.tiles_x)
    px = (tx[:, None] * tile + ix[None, :] + 0.5).astype(np.float64)
    py = (ty[:, None] * tile + iy[None, :] + 0.5).astype(np.float64)
    return jnp.asarray(px, dtype), jnp.asarray(py, dtype)


def tiles_to_image(x: Array, bins: "TileBins", width: int, height: int) -> Array:
    """(t, tile^2, ...) tile-major pixels (the traversals' layout) to an (h, w, ...) image."""
    rest, tile = x.shape[2:], bins.tile
    x = x.reshape((bins.tiles_y, bins.tiles_x, tile, tile) + rest)
    x = jnp.moveaxis(x, 2, 1).reshape((bins.tiles_y * tile, bins.tiles_x * tile) + rest)
    return x[:height, :width]


class _Slot(eqx.Module):
    """One list slot of every tile, evaluated at every pixel of the tile."""

    gid: Int[Array, " t"]  # splat index per tile
    in_list: Bool[Array, " t"]  # the tile's list reaches this slot
    dx: Float[Array, "t q"]  # pixel center - splat center, x (px)
    dy: Float[Array, "t q"]
    radius: Float[Array, " t"]
    opacity: Float[Array, " t"]
    gauss: Float[Array, "t q"]  # exp(-d^2 / (2 r^2))
    alpha: Float[Array, "t q"]  # min(0.99, o * gauss), 0 past the list's end
    features: Float[Array, "f t"]


def _pair_table(proj: ProjectedGaussians, features, bins: TileBins):
    """Per-pair rows ``(u, v, r, o, features...)`` in list order, gathered once per traversal."""
    radius = jnp.where(proj.valid, proj.radius, 1.0)
    per_splat = jnp.concatenate([proj.uv, radius[:, None], proj.opacity[:, None], features], 1)
    return per_splat[bins.gaussian]


def _chunk_rows(table, start, j0, chunk: int):
    """Rows of list slots ``j0 .. j0 + chunk - 1`` of every tile: (t, chunk, k) and the pair indices."""
    idx = jnp.clip(start[:, None] + j0 + jnp.arange(chunk, dtype=jnp.int32), 0, table.shape[0] - 1)
    return table[idx], idx


class _Blocks(eqx.Module):
    """Tiles regrouped into blocks of similar list length, so each block's loop stops on its own."""

    order: Int[Array, " m"]  # tile of each blocked slot (padded with tile 0)
    inverse: Int[Array, " t"]  # blocked slot of each tile
    start: Int[Array, "b bt"]
    length: Int[Array, "b bt"]
    px: Float[Array, "b bt q"]
    py: Float[Array, "b bt q"]
    inside: Bool[Array, "b bt q"]  # pixel lies in the image (not in a partial tile's padding)

    def split(self, x):
        """(t, ...) tile-major array -> (b, bt, ...) blocks."""
        b, bt = self.start.shape
        return x[self.order].reshape((b, bt) + x.shape[1:])

    def merge(self, x):
        """(b, bt, ...) blocks -> (t, ...) tile-major array."""
        return x.reshape((-1,) + x.shape[2:])[self.inverse]


def _blocks(bins: TileBins, length, dtype) -> _Blocks:
    px, py = _pixel_grid(bins, dtype)
    n_tiles, n_pix = px.shape
    per_block = max(1, min(n_tiles, BLOCK_PIXELS // n_pix))
    n_blocks = -(-n_tiles // per_block)
    pad = n_blocks * per_block - n_tiles
    order = jnp.argsort(-length, stable=True).astype(jnp.int32)  # longest lists first
    order = jnp.concatenate([order, jnp.zeros(pad, jnp.int32)])
    inverse = jnp.zeros(n_tiles, jnp.int32).at[order[:n_tiles]].set(jnp.arange(n_tiles, dtype=jnp.int32))
    blocked_len = jnp.where(jnp.arange(order.shape[0]) < n_tiles, length[order], 0)
    shape = (n_blocks, per_block)
    width = bins.width or bins.tiles_x * bins.tile
    height = bins.height or bins.tiles_y * bins.tile
    inside = (px[order] < width) & (py[order] < height)
    return _Blocks(
        order,
        inverse,
        bins.start[order].reshape(shape),
        blocked_len.reshape(shape),
        px[order].reshape(shape + (n_pix,)),
        py[order].reshape(shape + (n_pix,)),
        inside.reshape(shape + (n_pix,)),
    )


def _slot(j, row, length, px, py, gid=None):
    """Slot ``j`` of every tile from its gathered row (t, k)."""
    in_list = (j >= 0) & (j < length)
    u, v, r, o = row[:, 0], row[:, 1], row[:, 2], row[:, 3]
    dx = px - u[:, None]
    dy = py - v[:, None]
    gauss = jnp.exp(-(dx * dx + dy * dy) * (0.5 / (r * r))[:, None])
    alpha = jnp.minimum(ALPHA_MAX, o[:, None] * gauss)
    alpha = jnp.where(in_list[:, None], alpha, 0.0)
    return _Slot(gid, in_list, dx, dy, r, o, gauss, alpha, row[:, 4:].T)


class ForwardContext(eqx.Module):
    """What the forward traversal knows at one slot, for every pixel of every tile.

    ``composited`` marks pixels where the slot's splat is composited (alive, ``alpha >= 1/255`` and
    not ending the pixel), ``trans`` is the transmittance before it, ``weight = alpha T`` its
    compositing weight (0 where not composited) and ``acc`` the composited features of the slots in
    front of it, ``sum_{k < i} w_k f_k``. ``slot.features`` also holds the ``extra`` columns.
    """

    slot: _Slot
    composited: Bool[Array, "t q"]
    trans: Float[Array, "t q"]
    weight: Float[Array, "t q"]
    acc: tuple[Float[Array, "t q"], ...]


def forward_traversal(
    proj: ProjectedGaussians,
    features: Float[Array, "n f"],
    bins: TileBins,
    *,
    extra: Float[Array, "n e"] | None = None,
    slot_fn: Callable | None = None,
    carry_init=(),
    record: bool = True,
    chunk: int = CHUNK,
):
    """Front-to-back compositing of ``features`` over every tile's list: ``sum_i w_i f_i``.

    ``w_i = alpha_i T_i``. ``slot_fn(ctx, carry) -> carry``, if given, folds every slot's
    :class:`ForwardContext` into a pytree of per-pixel ``(t, tile^2)`` arrays (``carry_init``, in
    tile order): a per-pixel reduction in the same pass (ray entropy, EIG scores). ``extra``
    per-splat columns ride along in ``ctx.slot.features`` without being composited. Returns the
    feature-major, tile-major pixel sums ``(f, t, q)``, the :class:`Traversal` state that
    :func:`reverse_traversal` needs (``None`` with ``record=False``, which saves the per-pixel end
    slot: an ended pixel's transmittance is set to 0 instead) and the final carry (tile order).
    """
    dtype = features.dtype
    n_feat = features.shape[1]
    length = bins.count
    blocks = _blocks(bins, length, dtype)
    table = _pair_table(proj, features if extra is None else jnp.concatenate([features, extra], 1), bins)

    def run_block(block):
        start, length, px, py, carry = block
        shape = px.shape
        max_len = jnp.max(length)

        def step(j, row, state):
            trans, acc, end, carry = state
            s = _slot(j, row, length, px, py)
            hit = s.alpha >= ALPHA_MIN
            if record:
                hit = hit & (end >= j)  # not ended before this slot (end starts at the list length)
            t_next = trans * (1.0 - s.alpha)
            stop = hit & (t_next < TRANSMITTANCE_MIN)  # an ended pixel (T = 0 unrecorded) stops again
            comp = hit & ~stop
            w = jnp.where(comp, s.alpha * trans, 0.0)
            if slot_fn is not None:
                carry = slot_fn(ForwardContext(s, comp, trans, w, acc), carry)
            acc = tuple(a + w * s.features[f][:, None] for f, a in enumerate(acc))
            if record:
                return jnp.where(comp, t_next, trans), acc, jnp.where(stop, j, end), carry
            return jnp.where(comp, t_next, jnp.where(stop, 0.0, trans)), acc, end, carry

        def body(loop):
            j0, state = loop
            rows, _ = _chunk_rows(table, start, j0, chunk)
            for c in range(chunk):
                state = step(j0 + c, rows[:, c], state)
            return j0 + chunk, state

        def more(loop):
            j0, (trans, _, end, _) = loop
            alive = end >= j0 if record else trans > 0.0
            return (j0 < max_len) & jnp.any(alive & (j0 < length)[:, None])

        trans = jnp.ones(shape, dtype)
        acc = tuple(jnp.zeros(shape, dtype) for _ in range(n_feat))
        end = jnp.broadcast_to(length[:, None], shape).astype(jnp.int32) if record else ()
        init = (jnp.int32(0), (trans, acc, end, carry))
        _, (trans, acc, end, carry) = jax.lax.while_loop(more, body, init)
        return trans, (jnp.stack(acc) if acc else jnp.zeros((0,) + shape, dtype)), end, carry

    xs = (blocks.start, blocks.length, blocks.px, blocks.py, jax.tree.map(blocks.split, carry_init))
    trans, acc, end, carry = jax.lax.map(run_block, xs)
    acc = jnp.moveaxis(blocks.merge(jnp.moveaxis(acc, 2, 1)), 1, 0) if n_feat else jnp.zeros((0,) + bins.count.shape + acc.shape[-1:], dtype)
    carry = jax.tree.map(blocks.merge, carry)
    if not record:
        return acc, None, carry
    trans, end = blocks.merge(trans), blocks.merge(end)
    return acc, Traversal(trans, jnp.minimum(end, length[:, None]), length), carry


class SlotContext(eqx.Module):
    """What the reverse traversal knows at one slot, for every pixel of every tile.

    ``contrib`` marks pixels where the slot's splat was composited, ``trans`` is the transmittance
    before it, ``weight = alpha T`` its compositing weight and ``dalpha_dtheta`` the derivatives
    ``d alpha / d (u, v, r, o)`` (zero where alpha is clamped at 0.99). With ``after_f`` the sum of
    ``w_k f_k`` over the slots behind this one (a carry of ``slot_fn``),
    ``d out_f / d alpha = f T - after_f / (1 - alpha)``. Pixels of a partial tile that lie outside
    the image are never ``contrib``, so their ``weight`` and ``dalpha_dtheta`` are 0.
    """

    slot: _Slot
    contrib: Bool[Array, "t q"]
    trans: Float[Array, "t q"]
    inv_one_minus: Float[Array, "t q"]  # 1 / (1 - alpha) where composited, else 1
    weight: Float[Array, "t q"]
    dalpha_dtheta: tuple[Float[Array, "t q"], ...]


def reverse_traversal(
    proj: ProjectedGaussians,
    features: Float[Array, "n f"],
    bins: TileBins,
    trav: Traversal,
    slot_fn: Callable,
    carry_init,
    n_out: int,
    *,
    chunk: int = CHUNK,
) -> Float[Array, "n k"]:
    """Back-to-front pass over the composited slots, reducing every slot over its pixels.

    The transmittance is rebuilt backwards from its final value, ``T_i = T_{i+1} / (1 - alpha_i)``.
    ``slot_fn(ctx, carry) -> (rows, carry)`` maps a :class:`SlotContext` and its own carry to per-tile
    rows ``(t, n_out)``; the rows are summed into the slot's splat, giving an ``(n, n_out)`` array (a
    VJP, a Fisher second moment, ...). ``carry_init`` is a pytree of per-pixel ``(t, tile^2)``
    arrays in tile order (e.g. the features composited behind the slot, or per-pixel constants
    such as a cotangent, returned unchanged): tiles run in blocks, so ``slot_fn`` sees them, and
    ``ctx``, for the tiles of one block at a time. ``chunk`` slots are gathered and unrolled per
    loop iteration (a heavy ``slot_fn`` may prefer fewer).
    """
    dtype = features.dtype
    n = features.shape[0]
    table = _pair_table(proj, features, bins)
    blocks = _blocks(bins, trav.length, dtype)

    def run_block(out, block):
        start, length, px, py, inside, end, trans, carry = block
        n_chunks = -(-jnp.max(end) // chunk)

        def step(j, row, gid, state):
            trans, carry = state
            s = _slot(j, row, length, px, py, gid)
            contrib = (j < end) & (s.alpha >= ALPHA_MIN) & inside
            inv_one_minus = 1.0 / jnp.where(contrib, 1.0 - s.alpha, 1.0)
            t_before = trans * inv_one_minus
            weight = jnp.where(contrib, s.alpha * t_before, 0.0)
            unclamped = contrib & (s.opacity[:, None] * s.gauss < ALPHA_MAX)
            a = jnp.where(unclamped, s.alpha, 0.0)  # d alpha / d log-gauss
            inv_r2 = 1.0 / (s.radius * s.radius)
            inv_r3 = (inv_r2 / s.radius)[:, None]
            inv_r2 = inv_r2[:, None]
            dalpha_dtheta = (
                a * s.dx * inv_r2,
                a * s.dy * inv_r2,
                a * (s.dx * s.dx + s.dy * s.dy) * inv_r3,
                jnp.where(unclamped, s.gauss, 0.0),
            )
            ctx = SlotContext(s, contrib, t_before, inv_one_minus, weight, dalpha_dtheta)
            rows, carry = slot_fn(ctx, carry)
            rows = jnp.where(s.in_list[:, None], rows, 0.0)
            return (jnp.where(contrib, t_before, trans), carry), rows

        def body(loop):
            k, state, out = loop
            j0 = (n_chunks - 1 - k) * chunk  # chunks from the back, slots within it backwards
            rows, idx = _chunk_rows(table, start, j0, chunk)
            gids = bins.gaussian[idx]
            results = [None] * chunk
            for c in reversed(range(chunk)):
                state, results[c] = step(j0 + c, rows[:, c], gids[:, c], state)
            return k + 1, state, out.at[gids].add(jnp.stack(results, 1))

        _, _, out = jax.lax.while_loop(lambda c: c[0] < n_chunks, body, (jnp.int32(0), (trans, carry), out))
        return out, None

    per_pixel = (trav.end, trav.transmittance, carry_init)
    xs = (blocks.start, blocks.length, blocks.px, blocks.py, blocks.inside) + jax.tree.map(blocks.split, per_pixel)
    out, _ = jax.lax.scan(run_block, jnp.zeros((n, n_out), dtype), xs)
    return out


# ---------------------------------------------------------------------------------- composite
@jax.custom_vjp
def _composite(uv, radius, opacity, features, static_arrays):
    depth, valid, bins = static_arrays
    proj = ProjectedGaussians(uv, radius, opacity, depth, valid)
    acc, _, _ = forward_traversal(proj, features, bins, record=False)
    return acc


def _composite_fwd(uv, radius, opacity, features, static_arrays):
    depth, valid, bins = static_arrays
    proj = ProjectedGaussians(uv, radius, opacity, depth, valid)
    acc, trav, _ = forward_traversal(proj, features, bins)
    return acc, (uv, radius, opacity, features, static_arrays, trav)


def _composite_bwd(res, g_acc):
    uv, radius, opacity, features, static_arrays, trav = res
    depth, valid, bins = static_arrays
    proj = ProjectedGaussians(uv, radius, opacity, depth, valid)
    n_feat = features.shape[1]

    def slot_fn(ctx: SlotContext, carry):
        # The cotangent of every feature rides in the carry (it is per pixel, blocked with the
        # tiles); the cotangent contracted with the features behind the slot is the running sum.
        # d alpha / d (u, v, r, o) = G (o dx / r^2, o dy / r^2, o d^2 / r^3, 1): the pixel sums run
        # over (dx, dy, d^2, 1) times h = g_alpha G, and the per-slot constants come after (G is
        # 0 wherever the slot is not composited, so g_alpha needs no mask).
        g_after, g = carry
        s = ctx.slot
        g_value = sum(gf * s.features[f][:, None] for f, gf in enumerate(g))  # sum_f g_f f_i
        h = (g_value * ctx.trans - g_after * ctx.inv_one_minus) * ctx.dalpha_dtheta[3]
        sums = [jnp.sum(h * s.dx, 1), jnp.sum(h * s.dy, 1), jnp.sum(h * (s.dx * s.dx + s.dy * s.dy), 1), jnp.sum(h, 1)]
        k_uv = s.opacity / (s.radius * s.radius)
        g_theta = [sums[0] * k_uv, sums[1] * k_uv, sums[2] * (k_uv / s.radius), sums[3]]
        g_feat = [jnp.sum(ctx.weight * gf, 1) for gf in g]
        return jnp.stack(g_theta + g_feat, -1), (g_after + ctx.weight * g_value, g)

    carry = (jnp.zeros_like(trav.transmittance), tuple(g_acc))
    out = reverse_traversal(proj, features, bins, trav, slot_fn, carry, 4 + n_feat)
    out = jnp.where(valid[:, None], out, 0.0)
    return out[:, :2], out[:, 2], out[:, 3], out[:, 4:], None


_composite.defvjp(_composite_fwd, _composite_bwd)


def composite(
    proj: ProjectedGaussians,
    features: Float[Array, "n f"],
    bins: TileBins,
    width: int,
    height: int,
) -> Float[Array, "h w f"]:
    """Differentiable ``sum_i w_i f_i`` image of per-splat features (custom VJP, reverse traversal).

    The lists are those of ``bins``, truncated there if it was binned with a ``tile_capacity``.
    """
    static_arrays = (
        jax.lax.stop_gradient(proj.depth),
        proj.valid,
        jax.tree.map(jax.lax.stop_gradient, bins),
    )
    acc = _composite(proj.uv, proj.radius, proj.opacity, features, static_arrays)
    return tiles_to_image(jnp.moveaxis(acc, 0, -1), bins, width, height)


def _overflow(bins: TileBins) -> Int[Array, ""]:
    """Number of 16 x 16 tiles whose list was truncated (by ``tile_capacity`` or the pair capacity)."""
    cut = (bins.count < bins.true_count).reshape(bins.tiles_y, bins.tiles_x)
    k = TILE // bins.tile
    if k > 1:
        ty, tx = -(-bins.tiles_y // k), -(-bins.tiles_x // k)
        cut = jnp.pad(cut, ((0, ty * k - bins.tiles_y), (0, tx * k - bins.tiles_x)))
        cut = cut.reshape(ty, k, tx, k).any(axis=(1, 3))
    return jnp.sum(cut).astype(jnp.int32)


def _is_traced(*trees) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(trees))


def _resolve_capacity(gaussians, camera, pair_cap):
    if pair_cap is not None:
        return int(pair_cap)
    if _is_traced(gaussians, camera):
        # Inside a caller's jit/vmap the list lengths are unknown: a generous default; any
        # truncation shows in ``overflow``. Pass ``pair_capacity(...)`` to be exact.
        return _bucket(8 * gaussians.capacity)
    return pair_capacity(gaussians, camera)  # exact, the maximum over a stacked camera's views


@functools.partial(jax.jit, static_argnames=("tile_capacity", "pair_cap"))
def _render(gaussians: Gaussians, camera: Camera, extra, tile_capacity, pair_cap):
    proj = project(gaussians, camera)
    bins = bin_tiles(proj, camera.width, camera.height, pair_cap, tile_capacity=tile_capacity)
    feats = [gaussians.rgb, proj.depth[:, None], jnp.ones_like(proj.depth)[:, None]]
    if extra is not None:
        feats.append(extra)
    image = composite(proj, jnp.concatenate(feats, -1), bins, camera.width, camera.height)
    return image, _overflow(bins)


def _check_render_args(gaussians, camera, tile_capacity):
    if not isinstance(gaussians, Gaussians):
        raise TypeError(f"render: expected Gaussians, got {type(gaussians).__name__}")
    if not isinstance(camera, Camera):
        raise TypeError(f"render: expected a Camera, got {type(camera).__name__}")
    if tile_capacity is not None and (not isinstance(tile_capacity, (int, np.integer)) or tile_capacity < 1):
        raise ValueError(f"render: tile_capacity must be a positive integer or None, got {tile_capacity!r}")


def render(
    gaussians: Gaussians,
    camera: Camera,
    *,
    tile_capacity: int | None = None,
    pair_capacity: int | None = None,
) -> RenderOutput:
    """Render RGB, z-depth and silhouette of the Gaussians seen by ``camera`` (SPEC 4).

    Complete by default: every tile's list is composited until its pixels end. ``tile_capacity``
    caps the list length (for speed studies); ``overflow`` counts the tiles it truncated. A stacked
    camera renders a batch (vmap). ``pair_capacity`` fixes the static size of the tile lists; it is
    computed exactly when called eagerly (for a batch, the largest view's), and must be given
    (from :func:`pair_capacity`) to stay complete inside a caller's ``jit``/``vmap``, where a
    generous default (8 pairs per Gaussian slot) is used otherwise.
    """
    _check_render_args(gaussians, camera, tile_capacity)
    cap = _resolve_capacity(gaussians, camera, pair_capacity)
    if camera.batch_shape:
        image, overflow = jax.vmap(lambda c: _render(gaussians, c, None, tile_capacity, cap))(camera)
    else:
        image, overflow = _render(gaussians, camera, None, tile_capacity, cap)
    return RenderOutput(image[..., :3], image[..., 3], image[..., 4], overflow)


def render_features(
    gaussians: Gaussians,
    camera: Camera,
    features: Float[Array, "n f"],
    *,
    tile_capacity: int | None = None,
    pair_capacity: int | None = None,
) -> tuple[RenderOutput, Float[Array, "h w f"]]:
    """Render as :func:`render` and also composite extra per-Gaussian ``features`` (e.g. uncertainty)."""
    _check_render_args(gaussians, camera, tile_capacity)
    features = jnp.asarray(features, gaussians.dtype)
    if features.ndim != 2 or features.shape[0] != gaussians.capacity:
        raise ValueError(f"render_features: features must have shape ({gaussians.capacity}, F), got {features.shape}")
    cap = _resolve_capacity(gaussians, camera, pair_capacity)
    image, overflow = _render(gaussians, camera, features, tile_capacity, cap)
    out = RenderOutput(image[..., :3], image[..., 3], image[..., 4], overflow)
    return out, image[..., 5:]
