"""Risk of collision and risk-aware environment masking (docs/method.md#risk, #raem-mask).

For a waypoint p and a Gaussian x_i ~ N(mu_i, Sigma_i) the signed distance
``d(p, x_i) = <x_i - p, u>``, ``u = (mu_i - p) / ||mu_i - p||``, is normal with mean ``||mu_i - p||``
and variance ``u^T Sigma_i u`` (``sigma_i^2`` for isotropic Gaussians; Lemma 1 and its anisotropic
form). Its lower-tail AV@R at confidence level eps is ``mu - kappa_eps sigma`` with
``kappa_eps = phi(z) / eps``, ``z = Phi^{-1}(eps) = sqrt(2) erfinv(2 eps - 1)``; this equals the
paper's ``1 / (sqrt(2 pi) eps exp(iota^2))``. kappa is computed from ``ndtri`` in log space, which
stays accurate in float32 over the whole of (0, 1) (the erfinv form loses digits near eps = 1).

Choices the paper leaves open, made here:

* **Coincident points.** The direction u is undefined when mu_i = p *exactly* (after rounding:
  all three coordinate differences are zero). Isotropic: sigma_i. Anisotropic: the square root of
  the largest eigenvalue of Sigma_i (closed form, exact for diagonal matrices). The direction is
  computed from the difference scaled by its largest component, so it never under- or overflows.
* **Ties** in the minimum go to the lowest index, bit for bit: the pruned search and the brute
  force evaluate every pair with the same floating-point operations and agree exactly.
* **Robot radius** r is subtracted from the minimum: ``alpha_k = min_i AV@R_i - r`` (the same as
  subtracting r from every distance, without changing which Gaussian is the closest).
* **Minimum opacity**: a Gaussian counts as an obstacle when ``opacity >= min_opacity``.
* **Floor**: Gaussians with center ``z <= floor_height + margin`` are not obstacles;
  ``floor_height=None`` turns the rule off (aerial paths).
* **Segment samples** (S per segment): S evenly spaced points ``t = j / (S + 1)`` inside each
  segment ``p_k -> p_{k+1}``; each sample is attributed to the nearer end point (a midpoint to
  both), so ``alpha_k`` covers the half-segments on either side of waypoint k.
* **Infinite distances**: ``mu = +inf`` (no obstacle) is accepted by the elementwise functions and
  propagates (AV@R +inf, level-set risk 0, masking radius 0); NaN and -inf are errors.
* **Level-set cutoff** d_s defaults to 0.5 m (the paper gives none).

The package: ``_validate`` (the eager argument checks, shared with :mod:`raem_jax.metrics`),
``_stats`` (signed-distance statistics per pair), ``_search`` (the exact pruned search for the
minimum over Gaussians and its brute-force twin), ``_soft`` (the soft-minimum risk and its
closed-form gradient, the risk-targeted view policy's sensitivity: ``docs/policies.md``), and this
module's public functions (``__all__``).

**Gaussians in, covariances kept.** :func:`path_risk`, :func:`environment_mask` and
:func:`raem_jax.metrics.closest_distance` take a :class:`~raem_jax.gaussians.Gaussians` in place
of ``(means, sigmas_or_covariances)``: an anisotropic map (an imported INRIA PLY) then uses its
full covariances, an isotropic one its sigmas, so the covariances cannot be dropped by accident.
Bare arrays are still accepted. A Gaussians' inactive slots (its padding) are never obstacles,
whatever ``obstacle_mask`` the caller passes.
"""

from __future__ import annotations

from functools import partial
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.special import ndtri
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Real

from .._checks import (
    Means,
    NestedList,
    Numbers,
    ObstacleMask,
    Spread,
    Waypoints,
    check_gaussians,
    check_number,
    check_positive_int,
    pow2_ceil,
    pow2_floor,
)
from ..gaussians import Gaussians
from ._search import _PAIR_BUDGET, path_risk_jit, plan, row_chunks, spatial_order
from ._soft import soft_pairs, soft_reduce, waypoint_chunk
from ._stats import distance_stats, gaussian_params, kappa_of
from ._validate import (
    as_dtype,
    check_eps,
    check_finite,
    check_mask,
    check_no_nan,
    check_points,
    check_scalar,
    check_sigma,
    check_values,
    float_dtype,
    opacity_filter,
    real_array,
)

