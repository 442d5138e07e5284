"""The soft-minimum risk of a waypoint and its closed-form gradient in the map's parameters.

With ``a_ik = ||mu_i - p_k|| - kappa sigma_i`` the AV@R of the signed distance from waypoint k to
obstacle Gaussian i (``sigma_i = exp(log_scale_i)``, the isotropic scale the renderer and the
Fisher diagonal use), the soft minimum

    alpha_k = -tau log sum_i exp(-a_ik / tau)

lies in ``[min_i a_ik - tau log n, min_i a_ik]`` and tends to the hard minimum as ``tau -> 0``.
Its gradient is the softmax weight ``s_ik = exp(-(a_ik - alpha_k) / tau)`` (which sums to 1 over
i) times the gradient of ``a_ik``:

    d alpha_k / d mu_i        = s_ik (mu_i - p_k) / ||mu_i - p_k||
    d alpha_k / d log_scale_i = -s_ik kappa sigma_i

and 0 for every other parameter (opacity, colors). A Gaussian whose center coincides with the
waypoint gets a zero mean gradient (the direction is undefined there; the hard risk's convention
picks no direction either). Every function here is chunked over waypoints (a fixed number of
(waypoint, Gaussian) pairs per step), so K x N is never materialized except by
:func:`raem_jax.risk.soft_risk_gradient`, the per-waypoint form for small problems and tests.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

from .._checks import pow2_ceil, pow2_floor
from ._search import _PAIR_BUDGET, row_chunks

__all__ = ["soft_pairs", "soft_reduce", "waypoint_chunk"]


def waypoint_chunk(k: int, n: int) -> int:
    """Waypoints per step so that a step holds about ``_PAIR_BUDGET`` (waypoint, Gaussian) pairs."""
    return max(1, min(pow2_ceil(k), pow2_floor(max(1, _PAIR_BUDGET // max(n, 1)))))


def soft_pairs(p, means, sigma, valid, kap, tau):
    """``(alpha (k,), s (k, n), u (k, n, 3))`` of the waypoints ``p`` (k, 3): the soft minimum, the
    softmax weights (0 off the obstacles) and the unit directions ``(mu_i - p_k) / ||mu_i - p_k||``."""
    d = means[None] - p[:, None]
    dist = jnp.sqrt(jnp.sum(d * d, -1))
    z = jnp.where(valid[None], -(dist - kap * sigma[None]) / tau, -jnp.inf)
    top = jnp.max(z, 1, keepdims=True)
    any_valid = jnp.isfinite(top)
    top = jnp.where(any_valid, top, 0.0)
    e = jnp.exp(z - top)
    total = jnp.sum(e, 1, keepdims=True)
    s = jnp.where(any_valid, e / jnp.where(any_valid, total, 1.0), 0.0)
    alpha = jnp.where(any_valid[:, 0], -tau * (top[:, 0] + jnp.log(jnp.where(any_valid[:, 0], total[:, 0], 1.0))), jnp.inf)
    u = jnp.where(dist[..., None] > 0, d / jnp.where(dist > 0, dist, 1.0)[..., None], 0.0)
    return alpha, s, u


@partial(jax.jit, static_argnames=("k_chunk", "what"))
def soft_reduce(p, means, sigma, valid, kap, tau, extra, *, k_chunk: int, what: str):
    """One pass over the waypoints in chunks of ``k_chunk``; ``what`` says what it returns:

    - ``"alpha"``: alpha_k (K,);
    - ``"sensitivity"``: ``(sum_k w_k (d alpha_k / d mu_i)^2 (N, 3), sum_k w_k (d alpha_k / d log_scale_i)^2 (N,))``
      with ``extra = w`` (K,);
    - ``"variance"``: ``V_k = sum_j g_kj^2 / P_j`` (K,) with ``extra = (P_means (N, 3), P_log_scales (N,))``.
    """
    k = p.shape[0]
    kc = row_chunks(p, k_chunk)
    ks = kap * sigma

    chunk = lambda pc: soft_pairs(pc, means, sigma, valid, kap, tau)  # noqa: E731

    if what == "alpha":
        return lax.map(lambda pc: chunk(pc)[0], kc).reshape(-1)[:k]
    if what == "variance":
        p_mu, p_ls = extra

        def var(pc):
            _, s, u = chunk(pc)
            s2 = s * s
            return jnp.sum(s2 * (jnp.sum(u * u / p_mu[None], -1) + (ks * ks / p_ls)[None]), 1)

        return lax.map(var, kc).reshape(-1)[:k]
    w = row_chunks(jnp.where(jnp.isfinite(extra), extra, 0.0), k_chunk)
    real = (jnp.arange(kc.shape[0] * k_chunk) < k).reshape(kc.shape[:2]).astype(p.dtype)  # row_chunks' padding: weight 0

    def sens(carry, xs):
        pc, wc, rc = xs
        _, s, u = chunk(pc)
        ws2 = (wc * rc)[:, None] * s * s
        return (carry[0] + jnp.einsum("kn,knd->nd", ws2, u * u), carry[1] + jnp.sum(ws2, 0) * ks * ks), None

    init = (jnp.zeros_like(means), jnp.zeros_like(sigma))
    return lax.scan(sens, init, (kc, w, real))[0]
