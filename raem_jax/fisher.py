"""Fisher information of a Gaussian map per view and expected information gain (SPEC 8, FisherRF).

For a view x with rendered color ``f(x; w)`` (and depth ``D(x; w)``), the per-view Fisher diagonal is

    H(x)_j = sum_pixels sum_{c in rgb} (d f_c / d w_j)^2  +  depth_weight * sum_pixels (d D / d w_j)^2,

the exact diagonal of ``J^T J`` (unit measurement covariance), each channel squared on its own, for
every Gaussian parameter ``w_j`` (``means``, ``log_scales``, ``logit_opacities``, ``rgb``).
``EIG(x) = sum_j H(x)_j / (H_train_j + lambda)`` with ``H_train`` the sum over the captured views.

**lambda convention.** The paper's negative log-likelihood ``(y - f)^T (y - f)`` has no 1/2, so its
Hessian is ``2 J^T J``; here ``H = J^T J`` and ``lambda = 0.1`` is relative to ``J^T J`` (the paper's
``lambda = 0.1`` on ``2 J^T J`` would be 0.05 here). Scores differ from code that uses ``2 J^T J``
by that factor and that lambda; rankings differ only through lambda.

**How it is computed (never a dense Jacobian).** Inside a pixel, every output derivative with
respect to Gaussian i goes through the slot's eight image-space values
``theta = (u, v, r, o, c_r, c_g, c_b, z)``: for color channel c the gradient is
``g_c = (dout_c/dalpha * dalpha/d(u, v, r, o), w e_c, 0)`` and for depth
``g_D = (dD/dalpha * dalpha/d(u, v, r, o), 0, w)``, with ``w = alpha T`` the compositing weight.
The reverse traversal of the renderer (:func:`raem_jax.render.reverse_traversal`) visits every
(tile, slot) pair once and reduces the pixel sums of the 8 x 8 second moment
``M_i = sum_p (sum_c g_c g_c^T + depth_weight g_D g_D^T)`` to the 8 numbers per slot that the
diagonal needs (11 with depth: the (u, v, r) block, the opacity term, the (u, v, r)-depth cross
terms and ``sum_p w^2``; no parameter moves both a color and the geometry, nor both the opacity
and (u, v, r, z), so the other terms never reach it),
scattered into the slot's Gaussian. Then ``H_i = diag(J_i^T M_i J_i)`` with ``J_i = d theta /
d (mean, log_scale, logit, rgb)`` (sparse, analytic: :func:`_image_jacobian`). Only
active Gaussians in front of the camera reach a tile list; every other one gets 0.

**Scores without diagonals.** :func:`eig_scores` never forms ``H(x)`` nor sums anything back to
Gaussians: ``sum_j inv_j H_j = sum M_(theta theta') Q_(theta theta')`` with ``Q = J diag(inv) J^T``
(``inv = 1 / (H_train + lambda)``, :func:`_score_coefficients`), so every slot's contribution is a
density over its pixels. A first forward pass composites every pixel's final color ``C``; a
second folds the densities into one per-pixel sum, each slot's ``d out / d alpha`` formed as
``(f_i T_i - R) / (1 - alpha)`` with ``R = C - sum_{j<i} w_j f_j`` (:func:`_score_slot_fn`): two forward passes
and no reverse one. :func:`eig_per_gaussian` keeps the per-Gaussian shares (reverse traversal,
one contracted number per slot).

**Batches of views.** :func:`accumulate` and :func:`eig_scores` take a list or a stacked Camera,
split it into chunks of ``chunk`` views (the last chunk padded by repeating its last view, whose
results are dropped) and run one jit-compiled function per chunk (``lax.map`` over its views): one compilation per
chunk size and pair capacity, whatever the number of views. :data:`CONCURRENT_CHUNKS` chunks are
in flight at once, from host threads (:func:`map_chunks`). The pair capacity (static size of the
tile lists) is computed once for all the views. ``scale < 1`` scores every candidate at a lower
resolution (:meth:`Camera.scaled`); the diagonal is a pixel sum, so only the ranking matters there
(``docs/fisher.md`` reports the rank correlation it keeps).
"""

from __future__ import annotations

import concurrent.futures
import functools
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .render import (
    ALPHA_MAX,
    FINE_TILE,
    TILE,
    ForwardContext,
    SlotContext,
    bin_tiles,
    forward_traversal,
    pair_capacity as _pair_capacity,
    project,
    render_features,
    reverse_traversal,
    tiles_to_image,
)
from .camera import Camera, stack_cameras
from .gaussians import Gaussians

