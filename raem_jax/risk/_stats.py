"""Signed-distance statistics (docs/method.md#risk, the paper's Lemma 1): kappa, covariance summaries, per-pair (mu, sigma).

For a waypoint p and a Gaussian x_i ~ N(mu_i, Sigma_i) the signed distance
``d(p, x_i) = <x_i - p, u>``, ``u = (mu_i - p) / ||mu_i - p||``, is normal with mean ``||mu_i - p||``
and variance ``u^T Sigma_i u`` (``sigma_i^2`` for isotropic Gaussians). Coincident points
(``mu_i = p`` exactly) use sigma_i, or the square root of the largest eigenvalue of Sigma_i.
Every pair is evaluated with the same floating-point operations in every code path: products that
feed a sum get ``+ zero`` (:func:`raem_jax._backend.rounding_zero`), so the pruned search and the
brute force agree bit for bit.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
from jax.scipy.special import ndtri
from jaxtyping import Array, Float

from .._backend import rounding_zero
from .._checks import Means, Spread, Waypoints, error_if, is_traced
from ._validate import as_dtype, check_finite, check_points, check_sigma, float_dtype, real_array

__all__ = ["cov_summary", "distance_stats", "eig_extremes", "gaussian_params", "kappa_of", "pair_avar", "pair_stats", "stats_at_index", "sym6"]


def kappa_of(e: Array) -> Array:
    """kappa_eps = phi(z) / eps, z = ndtri(eps), in log space (unchecked; see :func:`raem_jax.risk.kappa`)."""
    z = ndtri(e)
    return jnp.exp(-0.5 * z * z - jnp.log(e) - 0.5 * math.log(2.0 * math.pi))



def sym6(cov, xp=jnp) -> tuple:
    """The six entries (xx, yy, zz, xy, xz, yz) of the symmetrized covariances."""
    s = 0.5 * (cov + xp.swapaxes(cov, -1, -2))
    return s[:, 0, 0], s[:, 1, 1], s[:, 2, 2], s[:, 0, 1], s[:, 0, 2], s[:, 1, 2]


def eig_extremes(c6, xp=jnp) -> tuple:
    """Largest and smallest eigenvalue of symmetric 3x3 matrices (closed form; exact if diagonal)."""
    a, b, c, d, e, f = c6
    p1 = d * d + e * e + f * f
    q = (a + b + c) / 3
    p2 = (a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2 * p1
    p = xp.sqrt(p2 / 6)
    ps = xp.where(p > 0, p, xp.ones_like(p))
    ba, bb, bc, bd, be, bf = (a - q) / ps, (b - q) / ps, (c - q) / ps, d / ps, e / ps, f / ps
    det = ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be)
    r = xp.clip(det / 2, -1.0, 1.0)
    phi = xp.arccos(r) / 3
    big = q + 2 * p * xp.cos(phi)
    small = q + 2 * p * xp.cos(phi + 2 * math.pi / 3)
    diag = p1 == 0
    dmax = xp.maximum(xp.maximum(a, b), c)
    dmin = xp.minimum(xp.minimum(a, b), c)
    return xp.where(diag, dmax, big), xp.where(diag, dmin, small)


@jax.jit
def cov_summary(c):
    """Symmetrized entries, lambda_max, and whether any matrix is asymmetric / not PSD."""
    u = 100 * jnp.finfo(c.dtype).eps
    scale = jnp.max(jnp.abs(c), axis=(1, 2))
    asym = jnp.any(jnp.max(jnp.abs(c - jnp.swapaxes(c, 1, 2)), axis=(1, 2)) > u * scale)
    c6 = sym6(c)
    lmax, lmin = eig_extremes(c6)
    not_psd = jnp.any(lmin < -(u * jnp.abs(lmax) + jnp.finfo(c.dtype).tiny))
    return c6, jnp.maximum(lmax, 0), asym, not_psd


def gaussian_params(fn: str, name: str, x, dtype, n: int):
    """(False, (sigma,)) or (True, (xx, yy, zz, xy, xz, yz, lambda_max)), validated."""
    x = real_array(fn, name, x)
    shape_msg = f"{fn}: {name} must have shape ({n},) (sigmas) or ({n}, 3, 3) (covariances), got {tuple(x.shape)}"
    if x.ndim == 1:
        if x.shape != (n,):
            raise ValueError(shape_msg)
        return False, (as_dtype(check_sigma(fn, name, x), dtype),)
    if x.ndim != 3 or x.shape != (n, 3, 3):
        raise ValueError(shape_msg)
    x = check_finite(fn, name, x)
    c6, lmax, asym, not_psd = cov_summary(as_dtype(x, dtype))
    for bad, problem in ((asym, "must be symmetric"), (not_psd, "must be positive semi-definite")):
        msg = f"{fn}: {name} {problem}"
        if is_traced(bad):
            lmax = error_if(lmax, bad, msg)
        elif bool(bad):
            raise ValueError(msg)
    return True, (*c6, lmax)



def pair_stats(px, py, pz, gx, gy, gz, params, aniso: bool, zero):
    """(mu, sigma) of d(p, x_i) for broadcastable waypoint / Gaussian coordinate arrays.

    Every product that feeds a sum gets ``+ zero`` (a runtime 0): XLA contracts ``a * b + c``
    into a fused multiply-add wherever the two land in one fusion, which makes the last bit depend
    on fusion decisions; ``a * b + zero`` is rounded on its own even when contracted. So every
    pair is evaluated as NumPy would, in the order written, in every code path.
    """
    dx, dy, dz = gx - px, gy - py, gz - pz
    mu = jnp.sqrt(((dx * dx + zero) + (dy * dy + zero)) + (dz * dz + zero))
    if not aniso:
        return mu, jnp.broadcast_to(params[0], mu.shape)
    cxx, cyy, czz, cxy, cxz, cyz, lmax = params
    m = jnp.maximum(jnp.maximum(jnp.abs(dx), jnp.abs(dy)), jnp.abs(dz))
    coincident = m == 0
    ms = jnp.where(coincident, jnp.ones_like(m), m)
    vx, vy, vz = dx / ms, dy / ms, dz / ms
    vv = ((vx * vx + zero) + (vy * vy + zero)) + (vz * vz + zero)
    vv = jnp.where(coincident, jnp.ones_like(vv), vv)
    diag = ((cxx * vx * vx + zero) + (cyy * vy * vy + zero)) + (czz * vz * vz + zero)
    off = ((cxy * vx * vy + zero) + (cxz * vx * vz + zero)) + (cyz * vy * vz + zero)
    quad = diag + (2 * off + zero)
    var = jnp.where(coincident, jnp.broadcast_to(lmax, quad.shape), quad / vv)
    return mu, jnp.sqrt(jnp.maximum(var, 0))


def pair_avar(px, py, pz, gx, gy, gz, params, kap, aniso: bool, zero):
    """AV@R of every pair; isotropic ``params`` hold kappa * sigma_i, precomputed per Gaussian."""
    mu, s = pair_stats(px, py, pz, gx, gy, gz, params, aniso, zero)
    return mu - (kap * s + zero) if aniso else mu - s


def distance_stats(
    waypoints: Waypoints,
    means: Means,
    sigmas_or_covariances: Spread,
) -> tuple[Float[Array, "k n"], Float[Array, "k n"]]:
    """Mean ||mu_i - p_k|| and standard deviation of the signed distance d(p_k, x_i) (Lemma 1).

    Isotropic sigmas (N,) or covariances (N, 3, 3) (variance u^T Sigma u); coincident points use
    sigma_i, or sqrt(lambda_max(Sigma_i)). Materializes (K, N): use :func:`path_risk` for large
    problems.
    """
    fn = "distance_stats"
    dt = float_dtype(waypoints, means, sigmas_or_covariances)
    p = check_points(fn, "waypoints", waypoints)
    m = check_points(fn, "means", means)
    aniso, params = gaussian_params(fn, "sigmas_or_covariances", sigmas_or_covariances, dt, m.shape[0])
    return _distance_stats_jit(as_dtype(p, dt), as_dtype(m, dt), params, aniso)


@partial(jax.jit, static_argnums=(3,))
def _distance_stats_jit(p, m, params, aniso):
    params = tuple(q[None, :] for q in params)
    zero = rounding_zero(p)
    return pair_stats(p[:, 0:1], p[:, 1:2], p[:, 2:3], m[None, :, 0], m[None, :, 1], m[None, :, 2], params, aniso, zero)



def stats_at_index(
    waypoints: Waypoints,
    means: Means,
    sigmas_or_covariances: Spread,
    index: Array,
) -> tuple[Float[Array, " k"], Float[Array, " k"]]:
    """(mu_k, sigma_k) of d(p_k, x_i) for the one Gaussian ``i = index[k]`` per waypoint (-1: none).

    The same operations as the pruned search and :func:`distance_stats`; a waypoint whose index is
    -1 gets (+inf, 0). Inputs are assumed checked (as by :func:`raem_jax.risk.path_risk`).
    """
    dt = float_dtype(waypoints, means, sigmas_or_covariances)
    p, m, g = as_dtype(waypoints, dt), as_dtype(means, dt), as_dtype(sigmas_or_covariances, dt)
    safe = jnp.maximum(index, 0)
    sel = g[safe]
    aniso = g.ndim == 3
    if aniso:
        c6 = sym6(sel)
        lmax, _ = eig_extremes(c6)
        params = (*c6, jnp.maximum(lmax, 0))
    else:
        params = (sel,)
    q = m[safe]
    zero = rounding_zero(p)
    mu, sigma = pair_stats(p[:, 0], p[:, 1], p[:, 2], q[:, 0], q[:, 1], q[:, 2], params, aniso, zero)
    none = index < 0
    return jnp.where(none, jnp.inf, mu), jnp.where(none, jnp.zeros_like(sigma), sigma)
