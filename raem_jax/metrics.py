"""Evaluation metric (docs/method.md#evaluation): 2-Wasserstein distance between closest-distance distributions.

Per waypoint k the map gives ``N(mu_k, sigma_k^2)``, the distance to its AV@R-closest Gaussian
(:func:`closest_distance`), and the ground truth gives ``N(d_hat_k, sigma_hat^2)``. Between two 1D
normals ``W2 = sqrt((mu - mu_hat)^2 + (sigma - sigma_hat)^2)``.

Infinite distances (a waypoint with no obstacle Gaussian, or no obstacle surface) are handled
without NaN: equal means (both +inf) contribute 0, otherwise an infinite mean gives W2 = +inf.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Real

from ._checks import Means, NestedList, Numbers, ObstacleMask, Spread, Waypoints
from .gaussians import Gaussians
from .risk import EPS, map_arrays, path_risk
from .risk._stats import stats_at_index
from .risk._validate import as_dtype, check_mask, check_no_nan, check_sigma, float_dtype

__all__ = ["w2_normal", "closest_distance", "path_w2"]


def _w2(mu, sigma, mu_hat, sigma_hat):
    dm = jnp.where(mu == mu_hat, jnp.zeros_like(mu - mu_hat), mu - mu_hat)
    return jnp.hypot(dm, sigma - sigma_hat)


def w2_normal(mu: Numbers, sigma: Numbers, mu_hat: Numbers, sigma_hat: Numbers) -> Float[Array, "..."]:
    """W2(N(mu, sigma^2), N(mu_hat, sigma_hat^2)) = sqrt((mu - mu_hat)^2 + (sigma - sigma_hat)^2)."""
    fn = "w2_normal"
    dt = float_dtype(mu, sigma, mu_hat, sigma_hat)
    mu, mu_hat = check_no_nan(fn, "mu", mu), check_no_nan(fn, "mu_hat", mu_hat)
    sigma, sigma_hat = check_sigma(fn, "sigma", sigma), check_sigma(fn, "sigma_hat", sigma_hat)
    return _w2(*(as_dtype(x, dt) for x in (mu, sigma, mu_hat, sigma_hat)))


def closest_distance(
    waypoints: Waypoints,
    means: Gaussians | Means,
    sigmas_or_covariances: Spread | Float[ArrayLike, ""] | None = None,  # a scalar: eps, after a Gaussians
    eps: ArrayLike = EPS,
    *,
    obstacle_mask: ObstacleMask | None = None,
    method: str = "auto",
) -> tuple[Float[Array, " k"], Float[Array, " k"]]:
    """(mu_k, sigma_k) of d(p_k, x_i*) for the AV@R-closest Gaussian i* (docs/method.md#evaluation).

    ``means`` is a :class:`~raem_jax.gaussians.Gaussians` (its covariances when anisotropic) or
    the centers with ``sigmas_or_covariances``, as in :func:`raem_jax.risk.path_risk`.
    mu_k = ||mu_i* - p_k||; sigma_k its directional standard deviation. A waypoint with no
    obstacle Gaussian gets (+inf, 0); a Gaussians' inactive slots are never obstacles.
    """
    fn = "closest_distance"
    if isinstance(means, Gaussians):
        active = means.active_bool
        obstacle_mask = active if obstacle_mask is None else check_mask(fn, "obstacle_mask", obstacle_mask, active.shape[0]) & active
    means, sigmas_or_covariances, eps, _ = map_arrays(fn, means, sigmas_or_covariances, eps, None)
    _, index = path_risk(waypoints, means, sigmas_or_covariances, eps, obstacle_mask=obstacle_mask, method=method)
    return stats_at_index(np.asarray(waypoints) if isinstance(waypoints, (list, tuple)) else waypoints, means, sigmas_or_covariances, index)


def path_w2(
    mu: Real[ArrayLike, " k"] | NestedList,
    sigma: Real[ArrayLike, " k"] | NestedList,
    d_hat: Real[ArrayLike, " k"] | NestedList,
    sigma_hat: Real[ArrayLike, ""] | Real[ArrayLike, " k"] | NestedList = 1e-3,
) -> tuple[Float[Array, " k"], Float[Array, ""], Float[Array, ""]]:
    """W2 per waypoint, its mean over waypoints, and the joint sqrt(||mu - d_hat||^2 + ||sigma - sigma_hat||^2)."""
    fn = "path_w2"
    dt = float_dtype(mu, sigma, d_hat, sigma_hat)
    mu, d_hat = check_no_nan(fn, "mu", mu), check_no_nan(fn, "d_hat", d_hat)
    sigma, sigma_hat = check_sigma(fn, "sigma", sigma), check_sigma(fn, "sigma_hat", sigma_hat)
    mu, sigma, d_hat, sigma_hat = (as_dtype(x, dt) for x in (mu, sigma, d_hat, sigma_hat))
    if mu.ndim != 1 or sigma.shape != mu.shape or d_hat.shape != mu.shape:
        raise ValueError(f"path_w2: mu, sigma and d_hat must have the same shape (K,), got {mu.shape}, {sigma.shape}, {d_hat.shape}")
    if mu.shape[0] == 0:
        raise ValueError("path_w2: mu, sigma and d_hat are empty; the mean over waypoints needs at least one waypoint")
    if sigma_hat.ndim not in (0, 1) or (sigma_hat.ndim == 1 and sigma_hat.shape != mu.shape):
        raise ValueError(f"path_w2: sigma_hat must be a scalar or have shape {mu.shape}, got {sigma_hat.shape}")
    sigma_hat = jnp.broadcast_to(sigma_hat, mu.shape)
    per = _w2(mu, sigma, d_hat, sigma_hat)
    dm = jnp.where(mu == d_hat, jnp.zeros_like(mu), mu - d_hat)
    joint = jnp.hypot(jnp.linalg.norm(dm), jnp.linalg.norm(sigma - sigma_hat))
    return per, jnp.mean(per), joint