__all__ = [
    "N_PARAMS",
    "accumulate",
    "eig_scores",
    "eig_per_gaussian",
    "pack_parameters",
    "uncertainty_image",
    "unpack_parameters",
    "view_fisher_diagonal",
]

#: Parameters per Gaussian, in packed order: mean x, y, z, log scale, opacity logit, r, g, b.
N_PARAMS = 8
#: Default number of views per compiled chunk.
DEFAULT_CHUNK = 4
#: Chunks of views computed at once, each dispatched from its own host thread. One traversal keeps
#: the CPU backend's cores only partly busy (its slots depend on each other), and two chunks in
#: flight fill the gaps: 250 candidates score about 1.3x faster on the 2-core machine
#: (docs/benchmarks.md). Results do not depend on it.
CONCURRENT_CHUNKS = 2


# ---------------------------------------------------------------------------------- packing
def pack_parameters(tree: Gaussians) -> Float[Array, "n 8"]:
    """Per-Gaussian parameter values as (N, 8): means, log scale, opacity logit, rgb."""
    return jnp.concatenate(
        [tree.means, tree.log_scales[:, None], tree.logit_opacities[:, None], tree.rgb], axis=-1
    )


def unpack_parameters(values: Float[Array, "n 8"], like: Gaussians) -> Gaussians:
    """A ``like``-shaped :class:`Gaussians` holding packed (N, 8) values; ``active`` passed through.

    The anisotropic fields (``log_scales_xyz``, ``quats``), which the isotropic renderer does not
    read, hold zeros.
    """
    zeros = lambda x: None if x is None else jnp.zeros_like(x)  # noqa: E731
    return Gaussians(
        values[:, :3],
        values[:, 3],
        values[:, 4],
        values[:, 5:8],
        like.active,
        zeros(like.log_scales_xyz),
        zeros(like.quats),
    )


# ---------------------------------------------------------------------------------- per-slot moments
#: Basis pairs ``(i, j)`` over ``(dx, dy, d^2, 1)`` (that is u, v, r, o) whose moments reach the diagonal.
_GEO_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2), (3, 3))


def _moment_layout(depth_weight, with_depth: bool):
    """How many moments a slot reduces, and the entries ``(theta, theta', moment, scale)`` of ``M`` they fill.

    Moments: 0-6 ``sum A2 dA_i dA_j`` for :data:`_GEO_PAIRS`; 7 ``sum w^2``; with depth, 8 + i
    ``depth_weight * sum a_D w dA_i`` for i in (u, v, r). Entries that never reach
    ``diag(J^T M J)`` are left out: no parameter moves both a color and the geometry, nor both
    the opacity and (u, v, r, z). ``M`` is symmetric: off-diagonal entries are listed both ways.
    """
    entries = []
    for k, (i, j) in enumerate(_GEO_PAIRS):
        entries += [(i, j, k, 1.0)] + ([(j, i, k, 1.0)] if i != j else [])
    entries += [(4 + c, 4 + c, 7, 1.0) for c in range(3)]
    if with_depth:
        for i in range(3):
            entries += [(i, 7, 8 + i, 1.0), (7, i, 8 + i, 1.0)]
        entries.append((7, 7, 7, depth_weight))
    return (11 if with_depth else 8), entries


#: Slots per chunk of the forward pass and of the moment pass of a Fisher diagonal (measured; the
#: moment pass's slot function is heavier than the VJP's, and prefers fewer unrolled slots).
FORWARD_CHUNK = 8
REVERSE_CHUNK = 8
#: Slots per chunk of the score density pass (measured: 16 and 32 alike, 8 and 4 slower).
SCORE_CHUNK = 16