__all__ = [
    "BETA1",
    "BETA2",
    "EPS",
    "TAU",
    "avar",
    "distance_stats",
    "environment_mask",
    "expected_distance",
    "kappa",
    "levelset_risk",
    "map_arrays",
    "map_spread",
    "masking_radius",
    "obstacle_mask",
    "path_risk",
    "risk_sensitivity",
    "soft_path_risk",
    "soft_risk_gradient",
    "soft_risk_variance",
    "value_at_risk",
]

#: The paper's defaults: the AV@R confidence level, and RaEM's radius ``beta1 exp(-beta2 alpha)``.
EPS, BETA1, BETA2 = 0.1, 0.2, 1.0
#: Temperature (m) of the soft-minimum risk (:func:`soft_path_risk`): about one splat's scale, so
#: that the Gaussians within a few centimeters of the closest share its gradient.
TAU = 0.02


# --------------------------------------------------------------------------- elementwise risk


def kappa(eps: Numbers = EPS) -> Float[Array, "..."]:
    """AV@R multiplier kappa_eps = 1 / (sqrt(2 pi) eps exp(iota^2)), iota = erfinv(2 eps - 1)."""
    e = check_eps("kappa", eps)
    return kappa_of(as_dtype(e, float_dtype(e)))


def _mu_sigma_eps(fn, mu, sigma, eps, *extra):
    dt = float_dtype(mu, sigma, eps, *extra)
    mu = check_no_nan(fn, "mu", mu)
    sigma = check_sigma(fn, "sigma", sigma)
    e = check_eps(fn, eps)
    return as_dtype(mu, dt), as_dtype(sigma, dt), as_dtype(e, dt), dt


def value_at_risk(mu: Numbers, sigma: Numbers, eps: Numbers = EPS) -> Float[Array, "..."]:
    """Lower-tail VaR_eps(d) = mu + sqrt(2) sigma erfinv(2 eps - 1) of d ~ N(mu, sigma^2)."""
    mu, sigma, e, _ = _mu_sigma_eps("value_at_risk", mu, sigma, eps)
    return mu + sigma * ndtri(e)


def avar(mu: Numbers, sigma: Numbers, eps: Numbers = EPS) -> Float[Array, "..."]:
    """AV@R_eps(d) = E[d | d < VaR_eps(d)] = mu - kappa_eps sigma of d ~ N(mu, sigma^2)."""
    mu, sigma, e, _ = _mu_sigma_eps("avar", mu, sigma, eps)
    return mu - kappa_of(e) * sigma


def levelset_risk(mu: Numbers, sigma: Numbers, eps: Numbers = EPS, d_s: Numbers = 0.5) -> Float[Array, "..."]:
    """Level-set risk A: 0 if a >= d_s, d_s / a - 1 if 0 < a < d_s, +inf if a <= 0 (a = AV@R)."""
    fn = "levelset_risk"
    ds = check_values(fn, "d_s", real_array(fn, "d_s", d_s), lambda xp, a: ~(xp.isfinite(a) & (a > 0)), "must be positive and finite")
    mu, sigma, e, dt = _mu_sigma_eps(fn, mu, sigma, eps, d_s)
    a = mu - kappa_of(e) * sigma
    ds = as_dtype(ds, dt)
    safe = jnp.where(a > 0, a, jnp.ones_like(a))
    return jnp.where(a >= ds, jnp.zeros_like(a), jnp.where(a > 0, ds / safe - 1, jnp.full_like(a, jnp.inf)))


def expected_distance(mu: Numbers) -> Float[Array, "..."]:
    """Expected-value risk E[d] = ||mu_i - p|| (the E[d] ablation; the mean of the distance).

    The per-waypoint E[d] risk is ``path_risk(waypoints, means, jnp.zeros(n))``: AV@R with
    sigma = 0 is the mean.
    """
    mu = check_no_nan("expected_distance", "mu", mu)
    return as_dtype(mu, float_dtype(mu))





# --------------------------------------------------------------------------- path risk


