"""The traversal engines: front-to-back (forward) and back-to-front (reverse) passes over tile lists.

:func:`forward_traversal` blends per-splat features front to back for every pixel of a block of
tiles at once, scanning the tile lists slot by slot in chunks until every pixel has ended (the
1e-4 transmittance rule) or the lists are exhausted; tiles are sorted by list length into blocks
that stop on their own. A slot function folds any per-pixel reduction (ray entropy, EIG scores)
into the same pass. :func:`reverse_traversal` rebuilds the transmittance backwards from its final
value, as the reference CUDA rasterizers do, and reduces every slot over its pixels: the custom
VJP of :func:`raem_jax.rendering.composite`, Fisher diagonals and any other per-slot sum.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._binning import ALPHA_MAX, ALPHA_MIN, TRANSMITTANCE_MIN, ProjectedGaussians, TileBins

__all__ = [
    "BLOCKS",
    "BLOCK_PIXELS",
    "CHUNK",
    "ForwardContext",
    "SlotContext",
    "Traversal",
    "block_pixels",
    "forward_traversal",
    "reverse_traversal",
    "tiles_to_image",
]

#: Slots composited per iteration of the traversal loop (unrolled inside it).
CHUNK = 16
#: Blocks of tiles per image in the traversals: tiles are sorted by list length and processed in
#: about this many blocks, each block's loop ending with its own longest list. More blocks waste
#: fewer slot evaluations on ended pixels and pay the loop's per-iteration cost more often.
BLOCKS = 16
#: The smallest block in pixels, so that small images keep few, wide blocks.
BLOCK_PIXELS = 1024


class Traversal(eqx.Module):
    """Per-pixel state left by the forward traversal, enough to run it backwards."""

    transmittance: Float[Array, "t q"]  # final transmittance T of each of a tile's q pixels
    end: Int[Array, "t q"]  # slots composited before the pixel's list ended
    length: Int[Array, " t"]  # slots scanned per tile (list length, capped)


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

    gid: Int[Array, " t"] | None  # splat index per tile (None in the forward traversal)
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


def _slot_rows(table, start, j0, chunk: int):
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


def block_pixels(n_pixels: int) -> int:
    """Pixels per block of tiles for an image of ``n_pixels``: ``max(BLOCK_PIXELS, n_pixels // BLOCKS)``."""
    return max(BLOCK_PIXELS, n_pixels // BLOCKS)


def _blocks(bins: TileBins, length, dtype) -> _Blocks:
    px, py = _pixel_grid(bins, dtype)
    n_tiles, n_pix = px.shape
    per_block = max(1, min(n_tiles, block_pixels(n_tiles * n_pix) // n_pix))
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
            rows, _ = _slot_rows(table, start, j0, chunk)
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
    before it, ``weight = alpha T`` its compositing weight and ``dalpha_do = G`` the derivative
    ``d alpha / d o`` (the Gaussian falloff; zero where alpha is clamped at 0.99 or the slot is
    not composited). The other derivatives follow from it,
    ``d alpha / d (u, v, r) = G o (dx / r^2, dy / r^2, d^2 / r^3)``, and callers apply those per-slot
    constants after their pixel sums (:attr:`dalpha_dtheta` forms all four per pixel). With
    ``after_f`` the sum of ``w_k f_k`` over the slots behind this one (a carry of ``slot_fn``),
    ``d out_f / d alpha = f T - after_f / (1 - alpha)``. Pixels of a partial tile that lie outside
    the image are never ``contrib``, so their ``weight`` and ``dalpha_do`` are 0.
    """

    slot: _Slot
    contrib: Bool[Array, "t q"]
    trans: Float[Array, "t q"]
    inv_one_minus: Float[Array, "t q"]  # 1 / (1 - alpha) where composited, else 1
    weight: Float[Array, "t q"]
    dalpha_do: Float[Array, "t q"]  # G where composited and unclamped, else 0

    @property
    def dalpha_dtheta(self) -> tuple[Float[Array, "t q"], ...]:
        """``d alpha / d (u, v, r, o)`` per pixel (``dalpha_do`` times the per-slot constants)."""
        s, g = self.slot, self.dalpha_do
        a = g * s.opacity[:, None]
        inv_r2 = (1.0 / (s.radius * s.radius))[:, None]
        return (a * s.dx * inv_r2, a * s.dy * inv_r2, a * (s.dx * s.dx + s.dy * s.dy) * inv_r2 / s.radius[:, None], g)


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
            dalpha_do = jnp.where(unclamped, s.gauss, 0.0)
            ctx = SlotContext(s, contrib, t_before, inv_one_minus, weight, dalpha_do)
            rows, carry = slot_fn(ctx, carry)
            rows = jnp.where(s.in_list[:, None], rows, 0.0)
            return (jnp.where(contrib, t_before, trans), carry), rows

        def body(loop):
            k, state, out = loop
            j0 = (n_chunks - 1 - k) * chunk  # chunks from the back, slots within it backwards
            rows, idx = _slot_rows(table, start, j0, chunk)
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
