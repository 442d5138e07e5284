"""Evaluation metric (SPEC 9): 2-Wasserstein distance between closest-distance distributions.

Per waypoint k the map gives ``N(mu_k, sigma_k^2)``, the distance to its AV@R-closest Gaussian
(:func:`closest_distance`), and the ground truth gives ``N(d_hat_k, sigma_hat^2)``. Between two 1D
normals ``W2 = sqrt((mu - mu_hat)^2 + (sigma - sigma_hat)^2)``.

Infinite distances (a waypoint with no obstacle Gaussian, or no obstacle surface) are handled
without NaN: equal means (both +inf) contribute 0, otherwise an infinite mean gives W2 = +inf.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from . import risk as _risk
from .risk import _arr, _float_dtype, _no_nan, _sigma, path_risk

__all__ = ["w2_normal", "closest_distance", "path_w2"]


def _w2(mu, sigma, mu_hat, sigma_hat):
    dm = jnp.where(mu == mu_hat, jnp.zeros_like(mu - mu_hat), mu - mu_hat)
    return jnp.hypot(dm, sigma - sigma_hat)


def w2_normal(mu: ArrayLike, sigma: ArrayLike, mu_hat: ArrayLike, sigma_hat: ArrayLike) -> Float[Array, "..."]:
    """W2(N(mu, sigma^2), N(mu_hat, sigma_hat^2)) = sqrt((mu - mu_hat)^2 + (sigma - sigma_hat)^2)."""
    fn = "w2_normal"
    dt = _float_dtype(mu, sigma, mu_hat, sigma_hat)
    mu, mu_hat = _no_nan(fn, "mu", mu), _no_nan(fn, "mu_hat", mu_hat)
    sigma, sigma_hat = _sigma(fn, "sigma", sigma), _sigma(fn, "sigma_hat", sigma_hat)
    return _w2(*(_arr(x, dt) for x in (mu, sigma, mu_hat, sigma_hat)))


def closest_distance(
    waypoints: Float[ArrayLike, "k 3"],
    means: Float[ArrayLike, "n 3"],
    sigmas_or_covariances: Float[ArrayLike, " n"] | Float[ArrayLike, "n 3 3"],
    eps: ArrayLike = 0.1,
    *,
    obstacle_mask: Bool[ArrayLike, " n"] | None = None,
    method: str = "auto",
) -> tuple[Float[Array, " k"], Float[Array, " k"]]:
    """(mu_k, sigma_k) of d(p_k, x_i*) for the AV@R-closest Gaussian i* (SPEC 9).

    mu_k = ||mu_i* - p_k||; sigma_k its directional standard deviation. A waypoint with no
    obstacle Gaussian gets (+inf, 0).
    """
    _, index = path_risk(waypoints, means, sigmas_or_covariances, eps, obstacle_mask=obstacle_mask, method=method)
    dt = _float_dtype(waypoints, means, sigmas_or_covariances)
    p = _arr(waypoints, dt)
    m = _arr(means, dt)
    g = _arr(sigmas_or_covariances, dt)
    safe = jnp.maximum(index, 0)
    sel = g[safe]
    aniso = g.ndim == 3
    if aniso:
        c6 = _risk._sym6(sel)
        lmax, _ = _risk._eig_extremes(c6)
        params = (*c6, jnp.maximum(lmax, 0))
    else:
        params = (sel,)
    q = m[safe]
    zero = _risk._runtime_zero(p) if p.size else jnp.zeros((), dt)
    mu, sigma = _risk._pair_stats(p[:, 0], p[:, 1], p[:, 2], q[:, 0], q[:, 1], q[:, 2], params, aniso, zero)
    none = index < 0
    return jnp.where(none, jnp.inf, mu), jnp.where(none, jnp.zeros_like(sigma), sigma)


def path_w2(
    mu: Float[ArrayLike, " k"],
    sigma: Float[ArrayLike, " k"],
    d_hat: Float[ArrayLike, " k"],
    sigma_hat: ArrayLike = 1e-3,
) -> tuple[Float[Array, " k"], Float[Array, ""], Float[Array, ""]]:
    """W2 per waypoint, its mean over waypoints, and the joint sqrt(||mu - d_hat||^2 + ||sigma - sigma_hat||^2)."""
    fn = "path_w2"
    dt = _float_dtype(mu, sigma, d_hat, sigma_hat)
    mu, d_hat = _no_nan(fn, "mu", mu), _no_nan(fn, "d_hat", d_hat)
    sigma, sigma_hat = _sigma(fn, "sigma", sigma), _sigma(fn, "sigma_hat", sigma_hat)
    mu, sigma, d_hat, sigma_hat = (_arr(x, dt) for x in (mu, sigma, d_hat, sigma_hat))
    if mu.ndim != 1 or sigma.shape != mu.shape or d_hat.shape != mu.shape:
        raise ValueError(f"path_w2: mu, sigma and d_hat must have the same shape (K,), got {mu.shape}, {sigma.shape}, {d_hat.shape}")
    if sigma_hat.ndim not in (0, 1) or (sigma_hat.ndim == 1 and sigma_hat.shape != mu.shape):
        raise ValueError(f"path_w2: sigma_hat must be a scalar or have shape {mu.shape}, got {sigma_hat.shape}")
    sigma_hat = jnp.broadcast_to(sigma_hat, mu.shape)
    per = _w2(mu, sigma, d_hat, sigma_hat)
    dm = jnp.where(mu == d_hat, jnp.zeros_like(mu), mu - d_hat)
    joint = jnp.hypot(jnp.linalg.norm(dm), jnp.linalg.norm(sigma - sigma_hat))
    return per, jnp.mean(per), joint