def map_spread(gaussians: Gaussians) -> Float[Array, " n"] | Float[Array, "n 3 3"]:
    """What the risk reads of a map's spread: its covariances when anisotropic, else its sigmas."""
    return gaussians.covariances() if gaussians.is_anisotropic else gaussians.sigmas


def map_arrays(fn: str, gaussians_or_means, sigmas_or_covariances, eps, opacities):
    """``(means, spread, eps, opacities)`` from a Gaussians (third positional = eps) or bare arrays.

    The one rule of every entry point that takes a map (:func:`path_risk`,
    :func:`raem_jax.metrics.closest_distance`): a Gaussians brings its own spread (covariances
    when anisotropic) and opacities; bare means need their ``sigmas_or_covariances``.
    """
    if isinstance(gaussians_or_means, Gaussians):
        g = gaussians_or_means
        if sigmas_or_covariances is not None:
            if np.ndim(sigmas_or_covariances) != 0:
                raise ValueError(f"{fn}: given a Gaussians, pass no sigmas_or_covariances (they come from the map)")
            eps = sigmas_or_covariances  # path_risk(path, g, eps)
        return g.means, map_spread(g), eps, (g.opacities if opacities is None else opacities)
    if sigmas_or_covariances is None:
        raise ValueError(f"{fn}: pass a Gaussians, or means with their sigmas_or_covariances")
    return gaussians_or_means, sigmas_or_covariances, eps, opacities


def path_risk(
    waypoints: Waypoints,
    means: Gaussians | Means,
    sigmas_or_covariances: Spread | Float[ArrayLike, ""] | None = None,  # a scalar: eps, after a Gaussians
    eps: ArrayLike = EPS,
    *,
    obstacle_mask: ObstacleMask | None = None,
    robot_radius: ArrayLike = 0.0,
    opacities: Real[ArrayLike, " n"] | NestedList | None = None,
    min_opacity: ArrayLike = 0.0,
    segment_samples: int = 0,
    method: Literal["auto", "pruned", "brute"] = "auto",
    block_size: int | None = None,
    candidate_blocks: int = 24,
) -> tuple[Float[Array, " k"], Int[Array, " k"]]:
    """Risk alpha_k = min_i AV@R_eps(d(p_k, x_i)) per waypoint and the index of that Gaussian.

    Ties go to the lowest index; with no obstacle Gaussian left alpha_k = +inf and the index is -1.
    Inputs are validated eagerly (a one-line ``ValueError`` naming the argument).

    **Arguments:**

    - ``waypoints``: the path, (K, 3) meters.
    - ``means``: a :class:`~raem_jax.gaussians.Gaussians` (its covariances when anisotropic, its
      sigmas otherwise, its opacities for ``min_opacity``), or the centers (N, 3).
    - ``sigmas_or_covariances``: with bare means, the sigmas (N,) or covariances (N, 3, 3); with a
      Gaussians, omit it (a scalar here is read as ``eps``: ``path_risk(path, g, 0.1)``).
    - ``eps``: AV@R confidence level in (0, 1).
    - ``obstacle_mask``: bool (N,): only these Gaussians are obstacles (:func:`obstacle_mask`); a
      Gaussians' inactive slots never are, with or without it.
    - ``robot_radius``: subtracted from alpha (>= 0).
    - ``opacities``: (N,) for ``min_opacity`` (taken from a Gaussians when omitted).
    - ``min_opacity``: Gaussians below this opacity are not obstacles (0: off).
    - ``segment_samples``: points added inside each segment (module docstring).
    - ``method``: "pruned" (exact block search), "brute" (chunked double loop) or "auto" (brute
      force up to 2^20 pairs); the result is the same.
    - ``block_size``: block size of the pruned search (speed only).
    - ``candidate_blocks``: blocks evaluated per round of the pruned search (speed only).

    **Returns:** ``(alpha, index)``: alpha_k (K,) in the dtype of the inputs and the index (K,)
    int32 of the AV@R-closest Gaussian (-1 where there is none).
    """
    fn = "path_risk"
    active = means.active_bool if isinstance(means, Gaussians) else None
    means, sigmas_or_covariances, eps, opacities = map_arrays(fn, means, sigmas_or_covariances, eps, opacities)
    if method not in ("auto", "pruned", "brute"):
        raise ValueError(f"{fn}: method must be 'auto', 'pruned' or 'brute', got {method!r}")
    check_positive_int(fn, "segment_samples", segment_samples, minimum=0)
    check_positive_int(fn, "candidate_blocks", candidate_blocks)
    check_positive_int(fn, "block_size", block_size, allow_none=True)
    p = check_points(fn, "waypoints", waypoints)
    m = check_points(fn, "means", means)
    dt = float_dtype(p, m, sigmas_or_covariances)
    n = m.shape[0]
    aniso, params = gaussian_params(fn, "sigmas_or_covariances", sigmas_or_covariances, dt, n)
    e = check_scalar(fn, "eps", check_eps(fn, eps))
    valid = check_mask(fn, "obstacle_mask", obstacle_mask, n)
    if active is not None:
        valid = valid & active  # a map's inactive slots are never obstacles, whatever obstacle_mask says
    r = check_values(fn, "robot_radius", check_scalar(fn, "robot_radius", real_array(fn, "robot_radius", robot_radius)), lambda xp, a: ~(xp.isfinite(a) & (a >= 0)), "must be non-negative and finite")
    valid = opacity_filter(fn, valid, opacities, min_opacity, n, dt)
    k = p.shape[0]
    if k == 0:
        return jnp.zeros((0,), dt), jnp.zeros((0,), jnp.int32)
    if n == 0:
        return jnp.full((k,), jnp.inf, dt), jnp.full((k,), -1, jnp.int32)
    q = k + (k - 1) * int(segment_samples)
    method, block, cand, k_chunk, n_chunk = plan(q, n, method, block_size, int(candidate_blocks))
    p, m = as_dtype(p, dt), as_dtype(m, dt)
    order = spatial_order(m, valid) if method == "pruned" else jnp.zeros((0,), jnp.int32)
    return path_risk_jit(
        p, m, params, valid, as_dtype(e, dt), as_dtype(r, dt), order,
        aniso=aniso, method=method, block=block, cand=cand, k_chunk=k_chunk, n_chunk=n_chunk,
        samples=int(segment_samples),
    )  # fmt: skip