def _moment_slot_fn(n_feat: int, depth_weight, contract: bool = False):
    """The reverse-traversal reduction: 8 pixel sums of second moments per slot (11 with depth).

    ``d alpha / d (u, v, r, o) = G (o dx / r^2, o dy / r^2, o d^2 / r^3, 1)`` with ``G`` the unclamped
    Gaussian falloff (0 where alpha is clamped or not composited), so the pixel sums are taken over
    the basis ``(dx, dy, d^2, 1)`` and the per-slot constants applied after the reduction.
    ``d out_k / d alpha`` needs no masking: it only enters multiplied by ``G`` or ``w``, both 0
    where the slot is not composited (nor outside the image, in a partial tile). The carry holds
    the features composited behind the slot. With ``contract``, the features also hold every
    Gaussian's moment weights (:func:`_score_coefficients`) and a slot's row is its weighted sum.
    """

    def slot_fn(ctx: SlotContext, after):
        s = ctx.slot
        vals = s.features  # (F, t): r, g, b[, z][, moment weights]
        inv_om = ctx.inv_one_minus
        a = [vals[k][:, None] * ctx.trans - after[k] * inv_om for k in range(n_feat)]  # d out_k / d alpha
        w = ctx.weight
        g = ctx.dalpha_dtheta[3]
        dx, dy = s.dx, s.dy
        d2 = dx * dx + dy * dy
        a2 = a[0] * a[0] + a[1] * a[1] + a[2] * a[2]
        if n_feat == 4:
            a2 = a2 + depth_weight * (a[3] * a[3])
        e = a2 * g * g
        basis = (dx, dy, d2)
        geo = [jnp.sum(e * basis[i] * basis[j], 1) for i, j in _GEO_PAIRS[:-1]] + [jnp.sum(e, 1)]
        o, r = s.opacity, s.radius
        k_uv = o / (r * r)
        kk = (k_uv, k_uv, k_uv / r, jnp.ones_like(o))
        rows = [m * (kk[i] * kk[j]) for m, (i, j) in zip(geo, _GEO_PAIRS)]
        rows.append(jnp.sum(w * w, 1))
        if n_feat == 4:
            q = depth_weight * (a[3] * (w * g))
            rows += [jnp.sum(q * basis[i], 1) * kk[i] for i in range(3)]
        after = tuple(after[k] + ctx.weight * vals[k][:, None] for k in range(n_feat))
        if contract:
            return sum(m * c for m, c in zip(rows, vals[n_feat:]))[:, None], after
        return jnp.stack(rows, -1), after

    return slot_fn


def _binned_view(gaussians: Gaussians, camera: Camera, pair_cap: int, with_depth: bool):
    """A view's splats, its 8 x 8 tile lists and the composited outputs' features (rgb[, z])."""
    proj = project(gaussians, camera)
    bins = bin_tiles(proj, camera.width, camera.height, pair_cap, tile=FINE_TILE)
    feats = jnp.concatenate([gaussians.rgb] + ([proj.depth[:, None]] if with_depth else []), -1)
    return proj, bins, feats


def _slot_moments(gaussians: Gaussians, camera: Camera, depth_weight, pair_cap: int, with_depth: bool, inv=None):
    """One view's projection and per-Gaussian moment sums (N, moments), or with ``inv`` its score shares (N, 1).

    A forward traversal records every pixel's final transmittance; the reverse traversal reduces
    the slot moments of :func:`_moment_slot_fn`, contracted with :func:`_score_coefficients` when
    ``inv`` (``1 / (H_train + lambda)`` per packed parameter) is given. Traceable, ``camera`` unbatched.
    """
    dtype = gaussians.dtype
    proj, bins, feats = _binned_view(gaussians, camera, pair_cap, with_depth)
    n_feat = feats.shape[1]
    _, trav, _ = forward_traversal(proj, feats, bins, chunk=FORWARD_CHUNK)
    dw = jnp.asarray(depth_weight, dtype)
    after0 = tuple(jnp.zeros_like(trav.transmittance) for _ in range(n_feat))
    if inv is None:
        n_out, table, slot_fn = _moment_layout(dw, with_depth)[0], feats, _moment_slot_fn(n_feat, dw)
    else:
        coef = _score_coefficients(gaussians, camera, proj, inv.astype(dtype), dw, with_depth)
        n_out, table, slot_fn = 1, jnp.concatenate([feats, coef], -1), _moment_slot_fn(n_feat, dw, contract=True)
    rows = reverse_traversal(proj, table, bins, trav, slot_fn, after0, n_out, chunk=REVERSE_CHUNK)
    return proj, jnp.where(proj.valid[:, None], rows, 0.0)


def _view_hessian(gaussians: Gaussians, camera: Camera, depth_weight, pair_cap: int, with_depth: bool):
    """Packed (N, 8) Fisher diagonal of one view (traceable; ``camera`` unbatched)."""
    proj, rows = _slot_moments(gaussians, camera, depth_weight, pair_cap, with_depth)
    # H_j = sum over the layout's entries (theta, theta', k) of scale * M_k J_(theta j) J_(theta' j)
    jac = _image_jacobian(camera, proj)
    entries = _moment_layout(jnp.asarray(depth_weight, gaussians.dtype), with_depth)[1]
    cols = []
    for j in range(N_PARAMS):
        terms = [c * rows[:, k] * jac[i][j] * jac[t][j] for i, t, k, c in entries if j in jac[i] and j in jac[t]]
        cols.append(sum(terms))
    return jnp.stack(cols, -1)


