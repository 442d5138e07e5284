"""Fisher information of a Gaussian map per view and expected information gain (FisherRF; docs/method.md#fisher-information-and-eig).

For a view x with rendered color ``f(x; w)`` (and depth ``D(x; w)``), the per-view Fisher diagonal is

    H(x)_j = sum_pixels sum_{c in rgb} (d f_c / d w_j)^2  +  depth_weight * sum_pixels (d D / d w_j)^2,

the exact diagonal of ``J^T J`` (unit measurement covariance), each channel squared on its own, for
every Gaussian parameter ``w_j`` (``means``, ``log_scales``, ``logit_opacities``, ``rgb``).
``EIG(x) = sum_j H(x)_j / (H_train_j + lambda)`` with ``H_train`` the sum over the captured views.

**lambda convention.** The paper's negative log-likelihood ``(y - f)^T (y - f)`` has no 1/2, so its
Hessian is ``2 J^T J``; here ``H = J^T J`` and ``lambda = 0.1`` is relative to ``J^T J`` (the paper's
``lambda = 0.1`` on ``2 J^T J`` would be 0.05 here). Scores differ from code that uses ``2 J^T J``
by that factor and that lambda; rankings differ only through lambda.
The package follows the computation:

* ``_moments`` -- the per-slot second moments of a view's derivatives (one reverse traversal of
  the renderer) and the diagonal ``H_i = diag(J_i^T M_i J_i)`` they give, never a dense Jacobian;
* ``_scores`` -- EIG scores without diagonals: the contracted score as a per-pixel density, in
  two forward traversals;
* ``_views`` -- batches of views: stacking, fixed-size compiled chunks, strips;
* ``_variance`` -- the expected reduction of a weighted posterior variance by a view (the
  risk-targeted view policy's score, ``docs/policies.md``), from the view's diagonal;
* this module -- the checked public functions (``__all__``).

Only active Gaussians in front of the camera reach a tile list; every other one gets 0.

**Batches of views.** :func:`accumulate` and :func:`eig_scores` take a list or a stacked Camera,
split it into chunks of ``chunk`` views and run one jit-compiled function per chunk (``lax.map``
over its views, not ``vmap``: a vmapped traversal runs every view to the longest list). The pair
capacity (static size of the tile lists) is computed once for all the views, by the renderer's
one rule (:func:`raem_jax.rendering.resolve_pair_capacity`). ``scale < 1`` scores every candidate at
a lower resolution (:meth:`Camera.scaled`); the diagonal is a pixel sum, so only the ranking
matters there (``docs/fisher.md`` reports the rank correlation it keeps). Timings:
``docs/benchmarks.md``.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._checks import check_gaussians, check_number, is_traced
from ..camera import Camera
from ..gaussians import Gaussians
from ..rendering import render_features, resolve_pair_capacity
from ._moments import N_PARAMS, pack_parameters, unpack_parameters, view_diagonal, view_score_shares
from ._scores import view_score_total
from ._variance import view_variance_reduction
from ._views import CONCURRENT_CHUNKS, DEFAULT_CHUNK, as_stacked, canonical_camera, kept_gaussians, map_chunks, scoring_cameras, strips

#: FisherRF's EIG prior lambda, relative to ``J^T J`` (the module docstring): the paper's default.
LAM = 0.1

__all__ = [
    "LAM",
    "N_PARAMS",
    "accumulate",
    "as_stacked",
    "canonical_camera",
    "eig_per_gaussian",
    "eig_scores",
    "kept_gaussians",
    "map_chunks",
    "pack_parameters",
    "uncertainty_image",
    "unpack_parameters",
    "variance_reduction_scores",
    "view_fisher_diagonal",
]


# ---------------------------------------------------------------------------------- compiled
@functools.partial(jax.jit, static_argnames=("pair_cap", "with_depth"))
def _chunk_score_totals(gaussians, cameras, inv, depth_weight, pair_cap, with_depth):
    """Scores (c,) of a fixed-size chunk of stacked views, one after the other (``lax.map``)."""
    return jax.lax.map(lambda c: view_score_total(gaussians, c, inv, depth_weight, pair_cap, with_depth), cameras)


@functools.partial(jax.jit, static_argnames=("pair_cap", "with_depth"))
def _view_score_shares_jit(gaussians, camera, inv, depth_weight, pair_cap, with_depth):
    return view_score_shares(gaussians, camera, inv, depth_weight, pair_cap, with_depth)


@functools.partial(jax.jit, static_argnames=("pair_cap", "with_depth"))
def _view_diagonal_jit(gaussians, camera, depth_weight, pair_cap, with_depth):
    return view_diagonal(gaussians, camera, depth_weight, pair_cap, with_depth)


@functools.partial(jax.jit, static_argnames=("pair_cap", "with_depth"))
def _chunk_diagonals(gaussians, cameras, depth_weight, pair_cap, with_depth):
    """Packed diagonals (c, N, 8) of a fixed-size chunk of stacked views, one after the other."""
    return jax.lax.map(lambda c: view_diagonal(gaussians, c, depth_weight, pair_cap, with_depth), cameras)


@functools.partial(jax.jit, static_argnames=("pair_cap", "with_depth"))
def _chunk_variance_reductions(gaussians, cameras, prior, sens, depth_weight, pair_cap, with_depth):
    """Variance reductions (c,) of a fixed-size chunk of stacked views, one after the other."""
    return jax.lax.map(lambda c: view_variance_reduction(gaussians, c, prior, sens, depth_weight, pair_cap, with_depth), cameras)


# ---------------------------------------------------------------------------------- checks
def _check_depth_weight(fn: str, depth_weight) -> float:
    if is_traced(depth_weight):
        raise ValueError(f"{fn}: depth_weight must be a concrete number (it selects the compiled variant)")
    return check_number(fn, "depth_weight", depth_weight, lo=0)


def _check_lam(fn: str, lam) -> None:
    if not is_traced(lam):
        check_number(fn, "lam", lam, lo=0, lo_open=True)


def _one_view_args(fn: str, gaussians, camera, depth_weight, pair_capacity):
    """Checked arguments of a one-view function: the canonical camera, depth weight, pair capacity."""
    check_gaussians(fn, gaussians)
    if not isinstance(camera, Camera) or camera.batch_shape:
        raise ValueError(f"{fn}: expected one unbatched Camera (use accumulate / eig_scores for batches)")
    dw = _check_depth_weight(fn, depth_weight)
    camera = canonical_camera(camera, gaussians.dtype)
    return camera, dw, resolve_pair_capacity(fn, gaussians, camera, pair_capacity)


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
    """Per-view Fisher diagonal ``H(x)_j = sum_pixels sum_c (d f_c / d w_j)^2 (+ depth term)``.

    One unbatched camera; use :func:`accumulate` or :func:`eig_scores` for many. An even-width view
    is computed as :data:`CONCURRENT_CHUNKS` vertical strips at once (:func:`.views.strips`, a CPU
    speed path; the strips sum to the whole view).

    **Arguments:**

    - ``gaussians``: the map.
    - ``camera``: one unbatched camera.
    - ``depth_weight``: weight of the depth term ``depth_weight * (d D / d w_j)^2`` (0: color only).
    - ``pair_capacity``: static size of the tile lists
      (:func:`raem_jax.rendering.resolve_pair_capacity`).

    **Returns:** a ``gaussians``-shaped pytree of the diagonal (``active`` passed through; inactive
    slots 0).
    """
    camera, dw, cap = _one_view_args("view_fisher_diagonal", gaussians, camera, depth_weight, pair_capacity)
    parts = strips(camera, CONCURRENT_CHUNKS)
    if parts is None:
        return unpack_parameters(_view_diagonal_jit(gaussians, camera, dw, cap, dw > 0), gaussians)
    diagonals = map_chunks(lambda c, _: _chunk_diagonals(gaussians, c, dw, cap, dw > 0)[0], parts, 1)
    return unpack_parameters(functools.reduce(jnp.add, diagonals), gaussians)


def accumulate(
    gaussians: Gaussians,
    cameras: Camera | Sequence[Camera],
    *,
    depth_weight: float = 0.0,
    chunk: int = DEFAULT_CHUNK,
    pair_capacity: int | None = None,
) -> Gaussians:
    """``H_train = sum over the captured views of H(x)``.

    **Arguments:**

    - ``gaussians``: the map.
    - ``cameras``: the captured views: a list of cameras, a stacked camera or one camera.
    - ``depth_weight``: weight of the depth term of every diagonal (0: color only).
    - ``chunk``: views per compiled chunk (speed and memory only).
    - ``pair_capacity``: static size of the tile lists
      (:func:`raem_jax.rendering.resolve_pair_capacity`).

    **Returns:** a ``gaussians``-shaped pytree holding ``H_train`` for every parameter (inactive
    slots 0).
    """
    fn = "accumulate"
    check_gaussians(fn, gaussians)
    cams = as_stacked(fn, cameras, gaussians.dtype)
    dw = _check_depth_weight(fn, depth_weight)
    cap = resolve_pair_capacity(fn, gaussians, cams, pair_capacity)
    parts = map_chunks(
        lambda c, wt: jnp.einsum("c,cnj->nj", wt.astype(gaussians.dtype), _chunk_diagonals(gaussians, c, dw, cap, dw > 0)),
        cams,
        chunk,
        fn_name=fn,
    )
    return unpack_parameters(functools.reduce(jnp.add, parts), gaussians)


def _scoring_views(fn: str, gaussians: Gaussians, cameras, scale, depth_weight, pair_capacity):
    """The candidates (:func:`._views.scoring_cameras`), the checked depth weight and the pair capacity."""
    dw = _check_depth_weight(fn, depth_weight)
    cams, cap = scoring_cameras(fn, gaussians, cameras, scale, pair_capacity)
    return cams, dw, cap


def eig_scores(
    gaussians: Gaussians,
    cameras: Camera | Sequence[Camera],
    h_train: Gaussians,
    *,
    lam: float = LAM,
    mask: Bool[Array, " n"] | None = None,
    depth_weight: float = 0.0,
    scale: float = 1.0,
    chunk: int = DEFAULT_CHUNK,
    pair_capacity: int | None = None,
) -> Float[Array, " c"]:
    """Expected information gain ``EIG(x) = sum_j H(x)_j / (H_train_j + lambda)`` per candidate.

    Computed without forming ``H(x)`` (:mod:`.scores`); lambda is relative to ``J^T J`` (module
    docstring).

    **Arguments:**

    - ``gaussians``: the map.
    - ``cameras``: the candidate views: a list of cameras, a stacked camera or one camera.
    - ``h_train``: ``H_train`` from :func:`accumulate` on the same map.
    - ``lam``: the prior lambda > 0.
    - ``mask``: bool (N,): restrict the sum to the parameters of those Gaussians (RaEM's M(p)).
    - ``depth_weight``: weight of the depth term (0: color only).
    - ``scale``: score every candidate at this fraction of its resolution (``< 1`` is a proxy).
    - ``chunk``: views per compiled chunk (speed and memory only).
    - ``pair_capacity``: static size of the tile lists
      (:func:`raem_jax.rendering.resolve_pair_capacity`).

    **Returns:** the scores, shape (C,), one per candidate in order.
    """
    fn = "eig_scores"
    check_gaussians(fn, gaussians)
    _check_lam(fn, lam)
    cams, dw, cap = _scoring_views(fn, gaussians, cameras, scale, depth_weight, pair_capacity)
    inv = _inverse_weights(gaussians, h_train, lam, mask)
    parts = map_chunks(lambda c, _: _chunk_score_totals(gaussians, c, inv, dw, cap, dw > 0), cams, chunk, fn_name=fn)
    return jnp.concatenate(parts)[: cams.batch_shape[0]]


def eig_per_gaussian(
    gaussians: Gaussians,
    camera: Camera,
    h_train: Gaussians,
    *,
    lam: float = LAM,
    depth_weight: float = 0.0,
    pair_capacity: int | None = None,
) -> Float[Array, " n"]:
    """Each Gaussian's share ``sum_{j of i} H(x)_j / (H_train_j + lambda)`` of one view's EIG (N,).

    One reverse traversal, one contracted number per slot (:func:`.moments.view_score_shares`).
    """
    _check_lam("eig_per_gaussian", lam)
    camera, dw, cap = _one_view_args("eig_per_gaussian", gaussians, camera, depth_weight, pair_capacity)
    inv = _inverse_weights(gaussians, h_train, lam, None)
    return _view_score_shares_jit(gaussians, camera, inv, dw, cap, dw > 0)


def uncertainty_image(
    gaussians: Gaussians,
    camera: Camera,
    h_train: Gaussians,
    *,
    lam: float = LAM,
    pair_capacity: int | None = None,
) -> Float[Array, "h w"]:
    """Per-pixel uncertainty: ``u_i = mean_j 1 / (H_train_j + lambda)`` over i's 8 parameters, composited.

    The image is ``sum_i w_i u_i`` (not normalized by the silhouette), as a color is rendered.
    """
    fn = "uncertainty_image"
    check_gaussians(fn, gaussians)
    _check_lam(fn, lam)
    inv = _inverse_weights(gaussians, h_train, lam, None)
    u = jnp.mean(inv, -1)
    _, image = render_features(gaussians, camera, u[:, None], pair_capacity=pair_capacity)
    return image[..., 0]


def variance_reduction_scores(
    gaussians: Gaussians,
    cameras: Camera | Sequence[Camera],
    h_train: Gaussians,
    sensitivity: Gaussians,
    *,
    lam: float = LAM,
    depth_weight: float = 0.0,
    scale: float = 1.0,
    chunk: int = DEFAULT_CHUNK,
    pair_capacity: int | None = None,
) -> Float[Array, " c"]:
    """Expected reduction ``dV(x) = sum_j S_j (1 / P_j - 1 / (P_j + H(x)_j))`` of a weighted variance, per candidate.

    ``P_j = H_train_j + lambda`` is the diagonal precision of the captured views and ``S`` the
    weights of the variance ``sum_j S_j / P_j`` (the risk-targeted policy's
    :func:`raem_jax.risk.risk_sensitivity`); ``H(x)`` is candidate x's diagonal
    (:func:`view_fisher_diagonal`), computed only over the tiles of the Gaussians with some
    ``S_j > 0`` (:mod:`._variance`). Units: those of ``S`` (m^2 for the risk's variance).

    **Arguments:**

    - ``gaussians``: the map.
    - ``cameras``: the candidate views: a list of cameras, a stacked camera or one camera.
    - ``h_train``: ``H_train`` from :func:`accumulate` on the same map.
    - ``sensitivity``: a ``gaussians``-shaped pytree of the weights ``S_j >= 0`` (inactive slots ignored).
    - ``lam``: the prior lambda > 0 (relative to ``J^T J``, module docstring).
    - ``depth_weight``, ``scale``, ``chunk``, ``pair_capacity``: as for :func:`eig_scores`.

    **Returns:** the reductions, shape (C,), one per candidate in order (>= 0).
    """
    fn = "variance_reduction_scores"
    check_gaussians(fn, gaussians)
    _check_lam(fn, lam)
    for name, tree in (("h_train", h_train), ("sensitivity", sensitivity)):
        if not isinstance(tree, Gaussians) or tree.means.shape != gaussians.means.shape:
            raise ValueError(f"{fn}: {name} must be a Gaussians-shaped pytree of capacity {gaussians.capacity}")
    sens = pack_parameters(sensitivity).astype(gaussians.dtype)
    if not is_traced(sens) and not bool(jnp.all(jnp.isfinite(sens) & (sens >= 0))):
        raise ValueError(f"{fn}: sensitivity must be non-negative and finite")
    sens = sens * gaussians.mask[:, None]
    cams, dw, cap = _scoring_views(fn, gaussians, cameras, scale, depth_weight, pair_capacity)
    prior = pack_parameters(h_train).astype(gaussians.dtype) + lam
    parts = map_chunks(lambda c, _: _chunk_variance_reductions(gaussians, c, prior, sens, dw, cap, dw > 0), cams, chunk, fn_name=fn)
    return jnp.concatenate(parts)[: cams.batch_shape[0]]