# --------------------------------------------------------------------------- masks


def obstacle_mask(
    gaussians_or_means: Gaussians | Means,
    floor_height: ArrayLike | None,
    *,
    margin: ArrayLike = 0.05,
    min_opacity: ArrayLike = 0.0,
) -> Bool[Array, " n"]:
    """The obstacle Gaussians: the ones that count in the risk and in the RaEM mask.

    Gaussian i is an obstacle when it is active, ``opacity_i >= min_opacity`` and, with the floor
    rule on (``floor_height`` not None), it is not floor:

        obstacle_i = active_i and o_i >= min_opacity and z_i > floor_height + margin and not floor_i

    ``floor_i`` is the map's floor label (:attr:`Gaussians.floor`, set by the mapper from the
    surface the Gaussian's pixel saw; ``docs/mapping.md``, "Floor labels"), so a floor splat that
    fitting lifted above the margin stays out; the height rule still covers unlabelled maps and
    splats at floor level. ``floor_height=None`` turns both off (aerial paths).

    **Arguments:**

    - ``gaussians_or_means``: a :class:`Gaussians` (its active mask, opacities and floor labels are
      read) or bare (N, 3) means (all active, unlabelled; ``min_opacity`` must then be 0).
    - ``floor_height``: the floor's z (m), or None for no floor rule.
    - ``margin``: how far above the floor a center still counts as floor (m, >= 0).
    - ``min_opacity``: the least opacity of an obstacle.

    **Returns:** a boolean (N,) mask.
    """
    fn = "obstacle_mask"
    labels = None
    if isinstance(gaussians_or_means, Gaussians):
        g = gaussians_or_means
        m = check_points(fn, "gaussians.means", g.means)
        keep = g.active_bool
        keep = opacity_filter(fn, keep, g.opacities, min_opacity, m.shape[0], g.dtype)
        labels = None if g.floor is None else g.floor_bool
    else:
        m = check_points(fn, "means", gaussians_or_means)
        keep = opacity_filter(fn, jnp.ones((m.shape[0],), bool), None, min_opacity, m.shape[0], None)
    if floor_height is None:
        return keep
    dt = float_dtype(m)
    fh = check_finite(fn, "floor_height", check_scalar(fn, "floor_height", real_array(fn, "floor_height", floor_height)))
    mg = check_finite(fn, "margin", check_scalar(fn, "margin", real_array(fn, "margin", margin)))
    mg = check_values(fn, "margin", mg, lambda xp, a: a < 0, "must be non-negative")
    keep = keep & (as_dtype(m, dt)[:, 2] > as_dtype(fh, dt) + as_dtype(mg, dt))
    return keep if labels is None else keep & ~labels


