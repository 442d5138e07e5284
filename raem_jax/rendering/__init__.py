"""Differentiable tile-based splatting of isotropic Gaussians (docs/method.md#rendering), in pure JAX.

The renderer is a small package whose modules follow the pipeline:

1. ``_binning`` -- :func:`project` (Gaussians to image-space splats) and :func:`bin_tiles`
   (front-to-back (tile, splat) lists, of any length, in one flat array of static size, the *pair
   capacity*).
2. ``_traversal`` -- the engines: :func:`forward_traversal` (front-to-back compositing, with an
   optional per-pixel reduction) and :func:`reverse_traversal` (back-to-front, reducing every slot
   over its pixels).
3. This module -- :func:`composite` with its custom VJP (the reverse traversal), and the public
   :func:`render` / :func:`render_features` returning ``RenderOutput(rgb, depth, silhouette,
   overflow)``.

The public names are those of ``__all__``, all importable from here; the tuning constants (tile
sizes, unrolls, block and capacity sizes) live in the private modules beside the code they tune.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._checks import check_gaussians, check_positive_int, error_if, is_traced
from ..camera import Camera
from ..gaussians import Gaussians
from ._binning import (
    ALPHA_MAX,
    ALPHA_MIN,
    TILE,
    TRANSMITTANCE_MIN,
    ProjectedGaussians,
    TileBins,
    bin_tiles,
    count_pairs,
    default_pair_capacity,
    depth_order,
    pair_capacity,
    project,
    resolve_pair_capacity,
)
from ._traversal import (
    ForwardContext,
    SlotContext,
    Traversal,
    forward_traversal,
    reverse_traversal,
    tiles_to_image,
)

__all__ = [
    "ALPHA_MAX",
    "ALPHA_MIN",
    "TRANSMITTANCE_MIN",
    "ForwardContext",
    "ProjectedGaussians",
    "RenderOutput",
    "SlotContext",
    "TileBins",
    "Traversal",
    "bin_tiles",
    "composite",
    "count_pairs",
    "default_pair_capacity",
    "depth_order",
    "forward_traversal",
    "pair_capacity",
    "project",
    "render",
    "render_features",
    "render_rgbd",
    "resolve_pair_capacity",
    "reverse_traversal",
    "tiles_to_image",
]


#: Slots per loop iteration of the VJP's reverse traversal: a shorter unroll than the forward
#: traversal's, for its heavier per-slot work (the choice is in ``docs/benchmarks.md``).
VJP_CHUNK = 3


class RenderOutput(eqx.Module):
    """A rendered view: color, z-depth and silhouette images, and the truncated-tile count."""

    rgb: Float[Array, "*batch h w 3"]
    depth: Float[Array, "*batch h w"]
    silhouette: Float[Array, "*batch h w"]
    overflow: Int[Array, "*batch"]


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
        h = (g_value * ctx.trans - g_after * ctx.inv_one_minus) * ctx.dalpha_do
        sums = [jnp.sum(h * s.dx, 1), jnp.sum(h * s.dy, 1), jnp.sum(h * (s.dx * s.dx + s.dy * s.dy), 1), jnp.sum(h, 1)]
        k_uv = s.opacity / (s.radius * s.radius)
        g_theta = [sums[0] * k_uv, sums[1] * k_uv, sums[2] * (k_uv / s.radius), sums[3]]
        g_feat = [jnp.sum(ctx.weight * gf, 1) for gf in g]
        return jnp.stack(g_theta + g_feat, -1), (g_after + ctx.weight * g_value, g)

    carry = (jnp.zeros_like(trav.transmittance), tuple(g_acc))
    out = reverse_traversal(proj, features, bins, trav, slot_fn, carry, 4 + n_feat, chunk=VJP_CHUNK)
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


@functools.partial(jax.jit, static_argnames=("tile_capacity", "pair_cap", "silhouette"))
def _render(gaussians: Gaussians, camera: Camera, extra, tile_capacity, pair_cap, silhouette=True):
    proj = project(gaussians, camera)
    bins = bin_tiles(proj, camera.width, camera.height, pair_cap, tile_capacity=tile_capacity)
    feats = [gaussians.rgb, proj.depth[:, None]]
    if silhouette:
        feats.append(jnp.ones_like(proj.depth)[:, None])
    if extra is not None:
        feats.append(extra)
    image = composite(proj, jnp.concatenate(feats, -1), bins, camera.width, camera.height)
    return image, _overflow(bins)


def _check_render_args(fn: str, gaussians, camera, tile_capacity):
    check_gaussians(fn, gaussians)
    if not isinstance(camera, Camera):
        raise TypeError(f"{fn}: expected a Camera, got {type(camera).__name__}")
    if gaussians.capacity == 0:
        raise ValueError(f"{fn}: the map has 0 Gaussian slots; give it a capacity (Gaussians.empty(), with_capacity)")
    check_positive_int(fn, "tile_capacity", tile_capacity, allow_none=True)


def _check_means(fn: str, gaussians: Gaussians) -> Gaussians:
    """``gaussians``, or an error when an active slot's mean is NaN (it would render nothing, silently).

    Eagerly a ``ValueError``; inside a caller's ``jit`` an ``equinox.error_if`` on the means, so
    that the compiled call fails when it runs (:func:`raem_jax._checks.checked_jit`: the same
    ``ValueError``). The means pass through unchanged: the rendered values do not change.
    """
    bad = jnp.any(jnp.isnan(gaussians.means) & gaussians.active_bool[..., None])
    message = f"{fn}: gaussians.means contains NaN (in an active slot)"
    if not is_traced(gaussians.means, gaussians.active):
        if bool(bad):
            raise ValueError(message)
        return gaussians
    return eqx.tree_at(lambda g: g.means, gaussians, error_if(gaussians.means, bad, message))


def _output(image, overflow) -> RenderOutput:
    return RenderOutput(image[..., :3], image[..., 3], image[..., 4], overflow)


def render(
    gaussians: Gaussians,
    camera: Camera,
    *,
    tile_capacity: int | None = None,
    pair_capacity: int | None = None,
) -> RenderOutput:
    """Render RGB, z-depth and silhouette of the Gaussians seen by ``camera`` (docs/method.md#rendering).

    Complete by default: every tile's list is composited until its pixels end. A stacked camera
    renders a batch (vmap). Differentiable (custom VJP), jit- and vmap-able.

    **Arguments:**

    - ``gaussians``: the map (inactive slots never contribute). A NaN mean in an active slot is an
      error, eagerly and inside a caller's ``jit`` (see :func:`raem_jax._checks.checked_jit`).
    - ``camera``: one :class:`~raem_jax.camera.Camera`, or a stacked one for a batch of views.
    - ``tile_capacity``: cap on every 16 x 16 tile's list length, for speed studies (``None``:
      complete); ``overflow`` counts the tiles it truncated.
    - ``pair_capacity``: static size of the tile lists (:func:`resolve_pair_capacity`'s rule): exact
      when called eagerly; inside a caller's ``jit``/``vmap`` pass :func:`pair_capacity` computed
      outside it, or a generous default is used.

    **Returns:** ``RenderOutput(rgb, depth, silhouette, overflow)``: ``rgb`` (..., h, w, 3),
    ``depth`` and ``silhouette`` (..., h, w), with ``depth = sum w_i z_i`` (not normalized), and
    ``overflow`` an int32 count (``()``, or ``(C,)`` for a stacked camera).
    """
    fn = "render"
    _check_render_args(fn, gaussians, camera, tile_capacity)
    gaussians = _check_means(fn, gaussians)
    cap = resolve_pair_capacity(fn, gaussians, camera, pair_capacity)
    if camera.batch_shape:
        image, overflow = jax.vmap(lambda c: _render(gaussians, c, None, tile_capacity, cap))(camera)
    else:
        image, overflow = _render(gaussians, camera, None, tile_capacity, cap)
    return _output(image, overflow)


def render_rgbd(
    gaussians: Gaussians,
    camera: Camera,
    *,
    pair_capacity: int | None = None,
) -> tuple[Float[Array, "h w 3"], Float[Array, "h w"], Int[Array, ""]]:
    """Color and z-depth of one view as :func:`render` computes them, without the silhouette.

    The mapping loss's render: one feature fewer to composite and to carry back through the
    reverse pass. The color and depth, and their gradients, are bitwise those of :func:`render`
    (the silhouette's zero cotangent only ever added 0).

    **Arguments:**

    - ``gaussians``: the map.
    - ``camera``: one unbatched :class:`~raem_jax.camera.Camera`.
    - ``pair_capacity``: as for :func:`render`.

    **Returns:** ``(rgb (h, w, 3), depth (h, w), overflow)``, ``depth = sum w_i z_i``.
    """
    fn = "render_rgbd"
    _check_render_args(fn, gaussians, camera, None)
    if camera.batch_shape:
        raise ValueError(f"{fn}: expected one unbatched Camera, got batch shape {camera.batch_shape}")
    cap = resolve_pair_capacity(fn, gaussians, camera, pair_capacity)
    image, overflow = _render(gaussians, camera, None, None, cap, silhouette=False)
    return image[..., :3], image[..., 3], overflow


def render_features(
    gaussians: Gaussians,
    camera: Camera,
    features: Float[Array, "n f"],
    *,
    tile_capacity: int | None = None,
    pair_capacity: int | None = None,
) -> tuple[RenderOutput, Float[Array, "h w f"]]:
    """Render as :func:`render` and also composite extra per-Gaussian ``features`` (e.g. uncertainty).

    Arguments and the first return value as :func:`render` (one unbatched camera); ``features``
    is (capacity, F). Returns also the (h, w, F) image ``sum_i w_i features_i``.
    """
    fn = "render_features"
    _check_render_args(fn, gaussians, camera, tile_capacity)
    features = jnp.asarray(features, gaussians.dtype)
    if features.ndim != 2 or features.shape[0] != gaussians.capacity:
        raise ValueError(f"{fn}: features must have shape ({gaussians.capacity}, F), got {features.shape}")
    cap = resolve_pair_capacity(fn, gaussians, camera, pair_capacity)
    image, overflow = _render(gaussians, camera, features, tile_capacity, cap)
    return _output(image, overflow), image[..., 5:]