def _image_jacobian(camera: Camera, proj) -> list[dict[int, Float[Array, " n"]]]:
    """The nonzero entries of ``d theta / d w`` per Gaussian, analytically: ``jac[theta][j]`` (n,).

    theta = (u, v, r, o, c_r, c_g, c_b, z), w the 8 packed parameters. With ``p_c = R mean + t``:
    ``du/dp_c = fx / z (1, 0, -x / z)``, ``dv/dp_c = fy / z (0, 1, -y / z)``, ``dr/dp_c = -r / z
    (0, 0, 1)``, ``dz/dp_c = (0, 0, 1)`` (times ``R`` for the mean), ``dr / d log_scale = r``,
    ``do / d logit = o (1 - o)`` and the colors their own parameters. Culled Gaussians get 0.
    """
    dtype = proj.depth.dtype
    rot = camera.rotation.astype(dtype)
    valid = proj.valid.astype(dtype)
    z = jnp.where(proj.valid, proj.depth, 1.0)
    fx, fy = camera.fx.astype(dtype), camera.fy.astype(dtype)
    x_z = jnp.where(proj.valid, (proj.uv[:, 0] - camera.cx.astype(dtype)) / fx, 0.0)  # x / z
    y_z = jnp.where(proj.valid, (proj.uv[:, 1] - camera.cy.astype(dtype)) / fy, 0.0)
    r = jnp.where(proj.valid, proj.radius, 0.0)
    ku, kv, kr = valid * fx / z, valid * fy / z, -r / z
    du = {m: ku * (rot[0, m] - x_z * rot[2, m]) for m in range(3)}
    dv = {m: kv * (rot[1, m] - y_z * rot[2, m]) for m in range(3)}
    dr = {m: kr * rot[2, m] for m in range(3)} | {3: r}
    o = proj.opacity
    dz = {m: valid * rot[2, m] for m in range(3)}
    colors = [{5 + c: valid} for c in range(3)]
    return [du, dv, dr, {4: valid * o * (1.0 - o)}] + colors + [dz]


# ---------------------------------------------------------------------------------- contracted scores
def _score_coefficients(gaussians: Gaussians, camera: Camera, proj, inv, depth_weight, with_depth: bool):
    """Per-Gaussian weights of the slot moments in the score ``sum_j H(x)_j inv_j`` (n, moments).

    ``sum_j inv_j H_j = sum_(theta, theta') M_(theta theta') Q_(theta theta')`` with
    ``Q = J diag(inv) J^T``, so each moment of :func:`_moment_layout` weighs the sum of the
    ``Q`` entries it stands for (times their depth scale).
    """
    jac = _image_jacobian(camera, proj)
    n_moments, entries = _moment_layout(depth_weight, with_depth)
    cols = [jnp.zeros(proj.depth.shape, gaussians.dtype) for _ in range(n_moments)]
    for i, t, k, c in entries:  # Q_(i t) = sum_j J_(i j) J_(t j) inv_j over the parameters both move
        cols[k] = cols[k] + c * sum(jac[i][j] * jac[t][j] * inv[:, j] for j in jac[i] if j in jac[t])
    return jnp.stack(cols, -1)


def _view_scores(gaussians: Gaussians, camera: Camera, inv, depth_weight, pair_cap: int, with_depth: bool):
    """Each Gaussian's share ``sum_{j of i} H(x)_j inv_j`` of one view's score (N,), traceable.

    Every slot's moments are contracted with its Gaussian's gathered weights before they are
    summed back, so one number per slot reaches the Gaussian and no ``J^T M J`` is formed.
    """
    return _slot_moments(gaussians, camera, depth_weight, pair_cap, with_depth, inv)[1][:, 0]


