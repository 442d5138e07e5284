"""EIG scores without diagonals: the contracted score of a view in two forward traversals.

``sum_j inv_j H_j = sum M_(theta theta') Q_(theta theta')`` with ``Q = J diag(inv) J^T``
(``inv = 1 / (H_train + lambda)``, :func:`raem_jax.fisher._moments.moment_weights`), so every slot's
contribution is a density over its pixels. A first forward pass composites every pixel's final
color ``C``; a second folds the densities into one per-pixel sum, each slot's ``d out / d alpha``
formed as ``(f_i T_i - R) / (1 - alpha)`` with ``R = C - sum_{j<i} w_j f_j``
(:func:`_score_density_fn`): two forward passes and no reverse one. Nothing is summed back to
Gaussians per slot.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..camera import Camera
from ..gaussians import Gaussians
from ..rendering import ALPHA_MAX, ForwardContext, forward_traversal, tiles_to_image
from ._moments import DD, GEO_PAIRS, OO, WW, XD, XX, XY, YD, YY, ZR, ZU, ZV, binned_view, moment_weights

__all__ = ["SCORE_CHUNK", "density_coefficients", "view_score_total"]

#: Slots per chunk of the score density pass (the choice is in docs/benchmarks.md).
SCORE_CHUNK = 16


def density_coefficients(gaussians: Gaussians, camera: Camera, proj, inv, depth_weight, with_depth: bool):
    """Per-Gaussian coefficients of a slot's score density over the pixel basis ``(dx, dy, d^2, 1)``.

    Columns, indexed as the moments (:data:`~raem_jax.fisher._moments.XX` ...): the 7 :data:`GEO_PAIRS` coefficients of ``P(dx, dy)`` (the moment weights times the
    constants of ``d alpha / d (u, v, r, o)``), the ``w^2`` weight and, with depth, the 3 (u, v, r)
    coefficients of the depth cross term (times ``depth_weight``).
    """
    coef = moment_weights(gaussians, camera, proj, inv, depth_weight, with_depth)
    r = jnp.where(proj.valid, proj.radius, 1.0)
    k_uv = proj.opacity / (r * r)
    kk = (k_uv, k_uv, k_uv / r, jnp.ones_like(r))
    cols = [coef[:, k] * kk[i] * kk[j] for k, (i, j) in enumerate(GEO_PAIRS)] + [coef[:, WW]]
    if with_depth:
        cols += [depth_weight * coef[:, k] * kk[i] for i, k in enumerate((ZU, ZV, ZR))]
    return jnp.stack(cols, -1)


def _score_density_fn(n_feat: int, depth_weight):
    """The second forward pass of a score: every slot's score density, folded per pixel.

    With the pixel's final values ``C_k`` known (from a first pass), a slot's derivative of output
    k is ``d out_k / d alpha = e_k / (1 - alpha)`` with ``e_k = f_ik T_i - R_k`` and
    ``R_k = C_k - sum_{j<i} w_j f_jk`` what is still to be composited at the slot (its own and the
    features behind it), so its score density is
    ``(G / (1 - alpha))^2 P(dx, dy) sum_k e_k^2 + c_7 w^2`` (plus, with depth, the cross term
    ``w G / (1 - alpha) L(dx, dy) e_D``), with ``P`` and ``L`` the contracted moment weights of
    :func:`density_coefficients`. Carry: ``(density sum, R_k...)``, ``R_k`` starting at ``C_k``; the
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
        poly = coef[OO] + dx * (coef[XX] * dx + coef[XY] * dy + coef[XD] * d2) + dy * (coef[YY] * dy + coef[YD] * d2) + coef[DD] * (d2 * d2)
        e = [vals[k] * trans - rest[k] for k in range(n_feat)]
        e2 = sum(channel[k] * (e[k] * e[k]) for k in range(n_feat))
        density = (q * q) * poly * e2 + coef[WW] * (w * w)
        if n_feat == 4:
            density = density + (w * q) * (coef[ZU] * dx + coef[ZV] * dy + coef[ZR] * d2) * e[3]
        return total + density, tuple(rest[k] - w * vals[k] for k in range(n_feat))

    return slot_fn


def view_score_total(gaussians: Gaussians, camera: Camera, inv, depth_weight, pair_cap: int, with_depth: bool):
    """One view's score ``sum_j H(x)_j inv_j`` in two forward traversals (traceable, unbatched).

    The first composites the pixels' final color (and depth); the second folds every slot's score
    density (:func:`_score_density_fn`) into one per-pixel sum. Nothing is summed back to Gaussians
    per slot and no reverse pass runs.
    """
    dtype = gaussians.dtype
    proj, bins, feats = binned_view(gaussians, camera, pair_cap, with_depth)
    final, _, _ = forward_traversal(proj, feats, bins, record=False)
    dw = jnp.asarray(depth_weight, dtype)
    extra = density_coefficients(gaussians, camera, proj, inv.astype(dtype), dw, with_depth)
    carry = (jnp.zeros_like(final[0]), tuple(final))
    none = jnp.zeros((feats.shape[0], 0), dtype)  # the slot function composites the rest itself
    _, _, (total, _) = forward_traversal(
        proj, none, bins, extra=jnp.concatenate([feats, extra], 1), slot_fn=_score_density_fn(feats.shape[1], dw),
        carry_init=carry, record=False, chunk=SCORE_CHUNK,
    )
    return jnp.sum(tiles_to_image(total, bins, camera.width, camera.height))  # drops partial tiles' padding