def masking_radius(alpha: Real[ArrayLike, "*k"] | NestedList, beta1: ArrayLike = BETA1, beta2: ArrayLike = BETA2) -> Float[Array, "*k"]:
    """RaEM masking radius r_mask(k) = beta_1 exp(-beta_2 alpha_k); alpha_k = +inf gives 0.

    beta_1 > 0 and beta_2 >= 0 (beta_2 = 0 is the uniform radius beta_1).
    """
    fn = "masking_radius"
    dt = float_dtype(alpha, beta1, beta2)
    a = check_no_nan(fn, "alpha", alpha)
    b1 = check_values(fn, "beta1", real_array(fn, "beta1", beta1), lambda xp, x: ~(xp.isfinite(x) & (x > 0)), "must be positive and finite")
    b2 = check_values(fn, "beta2", real_array(fn, "beta2", beta2), lambda xp, x: ~(xp.isfinite(x) & (x >= 0)), "must be non-negative and finite")
    a, b1, b2 = as_dtype(a, dt), as_dtype(b1, dt), as_dtype(b2, dt)
    expo = jnp.where(b2 == 0, jnp.zeros_like(a * b2), -b2 * a)
    return b1 * jnp.exp(expo)


def environment_mask(
    waypoints: Waypoints,
    means: Gaussians | Means,
    radii: Real[ArrayLike, " k"] | Real[ArrayLike, ""] | NestedList,
    *,
    obstacle_mask: ObstacleMask | None = None,
) -> Bool[Array, " n"]:
    """Masked environment M(p) = {i : ||mu_i - p_k|| <= r_k for some k}, obstacle Gaussians only.

    ``means`` is a :class:`~raem_jax.gaussians.Gaussians` (its inactive slots are never in the
    mask) or the centers (N, 3). ``radii`` is per
    waypoint (K,) or a scalar (the uniform-radius variant); +inf is allowed. Chunked over
    Gaussians (about 2^20 pairs per step).
    """
    fn = "environment_mask"
    active = None
    if isinstance(means, Gaussians):
        active, means = means.active_bool, means.means
    p = check_points(fn, "waypoints", waypoints)
    m = check_points(fn, "means", means)
    dt = float_dtype(p, m, radii)
    k, n = p.shape[0], m.shape[0]
    r = real_array(fn, "radii", radii)
    if r.ndim != 0 and r.shape != (k,):
        raise ValueError(f"{fn}: radii must be a scalar or have shape ({k},) (one per waypoint), got {tuple(r.shape)}")
    r = check_values(fn, "radii", r, lambda xp, a: xp.isnan(a) | (a < 0), "must be non-negative (no NaN)")
    valid = check_mask(fn, "obstacle_mask", obstacle_mask, n)
    if active is not None:
        valid = valid & active  # a map's inactive slots are never masked
    if k == 0 or n == 0:
        return jnp.zeros((n,), bool)
    r = jnp.broadcast_to(as_dtype(r, dt), (k,))
    n_chunk = max(1, min(pow2_ceil(n), pow2_floor(_PAIR_BUDGET // k)))
    return _environment_mask_jit(as_dtype(p, dt), as_dtype(m, dt), r, valid, n_chunk=n_chunk)


@partial(jax.jit, static_argnames=("n_chunk",))
def _environment_mask_jit(p, m, r, valid, *, n_chunk):
    def per_chunk(mc):
        dx, dy, dz = mc[:, None, 0] - p[None, :, 0], mc[:, None, 1] - p[None, :, 1], mc[:, None, 2] - p[None, :, 2]
        return jnp.any(jnp.sqrt(dx * dx + dy * dy + dz * dz) <= r[None], axis=1)

    inside = lax.map(per_chunk, row_chunks(m, n_chunk)).reshape(-1)[: m.shape[0]]
    return inside & valid


# --------------------------------------------------------------------------- soft-minimum risk


def _soft_args(fn: str, waypoints, gaussians, eps, tau, obstacle_mask):
    """Checked ``(p, means, sigma, valid, kappa, tau)`` of the soft-minimum functions, in the map's dtype."""
    check_gaussians(fn, gaussians)
    dt = gaussians.dtype
    p = check_points(fn, "waypoints", waypoints)
    e = check_scalar(fn, "eps", check_eps(fn, eps))
    t = check_number(fn, "tau", tau, lo=0.0, lo_open=True)
    valid = check_mask(fn, "obstacle_mask", obstacle_mask, gaussians.capacity) & gaussians.active_bool
    return as_dtype(p, dt), gaussians.means, gaussians.sigmas, valid, kappa_of(as_dtype(e, dt)), jnp.asarray(t, dt)


def soft_path_risk(
    waypoints: Waypoints,
    gaussians: Gaussians,
    eps: ArrayLike = EPS,
    *,
    tau: float = TAU,
    obstacle_mask: ObstacleMask | None = None,
) -> Float[Array, " k"]:
    """Soft-minimum risk ``alpha_k = -tau log sum_i exp(-a_ik / tau)``, ``a_ik = ||mu_i - p_k|| - kappa sigma_i``.

    The sum runs over the obstacle Gaussians (``obstacle_mask`` and active); sigma_i is the isotropic
    scale ``exp(log_scale_i)`` (an anisotropic map's mean scale, the one the Fisher diagonal has).
    ``min_i a_ik - tau log n <= alpha_k <= min_i a_ik``; as ``tau -> 0`` it is :func:`path_risk`'s
    minimum. A waypoint without obstacles gets +inf.

    **Arguments:**

    - ``waypoints``: the path (K, 3), meters.
    - ``gaussians``: the map.
    - ``eps``: AV@R confidence level in (0, 1).
    - ``tau``: the temperature (m), > 0.
    - ``obstacle_mask``: bool (N,): the obstacle Gaussians (:func:`obstacle_mask`).

    **Returns:** alpha (K,) in meters, in the map's dtype.
    """
    p, m, s, valid, kap, t = _soft_args("soft_path_risk", waypoints, gaussians, eps, tau, obstacle_mask)
    if p.shape[0] == 0:
        return jnp.zeros((0,), m.dtype)
    return soft_reduce(p, m, s, valid, kap, t, None, k_chunk=waypoint_chunk(p.shape[0], m.shape[0]), what="alpha")


def soft_risk_gradient(
    waypoints: Waypoints,
    gaussians: Gaussians,
    eps: ArrayLike = EPS,
    *,
    tau: float = TAU,
    obstacle_mask: ObstacleMask | None = None,
) -> tuple[Float[Array, " k"], Float[Array, "k n 3"], Float[Array, "k n"]]:
    """The soft-minimum risk and its gradient per waypoint, closed form (materializes K x N: small problems).

    ``d alpha_k / d mu_i = s_ik (mu_i - p_k) / ||mu_i - p_k||`` and
    ``d alpha_k / d log_scale_i = -s_ik kappa sigma_i``, with ``s_ik = exp(-(a_ik - alpha_k) / tau)``
    the softmax weights (0 off the obstacles); every other parameter's gradient is 0. Arguments as
    :func:`soft_path_risk`.

    **Returns:** ``(alpha (K,), d alpha / d means (K, N, 3), d alpha / d log_scales (K, N))``.
    """
    p, m, s, valid, kap, t = _soft_args("soft_risk_gradient", waypoints, gaussians, eps, tau, obstacle_mask)
    alpha, w, u = soft_pairs(p, m, s, valid, kap, t)
    return alpha, w[..., None] * u, -w * (kap * s)[None]


def risk_sensitivity(
    waypoints: Waypoints,
    gaussians: Gaussians,
    weights: Real[ArrayLike, " k"] | NestedList,
    eps: ArrayLike = EPS,
    *,
    tau: float = TAU,
    obstacle_mask: ObstacleMask | None = None,
) -> Gaussians:
    """The weighted squared gradient ``S_j = sum_k w_k g_kj^2`` of the soft-minimum risk, per map parameter.

    ``g_k`` is :func:`soft_risk_gradient`'s; the sum is chunked over waypoints. With
    ``P_j`` a diagonal precision, ``sum_k w_k V_k = sum_j S_j / P_j`` (:func:`soft_risk_variance`).

    **Arguments:** as :func:`soft_path_risk`, and ``weights`` (K,) >= 0 (+inf not allowed; a weight
    of a waypoint without obstacles does not matter: its gradient is 0).

    **Returns:** a ``gaussians``-shaped pytree holding ``S`` in ``means`` (N, 3) and ``log_scales``
    (N,), and 0 in every other parameter (``active`` passed through), so that it lines up with the
    Fisher diagonals parameter by parameter (:func:`raem_jax.fisher.pack_parameters`).
    """
    fn = "risk_sensitivity"
    p, m, s, valid, kap, t = _soft_args(fn, waypoints, gaussians, eps, tau, obstacle_mask)
    w = real_array(fn, "weights", weights)
    if w.shape != (p.shape[0],):
        raise ValueError(f"{fn}: weights must have shape ({p.shape[0]},) (one per waypoint), got {tuple(w.shape)}")
    w = check_values(fn, "weights", w, lambda xp, a: ~(xp.isfinite(a) & (a >= 0)), "must be non-negative and finite")
    if p.shape[0] == 0:
        s_mu, s_ls = jnp.zeros_like(m), jnp.zeros_like(s)
    else:
        s_mu, s_ls = soft_reduce(p, m, s, valid, kap, t, as_dtype(w, m.dtype), k_chunk=waypoint_chunk(p.shape[0], m.shape[0]), what="sensitivity")
    zeros = lambda x: None if x is None else jnp.zeros_like(x)  # noqa: E731
    return Gaussians(s_mu, s_ls, jnp.zeros_like(s), jnp.zeros_like(gaussians.rgb), gaussians.active, zeros(gaussians.log_scales_xyz), zeros(gaussians.quats))


def soft_risk_variance(
    waypoints: Waypoints,
    gaussians: Gaussians,
    precision: Gaussians,
    eps: ArrayLike = EPS,
    *,
    tau: float = TAU,
    obstacle_mask: ObstacleMask | None = None,
) -> Float[Array, " k"]:
    """Posterior variance of each waypoint's soft-minimum risk, ``V_k = sum_j g_kj^2 / P_j`` (m^2).

    The delta-method variance of alpha_k under independent parameter errors of precision ``P_j``
    (for instance ``H_train + lambda``, the Fisher precision of the captured views). Only the means
    and log scales enter (every other ``g_kj`` is 0). Arguments as :func:`soft_path_risk`, and
    ``precision``: a ``gaussians``-shaped pytree, positive in ``means`` and ``log_scales``.

    **Returns:** V (K,), 0 where a waypoint has no obstacle.
    """
    fn = "soft_risk_variance"
    p, m, s, valid, kap, t = _soft_args(fn, waypoints, gaussians, eps, tau, obstacle_mask)
    if not isinstance(precision, Gaussians) or precision.means.shape != m.shape:
        raise ValueError(f"{fn}: precision must be a Gaussians-shaped pytree of capacity {gaussians.capacity}")
    p_mu, p_ls = as_dtype(precision.means, m.dtype), as_dtype(precision.log_scales, m.dtype)
    for name, x in (("precision.means", p_mu), ("precision.log_scales", p_ls)):
        check_values(fn, name, x, lambda xp, a: ~(xp.isfinite(a) & (a > 0)), "must be positive and finite")
    if p.shape[0] == 0:
        return jnp.zeros((0,), m.dtype)
    return soft_reduce(p, m, s, valid, kap, t, (p_mu, p_ls), k_chunk=waypoint_chunk(p.shape[0], m.shape[0]), what="variance")