def _score_weights(gaussians: Gaussians, camera: Camera, proj, inv, depth_weight, with_depth: bool):
    """Per-Gaussian coefficients of a slot's score density over the pixel basis ``(dx, dy, d^2, 1)``.

    Columns: the 7 :data:`_GEO_PAIRS` coefficients of ``P(dx, dy)`` (the moment weights times the
    constants of ``d alpha / d (u, v, r, o)``), the ``w^2`` weight and, with depth, the 3 (u, v, r)
    coefficients of the depth cross term (times ``depth_weight``).
    """
    coef = _score_coefficients(gaussians, camera, proj, inv, depth_weight, with_depth)
    r = jnp.where(proj.valid, proj.radius, 1.0)
    k_uv = proj.opacity / (r * r)
    kk = (k_uv, k_uv, k_uv / r, jnp.ones_like(r))
    cols = [coef[:, k] * kk[i] * kk[j] for k, (i, j) in enumerate(_GEO_PAIRS)] + [coef[:, 7]]
    if with_depth:
        cols += [depth_weight * coef[:, 8 + i] * kk[i] for i in range(3)]
    return jnp.stack(cols, -1)


def _score_slot_fn(n_feat: int, depth_weight):
    """The second forward pass of a score: every slot's score density, folded per pixel.

    With the pixel's final values ``C_k`` known (from a first pass), a slot's derivative of output
    k is ``d out_k / d alpha = e_k / (1 - alpha)`` with ``e_k = f_ik T_i - R_k`` and
    ``R_k = C_k - sum_{j<i} w_j f_jk`` what is still to be composited at the slot (its own and the
    features behind it), so its score density is
    ``(G / (1 - alpha))^2 P(dx, dy) sum_k e_k^2 + c_7 w^2`` (plus, with depth, the cross term
    ``w G / (1 - alpha) L(dx, dy) e_D``), with ``P`` and ``L`` the contracted moment weights of
    :func:`_score_weights`. Carry: ``(density sum, R_k...)``, ``R_k`` starting at ``C_k``; the
    slot's features are the first ``n_feat`` of its ``extra`` columns (nothing is composited).
    """
    channel = (1.0, 1.0, 1.0, depth_weight)

    def slot_fn(ctx: ForwardContext, carry):
        total, rest = carry
        s, trans, w = ctx.slot, ctx.trans, ctx.weight
        vals = [v[:, None] for v in s.features]
        coef = vals[n_feat:]
        unclamped = ctx.composited & (s.opacity[:, None] * s.gauss < ALPHA_MAX)
        q = jnp.where(unclamped, s.gauss / (1.0 - s.alpha), 0.0)  # d alpha / d o over (1 - alpha)
        dx, dy = s.dx, s.dy
        d2 = dx * dx + dy * dy
        poly = coef[6] + dx * (coef[0] * dx + coef[1] * dy + coef[2] * d2) + dy * (coef[3] * dy + coef[4] * d2) + coef[5] * (d2 * d2)
        e = [vals[k] * trans - rest[k] for k in range(n_feat)]
        e2 = sum(channel[k] * (e[k] * e[k]) for k in range(n_feat))
        density = (q * q) * poly * e2 + coef[7] * (w * w)
        if n_feat == 4:
            density = density + (w * q) * (coef[8] * dx + coef[9] * dy + coef[10] * d2) * e[3]
        return total + density, tuple(rest[k] - w * vals[k] for k in range(n_feat))

    return slot_fn


def _view_score(gaussians: Gaussians, camera: Camera, inv, depth_weight, pair_cap: int, with_depth: bool):
    """One view's score ``sum_j H(x)_j inv_j`` in two forward traversals (traceable, unbatched).

    The first composites the pixels' final color (and depth); the second folds every slot's score
    density (:func:`_score_slot_fn`) into one per-pixel sum. Nothing is summed back to Gaussians
    per slot and no reverse pass runs.
    """
    dtype = gaussians.dtype
    proj, bins, feats = _binned_view(gaussians, camera, pair_cap, with_depth)
    final, _, _ = forward_traversal(proj, feats, bins, record=False)
    dw = jnp.asarray(depth_weight, dtype)
    extra = _score_weights(gaussians, camera, proj, inv.astype(dtype), dw, with_depth)
    carry = (jnp.zeros_like(final[0]), tuple(final))
    none = jnp.zeros((feats.shape[0], 0), dtype)  # the slot function composites the rest itself
    _, _, (total, _) = forward_traversal(
        proj, none, bins, extra=jnp.concatenate([feats, extra], 1), slot_fn=_score_slot_fn(feats.shape[1], dw),
        carry_init=carry, record=False, chunk=SCORE_CHUNK,
    )
    return jnp.sum(tiles_to_image(total, bins, camera.width, camera.height))  # drops partial tiles' padding


