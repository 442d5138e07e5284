"""Per-slot second moments of a view's derivatives, and the Fisher diagonal they give (docs/method.md#fisher-information-and-eig).

Inside a pixel, every output derivative with respect to Gaussian i goes through the slot's eight
image-space values ``theta = (u, v, r, o, c_r, c_g, c_b, z)``. The reverse traversal of the
renderer (:func:`raem_jax.rendering.reverse_traversal`) visits every (tile, slot) pair once and
reduces the pixel sums of the 8 x 8 second moment
``M_i = sum_p (sum_c g_c g_c^T + depth_weight g_D g_D^T)`` to the few numbers per slot that the
diagonal needs (:func:`moment_layout`: 8, or 11 with depth), scattered into the slot's Gaussian.
Then ``H_i = diag(J_i^T M_i J_i)`` with ``J_i = d theta / d (mean, log_scale, logit, rgb)``
(sparse, analytic: :func:`image_jacobian`).

The moments, by the basis pair over ``(dx, dy, d^2, 1)`` (that is u, v, r, o) they weigh, are
indexed by name (:data:`XX` ... :data:`ZR`); the score density of :mod:`.scores` uses the same
indices for its coefficients.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..camera import Camera
from ..gaussians import Gaussians
from ..rendering import SlotContext, bin_tiles, forward_traversal, project, reverse_traversal
from ..rendering._binning import FINE_TILE

__all__ = [
    "N_PARAMS",
    "image_jacobian",
    "moment_layout",
    "moment_weights",
    "pack_parameters",
    "unpack_parameters",
    "binned_view",
    "cull_tiles",
    "slot_moment_sums",
    "view_diagonal",
    "view_score_shares",
]

#: Parameters per Gaussian, in packed order: mean x, y, z, log scale, opacity logit, r, g, b.
N_PARAMS = 8

#: Moment indices. 0-6: ``sum A2 dA_i dA_j`` for the basis pairs of :data:`GEO_PAIRS` (``X`` = dx,
#: ``Y`` = dy, ``D`` = d^2, ``O`` = the constant 1, i.e. the opacity); 7: ``sum w^2`` (colors);
#: 8-10, with depth only: the (u, v, r)-depth cross terms ``depth_weight * sum a_D w dA_i``.
XX, XY, XD, YY, YD, DD, OO, WW, ZU, ZV, ZR = range(11)
#: Basis pairs ``(i, j)`` over ``(dx, dy, d^2, 1)`` whose moments reach the diagonal, in moment order.
GEO_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2), (3, 3))
#: Slots per chunk of the forward pass and of the moment pass of a Fisher diagonal (the moment
#: pass's slot function is heavier than the VJP's: fewer unrolled slots; the choice is in
#: docs/benchmarks.md, "Where the code's choices are measured").
FORWARD_CHUNK = 8
REVERSE_CHUNK = 4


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


def moment_layout(depth_weight, with_depth: bool):
    """How many moments a slot reduces, and the entries ``(theta, theta', moment, scale)`` of ``M`` they fill.

    Moments: :data:`XX` ... :data:`OO` ``sum A2 dA_i dA_j`` for :data:`GEO_PAIRS`; :data:`WW`
    ``sum w^2``; with depth, :data:`ZU`, :data:`ZV`, :data:`ZR` ``depth_weight * sum a_D w dA_i``. Entries that never reach
    ``diag(J^T M J)`` are left out: no parameter moves both a color and the geometry, nor both
    the opacity and (u, v, r, z). ``M`` is symmetric: off-diagonal entries are listed both ways.
    """
    entries = []
    for k, (i, j) in enumerate(GEO_PAIRS):
        entries += [(i, j, k, 1.0)] + ([(j, i, k, 1.0)] if i != j else [])
    entries += [(4 + c, 4 + c, 7, 1.0) for c in range(3)]
    if with_depth:
        for i in range(3):
            entries += [(i, 7, 8 + i, 1.0), (7, i, 8 + i, 1.0)]
        entries.append((7, 7, 7, depth_weight))
    return (11 if with_depth else 8), entries


def _moment_slot_fn(n_feat: int, depth_weight, contract: bool = False):
    """The reverse-traversal reduction: 8 pixel sums of second moments per slot (11 with depth).

    ``d alpha / d (u, v, r, o) = G (o dx / r^2, o dy / r^2, o d^2 / r^3, 1)`` with ``G`` the unclamped
    Gaussian falloff (0 where alpha is clamped or not composited), so the pixel sums are taken over
    the basis ``(dx, dy, d^2, 1)`` and the per-slot constants applied after the reduction.
    ``d out_k / d alpha`` needs no masking: it only enters multiplied by ``G`` or ``w``, both 0
    where the slot is not composited (nor outside the image, in a partial tile). The carry holds
    the features composited behind the slot. With ``contract``, the features also hold every
    Gaussian's moment weights (:func:`moment_weights`) and a slot's row is its weighted sum.
    """

    def slot_fn(ctx: SlotContext, after):
        s = ctx.slot
        vals = s.features  # (F, t): r, g, b[, z][, moment weights]
        inv_om = ctx.inv_one_minus
        a = [vals[k][:, None] * ctx.trans - after[k] * inv_om for k in range(n_feat)]  # d out_k / d alpha
        w = ctx.weight
        g = ctx.dalpha_do
        dx, dy = s.dx, s.dy
        d2 = dx * dx + dy * dy
        a2 = a[0] * a[0] + a[1] * a[1] + a[2] * a[2]
        if n_feat == 4:
            a2 = a2 + depth_weight * (a[3] * a[3])
        e = a2 * g * g
        basis = (dx, dy, d2)
        geo = [jnp.sum(e * basis[i] * basis[j], 1) for i, j in GEO_PAIRS[:-1]] + [jnp.sum(e, 1)]
        o, r = s.opacity, s.radius
        k_uv = o / (r * r)
        kk = (k_uv, k_uv, k_uv / r, jnp.ones_like(o))
        rows = [m * (kk[i] * kk[j]) for m, (i, j) in zip(geo, GEO_PAIRS)]
        rows.append(jnp.sum(w * w, 1))
        if n_feat == 4:
            q = depth_weight * (a[3] * (w * g))
            rows += [jnp.sum(q * basis[i], 1) * kk[i] for i in range(3)]
        after = tuple(after[k] + ctx.weight * vals[k][:, None] for k in range(n_feat))
        if contract:
            return sum(m * c for m, c in zip(rows, vals[n_feat:]))[:, None], after
        return jnp.stack(rows, -1), after

    return slot_fn


def cull_tiles(bins, keep: Float[Array, " n"]):
    """The tile lists with every tile that lists no ``keep`` Gaussian emptied (its count set to 0).

    A Gaussian's diagonal is a sum over the pixels of its own tiles, and each of those tiles keeps
    its whole list, so the kept Gaussians' diagonals are exact; the traversals skip the emptied
    tiles (blocks of empty lists end at once). The other Gaussians' entries are then partial.
    """
    hit = (keep[bins.gaussian] > 0).astype(jnp.int32)
    before = jnp.concatenate([jnp.zeros(1, jnp.int32), jnp.cumsum(hit)])
    n_pairs = hit.shape[0]
    lo = jnp.clip(bins.start, 0, n_pairs)
    hi = jnp.clip(bins.start + bins.count, 0, n_pairs)
    listed = before[hi] - before[lo] > 0
    return eqx.tree_at(lambda b: b.count, bins, jnp.where(listed, bins.count, 0))


def binned_view(gaussians: Gaussians, camera: Camera, pair_cap: int, with_depth: bool, keep=None):
    """A view's splats, its 8 x 8 tile lists and the composited outputs' features (rgb[, z]).

    With ``keep`` (N,), only the tiles that list a kept Gaussian keep their lists (:func:`cull_tiles`).
    """
    proj = project(gaussians, camera)
    bins = bin_tiles(proj, camera.width, camera.height, pair_cap, tile=FINE_TILE)
    if keep is not None:
        bins = cull_tiles(bins, keep)
    feats = jnp.concatenate([gaussians.rgb] + ([proj.depth[:, None]] if with_depth else []), -1)
    return proj, bins, feats


def _reverse_moments(gaussians: Gaussians, camera: Camera, depth_weight, pair_cap: int, with_depth: bool, inv, keep=None):
    """The moment pass of one view: ``(proj, rows)``, rows the per-Gaussian sums of the slot rows.

    A forward traversal records every pixel's final transmittance; the reverse traversal reduces
    the slot moments of :func:`_moment_slot_fn`: all of them (N, moments) when ``inv`` is None, or
    (N, 1) contracted with :func:`moment_weights` of ``inv`` (``1 / (H_train + lambda)`` per packed
    parameter). ``keep`` (N,): only the tiles of those Gaussians are traversed (:func:`cull_tiles`;
    the other Gaussians' rows are then partial). Traceable, ``camera`` unbatched.
    """
    dtype = gaussians.dtype
    proj, bins, feats = binned_view(gaussians, camera, pair_cap, with_depth, keep)
    n_feat = feats.shape[1]
    _, trav, _ = forward_traversal(proj, feats, bins, chunk=FORWARD_CHUNK)
    dw = jnp.asarray(depth_weight, dtype)
    after0 = tuple(jnp.zeros_like(trav.transmittance) for _ in range(n_feat))
    if inv is None:
        n_out, table, slot_fn = moment_layout(dw, with_depth)[0], feats, _moment_slot_fn(n_feat, dw)
    else:
        coef = moment_weights(gaussians, camera, proj, inv.astype(dtype), dw, with_depth)
        n_out, table, slot_fn = 1, jnp.concatenate([feats, coef], -1), _moment_slot_fn(n_feat, dw, contract=True)
    rows = reverse_traversal(proj, table, bins, trav, slot_fn, after0, n_out, chunk=REVERSE_CHUNK)
    return proj, jnp.where(proj.valid[:, None], rows, 0.0)


def slot_moment_sums(gaussians: Gaussians, camera: Camera, depth_weight, pair_cap: int, with_depth: bool, keep=None):
    """One view's projection and per-Gaussian moment sums (N, moments) (traceable, unbatched)."""
    return _reverse_moments(gaussians, camera, depth_weight, pair_cap, with_depth, None, keep)


def view_diagonal(gaussians: Gaussians, camera: Camera, depth_weight, pair_cap: int, with_depth: bool, keep=None):
    """Packed (N, 8) Fisher diagonal of one view (traceable; ``camera`` unbatched).

    With ``keep`` (N,) the diagonal is exact for the kept Gaussians only (:func:`cull_tiles`).
    """
    proj, rows = slot_moment_sums(gaussians, camera, depth_weight, pair_cap, with_depth, keep)
    # H_j = sum over the layout's entries (theta, theta', k) of scale * M_k J_(theta j) J_(theta' j)
    jac = image_jacobian(camera, proj)
    entries = moment_layout(jnp.asarray(depth_weight, gaussians.dtype), with_depth)[1]
    cols = []
    for j in range(N_PARAMS):
        terms = [c * rows[:, k] * jac[i][j] * jac[t][j] for i, t, k, c in entries if j in jac[i] and j in jac[t]]
        cols.append(sum(terms))
    return jnp.stack(cols, -1)


def image_jacobian(camera: Camera, proj) -> list[dict[int, Float[Array, " n"]]]:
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


def moment_weights(gaussians: Gaussians, camera: Camera, proj, inv, depth_weight, with_depth: bool):
    """Per-Gaussian weights of the slot moments in the score ``sum_j H(x)_j inv_j`` (n, moments).

    ``sum_j inv_j H_j = sum_(theta, theta') M_(theta theta') Q_(theta theta')`` with
    ``Q = J diag(inv) J^T``, so each moment of :func:`moment_layout` weighs the sum of the
    ``Q`` entries it stands for (times their depth scale).
    """
    jac = image_jacobian(camera, proj)
    n_moments, entries = moment_layout(depth_weight, with_depth)
    cols = [jnp.zeros(proj.depth.shape, gaussians.dtype) for _ in range(n_moments)]
    for i, t, k, c in entries:  # Q_(i t) = sum_j J_(i j) J_(t j) inv_j over the parameters both move
        cols[k] = cols[k] + c * sum(jac[i][j] * jac[t][j] * inv[:, j] for j in jac[i] if j in jac[t])
    return jnp.stack(cols, -1)


def view_score_shares(gaussians: Gaussians, camera: Camera, inv, depth_weight, pair_cap: int, with_depth: bool):
    """Each Gaussian's share ``sum_{j of i} H(x)_j inv_j`` of one view's score (N,), traceable.

    Every slot's moments are contracted with its Gaussian's gathered weights before they are
    summed back, so one number per slot reaches the Gaussian and no ``J^T M J`` is formed.
    """
    return _reverse_moments(gaussians, camera, depth_weight, pair_cap, with_depth, inv)[1][:, 0]