@functools.partial(jax.jit, static_argnames=("pair_cap", "with_depth"))
def _chunk_scores(gaussians, cameras, inv, depth_weight, pair_cap, with_depth):
    """Scores (c,) of a fixed-size chunk of stacked views, one after the other (``lax.map``)."""
    return jax.lax.map(lambda c: _view_score(gaussians, c, inv, depth_weight, pair_cap, with_depth), cameras)


@functools.partial(jax.jit, static_argnames=("pair_cap", "with_depth"))
def _view_scores_jit(gaussians, camera, inv, depth_weight, pair_cap, with_depth):
    return _view_scores(gaussians, camera, inv, depth_weight, pair_cap, with_depth)


@functools.partial(jax.jit, static_argnames=("pair_cap", "with_depth"))
def _view_hessian_jit(gaussians, camera, depth_weight, pair_cap, with_depth):
    return _view_hessian(gaussians, camera, depth_weight, pair_cap, with_depth)


@functools.partial(jax.jit, static_argnames=("pair_cap", "with_depth"))
def _chunk_hessian(gaussians, cameras, depth_weight, pair_cap, with_depth):
    """Packed diagonals (c, N, 8) of a fixed-size chunk of stacked views, one after the other.

    ``lax.map``, not ``vmap``: a vmapped traversal runs every view to the longest list and batches the
    per-slot scatter, measured 5x slower per view on CPU.
    """
    return jax.lax.map(lambda c: _view_hessian(gaussians, c, depth_weight, pair_cap, with_depth), cameras)


# ---------------------------------------------------------------------------------- helpers
def _check_gaussians(fn: str, gaussians):
    if not isinstance(gaussians, Gaussians):
        raise TypeError(f"{fn}: expected Gaussians, got {type(gaussians).__name__}")


def _check_depth_weight(fn: str, depth_weight) -> float:
    if isinstance(depth_weight, jax.core.Tracer):
        raise ValueError(f"{fn}: depth_weight must be a concrete number (it selects the compiled variant)")
    dw = float(depth_weight)
    if not (math.isfinite(dw) and dw >= 0):
        raise ValueError(f"{fn}: depth_weight must be non-negative and finite, got {depth_weight!r}")
    return dw


def _check_lam(fn: str, lam) -> None:
    if not isinstance(lam, jax.core.Tracer) and not (float(lam) > 0 and math.isfinite(float(lam))):
        raise ValueError(f"{fn}: lam must be positive and finite, got {lam!r}")


def canonical_camera(camera: Camera, dtype) -> Camera:
    """The camera with every leaf a strongly typed ``dtype`` array (one compilation for all cameras)."""
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=dtype), camera)


def as_stacked(fn: str, cameras: Camera | Sequence[Camera], dtype=None) -> Camera:
    """A stacked Camera (leading axis C) from a list, a stacked Camera or a single Camera."""
    if isinstance(cameras, Camera):
        if len(cameras.batch_shape) > 1:
            raise ValueError(f"{fn}: cameras must be stacked along one axis, got batch shape {cameras.batch_shape}")
        cams = cameras if cameras.batch_shape else jax.tree.map(lambda x: x[None], cameras)
    else:
        cameras = list(cameras)
        if not cameras or not all(isinstance(c, Camera) for c in cameras):
            raise ValueError(f"{fn}: cameras must be a non-empty list of Camera or a stacked Camera")
        cams = stack_cameras(cameras)
    return cams if dtype is None else canonical_camera(cams, dtype)


def _resolve_pair_capacity(fn: str, gaussians, cameras, pair_capacity) -> int:
    if pair_capacity is not None:
        if not isinstance(pair_capacity, (int, np.integer)) or pair_capacity < 1:
            raise ValueError(f"{fn}: pair_capacity must be a positive integer, got {pair_capacity!r}")
        return int(pair_capacity)
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((gaussians, cameras))):
        raise ValueError(f"{fn}: inside jit, pass pair_capacity=render.pair_capacity(gaussians, cameras) (computed eagerly)")
    return _pair_capacity(gaussians, cameras)


def map_chunks(fn: Callable, cameras: Camera, chunk: int, *args, workers: int | None = None) -> list:
    """``fn(cameras_chunk, weights, *args)`` for fixed-size chunks of a stacked Camera, in order.

    The last chunk is padded by repeating the last view; ``weights`` (chunk,) is 1 for real views and
    0 for padding. Every call has the same shapes, so ``fn`` compiles once per chunk size. Chunks
    run ``workers`` at a time (:data:`CONCURRENT_CHUNKS` by default) from host threads, each waiting
    for its own result. Results do not depend on ``workers``; traced arguments run one chunk after
    the other.
    """
    if not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    workers = CONCURRENT_CHUNKS if workers is None else workers
    if not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    n = cameras.batch_shape[0]
    chunk = int(chunk)
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n
    if pad:
        cameras = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]), cameras)
    weights = jnp.concatenate([jnp.ones(n), jnp.zeros(pad)])

    def call(k):
        sl = slice(k * chunk, (k + 1) * chunk)
        return fn(jax.tree.map(lambda x: x[sl], cameras), weights[sl], *args)

    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((cameras, args)))
    if traced or workers == 1 or n_chunks == 1:  # (tracing is per thread)
        return [call(k) for k in range(n_chunks)]
    # JAX compiles a function once even when threads call it together for the first time
    with concurrent.futures.ThreadPoolExecutor(max_workers=int(workers)) as pool:
        return list(pool.map(lambda k: jax.block_until_ready(call(k)), range(n_chunks)))


def _one_view_args(fn: str, gaussians, camera, depth_weight, pair_capacity):
    """Checked arguments of a one-view function: the canonical camera, depth weight, pair capacity."""
    _check_gaussians(fn, gaussians)
    if not isinstance(camera, Camera) or camera.batch_shape:
        raise ValueError(f"{fn}: expected one unbatched Camera (use accumulate / eig_scores for batches)")
    dw = _check_depth_weight(fn, depth_weight)
    camera = canonical_camera(camera, gaussians.dtype)
    return camera, dw, _resolve_pair_capacity(fn, gaussians, camera, pair_capacity)


def kept_gaussians(gaussians: Gaussians, mask, *, fn: str = "eig") -> Float[Array, " n"]:
    """Float 0/1 weight of the Gaussians a score sums over: active and, if given, in ``mask`` (N,)."""
    keep = gaussians.mask
    if mask is not None:
        mask = jnp.asarray(mask)
        if mask.shape != (gaussians.capacity,):
            raise ValueError(f"{fn}: mask must have shape ({gaussians.capacity},), got {mask.shape}")
        keep = keep * mask.astype(gaussians.dtype)
    return keep


def _inverse_weights(gaussians: Gaussians, h_train: Gaussians, lam, mask) -> Float[Array, "n 8"]:
    """``1 / (H_train_j + lambda)`` per packed parameter, zero for inactive or unmasked Gaussians."""
    if not isinstance(h_train, Gaussians) or h_train.means.shape != gaussians.means.shape:
        raise ValueError(f"eig: h_train must be a Gaussians-shaped pytree of capacity {gaussians.capacity}")
    keep = kept_gaussians(gaussians, mask)
    inv = 1.0 / (pack_parameters(h_train).astype(gaussians.dtype) + lam)
    return inv * keep[:, None]


# ---------------------------------------------------------------------------------- public API
def view_fisher_diagonal(
    gaussians: Gaussians,
    camera: Camera,
    *,
    depth_weight: float = 0.0,
    pair_capacity: int | None = None,
) -> Gaussians:
    """Per-view Fisher diagonal ``H(x)_j = sum_pixels sum_c (d f_c / d w_j)^2 (+ depth term)`` (SPEC 8).

    Returns a ``gaussians``-shaped pytree (``active`` passed through; inactive slots 0). One
    unbatched camera; use :func:`accumulate` or :func:`eig_scores` for many. An even-width view is
    computed as two vertical strips at once (:func:`_strips`), 1.3x faster on the 2-core CPU.
    """
    camera, dw, cap = _one_view_args("view_fisher_diagonal", gaussians, camera, depth_weight, pair_capacity)
    strips = _strips(camera, CONCURRENT_CHUNKS)
    if strips is None:
        return unpack_parameters(_view_hessian_jit(gaussians, camera, dw, cap, dw > 0), gaussians)
    parts = map_chunks(lambda c, _: _chunk_hessian(gaussians, c, dw, cap, dw > 0)[0], strips, 1)
    return unpack_parameters(functools.reduce(jnp.add, parts), gaussians)


def _strips(camera: Camera, k: int) -> Camera | None:
    """The view cut into ``k`` vertical strips of equal width (stacked), or None if it does not divide.

    The diagonal is a sum over pixels and a complete render does not depend on the tiling, so the
    strips' diagonals sum to the view's; they run concurrently (:func:`map_chunks`).
    """
    if k < 2 or camera.width % k or camera.width // k < TILE:
        return None
    w = camera.width // k
    strip = lambda i: Camera(camera.fx, camera.fy, camera.cx - i * w, camera.cy, w, camera.height, camera.w2c, camera.near, camera.far)  # noqa: E731
    return canonical_camera(stack_cameras([strip(i) for i in range(k)]), camera.fx.dtype)


def accumulate(
    gaussians: Gaussians,
    cameras: Camera | Sequence[Camera],
    *,
    depth_weight: float = 0.0,
    chunk: int = DEFAULT_CHUNK,
    pair_capacity: int | None = None,
) -> Gaussians:
    """``H_train = sum over the captured views of H(x)``, a ``gaussians``-shaped pytree."""
    fn = "accumulate"
    _check_gaussians(fn, gaussians)
    cams = as_stacked(fn, cameras, gaussians.dtype)
    dw = _check_depth_weight(fn, depth_weight)
    cap = _resolve_pair_capacity(fn, gaussians, cams, pair_capacity)
    parts = map_chunks(
        lambda c, wt: jnp.einsum("c,cnj->nj", wt.astype(gaussians.dtype), _chunk_hessian(gaussians, c, dw, cap, dw > 0)),
        cams,
        chunk,
    )
    return unpack_parameters(functools.reduce(jnp.add, parts), gaussians)


def eig_scores(
    gaussians: Gaussians,
    cameras: Camera | Sequence[Camera],
    h_train: Gaussians,
    *,
    lam: float = 0.1,
    mask: Bool[Array, " n"] | None = None,
    depth_weight: float = 0.0,
    scale: float = 1.0,
    chunk: int = DEFAULT_CHUNK,
    pair_capacity: int | None = None,
) -> Float[Array, " c"]:
    """Expected information gain ``EIG(x) = sum_j H(x)_j / (H_train_j + lambda)`` per candidate.

    ``mask`` (bool (N,)) restricts the sum to the parameters of those Gaussians (RaEM's M(p)).
    ``scale < 1`` scores at that fraction of the capture resolution. lambda is relative to
    ``J^T J`` (module docstring).
    """
    fn = "eig_scores"
    _check_gaussians(fn, gaussians)
    _check_lam(fn, lam)
    cams = as_stacked(fn, cameras)
    if scale != 1.0:
        cams = cams.scaled(scale)
    cams = canonical_camera(cams, gaussians.dtype)
    dw = _check_depth_weight(fn, depth_weight)
    cap = _resolve_pair_capacity(fn, gaussians, cams, pair_capacity)
    inv = _inverse_weights(gaussians, h_train, lam, mask)
    parts = map_chunks(lambda c, _: _chunk_scores(gaussians, c, inv, dw, cap, dw > 0), cams, chunk)
    return jnp.concatenate(parts)[: cams.batch_shape[0]]


def eig_per_gaussian(
    gaussians: Gaussians,
    camera: Camera,
    h_train: Gaussians,
    *,
    lam: float = 0.1,
    depth_weight: float = 0.0,
    pair_capacity: int | None = None,
) -> Float[Array, " n"]:
    """Each Gaussian's share ``sum_{j of i} H(x)_j / (H_train_j + lambda)`` of one view's EIG."""
    _check_lam("eig_per_gaussian", lam)
    camera, dw, cap = _one_view_args("eig_per_gaussian", gaussians, camera, depth_weight, pair_capacity)
    inv = _inverse_weights(gaussians, h_train, lam, None)
    return _view_scores_jit(gaussians, camera, inv, dw, cap, dw > 0)


def uncertainty_image(
    gaussians: Gaussians,
    camera: Camera,
    h_train: Gaussians,
    *,
    lam: float = 0.1,
    pair_capacity: int | None = None,
) -> Float[Array, "h w"]:
    """Per-pixel uncertainty: ``u_i = mean_j 1 / (H_train_j + lambda)`` over i's 8 parameters, composited.

    The image is ``sum_i w_i u_i`` (not normalized by the silhouette), as a color is rendered.
    """
    fn = "uncertainty_image"
    _check_gaussians(fn, gaussians)
    _check_lam(fn, lam)
    inv = _inverse_weights(gaussians, h_train, lam, None)
    u = jnp.mean(inv, -1)
    _, image = render_features(gaussians, camera, u[:, None], pair_capacity=pair_capacity)
    return image[..., 0]
