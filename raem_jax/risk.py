"""Risk of collision (SPEC 6) and risk-aware environment masking (SPEC 7).

For a waypoint p and a Gaussian x_i ~ N(mu_i, Sigma_i) the signed distance
``d(p, x_i) = <x_i - p, u>``, ``u = (mu_i - p) / ||mu_i - p||``, is normal with mean ``||mu_i - p||``
and variance ``u^T Sigma_i u`` (``sigma_i^2`` for isotropic Gaussians; Lemma 1 and its anisotropic
form). Its lower-tail AV@R at confidence level eps is ``mu - kappa_eps sigma`` with
``kappa_eps = phi(z) / eps``, ``z = Phi^{-1}(eps) = sqrt(2) erfinv(2 eps - 1)``; this equals the
paper's ``1 / (sqrt(2 pi) eps exp(iota^2))``. kappa is computed from ``ndtri`` in log space, which
stays accurate in float32 over the whole of (0, 1) (the erfinv form loses digits near eps = 1).

Choices the SPEC leaves open, made here:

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

Exact pruned search (:func:`path_risk`). The Gaussians are sorted once per call into Morton
(Z-order) order and cut into fixed-size blocks; each block keeps its bounding box and the largest
``kappa * sigma`` of its members (anisotropic: ``kappa * sqrt(lambda_max)``, a Gershgorin bound).
``dist(p, box) - max kappa sigma`` is a lower bound on every member's AV@R, made safe against
rounding by a relative slack of 64 ulps. Per waypoint, rounds of a ``lax.while_loop`` evaluate
exactly the ``candidate_blocks`` blocks with the smallest bound not yet evaluated, until the
smallest remaining bound is *strictly* greater than the best AV@R found: no skipped Gaussian can
then be lower or tie. Shapes are static, so it runs under ``jit``; the loop ends after at most
``ceil(n_blocks / candidate_blocks)`` rounds, so it is exact on every input and memory stays at
O(chunk x n_blocks + chunk x candidate_blocks x block_size), never O(K N). Called eagerly on CPU,
the Morton sort runs in NumPy (a few times faster than XLA's CPU sort); under ``jit`` it runs in
``jnp.argsort``. The order only affects speed, never the result.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.special import ndtri
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .gaussians import Gaussians

__all__ = [
    "kappa",
    "value_at_risk",
    "avar",
    "distance_stats",
    "path_risk",
    "obstacle_mask",
    "levelset_risk",
    "expected_distance",
    "masking_radius",
    "environment_mask",
]

_SENTINEL = np.iinfo(np.int32).max
_PAIR_BUDGET = 1 << 20  # elements per chunk in the chunked evaluations
_AUTO_BRUTE_PAIRS = 1 << 20  # method="auto" uses brute force up to this many pairs


# --------------------------------------------------------------------------- validation helpers


def _is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _check(fn: str, name: str, x, bad, problem: str):
    """Validate the raw input ``x``: ``bad(xp, a)`` flags bad entries (xp is numpy or jax.numpy).

    Concrete inputs are checked in NumPy, before any tracing, and raise ``ValueError``; traced
    inputs (inside a caller's jit) get an ``equinox.error_if`` runtime check.
    """
    msg = f"{fn}: {name} {problem}"
    if _is_tracer(x):
        return eqx.error_if(x, jnp.any(bad(jnp, x)), msg)
    if np.any(bad(np, np.asarray(x))):
        raise ValueError(msg)
    return x


def _float_dtype(*xs):
    dt = jnp.result_type(*xs)
    return dt if jnp.issubdtype(dt, jnp.floating) else jnp.result_type(float)


def _real(fn: str, name: str, x):
    """``x`` as an array (NumPy when concrete, so validation never traces), real-valued."""
    if not _is_tracer(x) and not isinstance(x, (np.ndarray, jax.Array)):
        x = np.asarray(x)
    dt = x.dtype
    if not (jnp.issubdtype(dt, jnp.floating) or jnp.issubdtype(dt, jnp.integer) or dt == bool):
        raise ValueError(f"{fn}: {name} must be real-valued, got dtype {dt}")
    return x


def _finite(fn, name, x):
    return _check(fn, name, _real(fn, name, x), lambda xp, a: ~xp.isfinite(a), "contains NaN or inf")


def _no_nan(fn, name, x):
    """A distance-like array: NaN and -inf are errors, +inf (no obstacle) is allowed."""
    return _check(fn, name, _real(fn, name, x), lambda xp, a: xp.isnan(a) | (a == -xp.inf), "contains NaN or -inf")


def _sigma(fn, name, x):
    x = _finite(fn, name, x)
    return _check(fn, name, x, lambda xp, a: a < 0, "must be non-negative (a standard deviation)")


def _eps(fn, eps):
    return _check(fn, "eps", _real(fn, "eps", eps), lambda xp, a: ~((a > 0) & (a < 1)), "must lie in the open interval (0, 1) (and not be NaN)")


def _scalar(fn, name, x):
    if np.ndim(x) != 0:
        raise ValueError(f"{fn}: {name} must be a scalar, got shape {tuple(np.shape(x))}")
    return x


def _points(fn: str, name: str, x, n: int | None = None):
    x = _real(fn, name, x)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{fn}: {name} must have shape (N, 3), got {tuple(x.shape)}")
    if n is not None and x.shape[0] != n:
        raise ValueError(f"{fn}: {name} must have {n} rows (one per Gaussian), got {x.shape[0]}")
    return _finite(fn, name, x)


def _mask(fn: str, name: str, mask, n: int):
    """A boolean (N,) mask (nonzero = True); None means all True."""
    if mask is None:
        return jnp.ones((n,), bool)
    m = _real(fn, name, mask)
    if m.shape != (n,):
        raise ValueError(f"{fn}: {name} must have shape ({n},) (one entry per Gaussian), got {tuple(m.shape)}")
    if m.dtype != bool:
        m = _check(fn, name, m, lambda xp, a: xp.isnan(a), "contains NaN")
    return jnp.asarray(m) != 0


def _arr(x, dtype) -> Array:
    return jnp.asarray(x).astype(dtype)


# --------------------------------------------------------------------------- elementwise risk


def _kappa(e: Array) -> Array:
    z = ndtri(e)
    return jnp.exp(-0.5 * z * z - jnp.log(e) - 0.5 * math.log(2.0 * math.pi))


def kappa(eps: ArrayLike = 0.1) -> Float[Array, "..."]:
    """AV@R multiplier kappa_eps = 1 / (sqrt(2 pi) eps exp(iota^2)), iota = erfinv(2 eps - 1)."""
    e = _eps("kappa", eps)
    return _kappa(_arr(e, _float_dtype(e)))


def _mu_sigma_eps(fn, mu, sigma, eps, *extra):
    dt = _float_dtype(mu, sigma, eps, *extra)
    mu = _no_nan(fn, "mu", mu)
    sigma = _sigma(fn, "sigma", sigma)
    e = _eps(fn, eps)
    return _arr(mu, dt), _arr(sigma, dt), _arr(e, dt), dt


def value_at_risk(mu: ArrayLike, sigma: ArrayLike, eps: ArrayLike = 0.1) -> Float[Array, "..."]:
    """Lower-tail VaR_eps(d) = mu + sqrt(2) sigma erfinv(2 eps - 1) of d ~ N(mu, sigma^2)."""
    mu, sigma, e, _ = _mu_sigma_eps("value_at_risk", mu, sigma, eps)
    return mu + sigma * ndtri(e)


def avar(mu: ArrayLike, sigma: ArrayLike, eps: ArrayLike = 0.1) -> Float[Array, "..."]:
    """AV@R_eps(d) = E[d | d < VaR_eps(d)] = mu - kappa_eps sigma of d ~ N(mu, sigma^2)."""
    mu, sigma, e, _ = _mu_sigma_eps("avar", mu, sigma, eps)
    return mu - _kappa(e) * sigma


def levelset_risk(mu: ArrayLike, sigma: ArrayLike, eps: ArrayLike = 0.1, d_s: ArrayLike = 0.5) -> Float[Array, "..."]:
    """Level-set risk A: 0 if a >= d_s, d_s / a - 1 if 0 < a < d_s, +inf if a <= 0 (a = AV@R)."""
    fn = "levelset_risk"
    ds = _check(fn, "d_s", _real(fn, "d_s", d_s), lambda xp, a: ~(xp.isfinite(a) & (a > 0)), "must be positive and finite")
    mu, sigma, e, dt = _mu_sigma_eps(fn, mu, sigma, eps, d_s)
    a = mu - _kappa(e) * sigma
    ds = _arr(ds, dt)
    safe = jnp.where(a > 0, a, jnp.ones_like(a))
    return jnp.where(a >= ds, jnp.zeros_like(a), jnp.where(a > 0, ds / safe - 1, jnp.full_like(a, jnp.inf)))


def expected_distance(mu: ArrayLike) -> Float[Array, "..."]:
    """Expected-value risk E[d] = ||mu_i - p|| (the E[d] ablation; the mean of the distance).

    The per-waypoint E[d] risk is ``path_risk(waypoints, means, jnp.zeros(n))``: AV@R with
    sigma = 0 is the mean.
    """
    mu = _no_nan("expected_distance", "mu", mu)
    return _arr(mu, _float_dtype(mu))


# --------------------------------------------------------------------------- covariance helpers


def _sym6(cov, xp=jnp) -> tuple:
    """The six entries (xx, yy, zz, xy, xz, yz) of the symmetrized covariances."""
    s = 0.5 * (cov + xp.swapaxes(cov, -1, -2))
    return s[:, 0, 0], s[:, 1, 1], s[:, 2, 2], s[:, 0, 1], s[:, 0, 2], s[:, 1, 2]


def _eig_extremes(c6, xp=jnp) -> tuple:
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
def _cov_summary(c):
    """Symmetrized entries, lambda_max, and whether any matrix is asymmetric / not PSD."""
    u = 100 * jnp.finfo(c.dtype).eps
    scale = jnp.max(jnp.abs(c), axis=(1, 2))
    asym = jnp.any(jnp.max(jnp.abs(c - jnp.swapaxes(c, 1, 2)), axis=(1, 2)) > u * scale)
    c6 = _sym6(c)
    lmax, lmin = _eig_extremes(c6)
    not_psd = jnp.any(lmin < -(u * jnp.abs(lmax) + jnp.finfo(c.dtype).tiny))
    return c6, jnp.maximum(lmax, 0), asym, not_psd


def _gaussian_params(fn: str, name: str, x, dtype, n: int):
    """(False, (sigma,)) or (True, (xx, yy, zz, xy, xz, yz, lambda_max)), validated."""
    x = _real(fn, name, x)
    shape_msg = f"{fn}: {name} must have shape ({n},) (sigmas) or ({n}, 3, 3) (covariances), got {tuple(x.shape)}"
    if x.ndim == 1:
        if x.shape != (n,):
            raise ValueError(shape_msg)
        return False, (_arr(_sigma(fn, name, x), dtype),)
    if x.ndim != 3 or x.shape != (n, 3, 3):
        raise ValueError(shape_msg)
    x = _finite(fn, name, x)
    c6, lmax, asym, not_psd = _cov_summary(_arr(x, dtype))
    for bad, problem in ((asym, "must be symmetric"), (not_psd, "must be positive semi-definite")):
        msg = f"{fn}: {name} {problem}"
        if _is_tracer(bad):
            lmax = eqx.error_if(lmax, bad, msg)
        elif bool(bad):
            raise ValueError(msg)
    return True, (*c6, lmax)


# --------------------------------------------------------------------------- pair statistics


def _runtime_zero(x) -> Array:
    """A 0 that the compiler cannot see is 0 (taken from the data ``x``, finite by validation)."""
    return jnp.minimum(jnp.abs(x.reshape(-1)[0]), 0)


def _pair_stats(px, py, pz, gx, gy, gz, params, aniso: bool, zero):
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


def _pair_avar(px, py, pz, gx, gy, gz, params, kap, aniso: bool, zero):
    """AV@R of every pair; isotropic ``params`` hold kappa * sigma_i, precomputed per Gaussian."""
    mu, s = _pair_stats(px, py, pz, gx, gy, gz, params, aniso, zero)
    return mu - (kap * s + zero) if aniso else mu - s


def distance_stats(
    waypoints: Float[ArrayLike, "k 3"],
    means: Float[ArrayLike, "n 3"],
    sigmas_or_covariances: Float[ArrayLike, " n"] | Float[ArrayLike, "n 3 3"],
) -> tuple[Float[Array, "k n"], Float[Array, "k n"]]:
    """Mean ||mu_i - p_k|| and standard deviation of the signed distance d(p_k, x_i) (Lemma 1).

    Isotropic sigmas (N,) or covariances (N, 3, 3) (variance u^T Sigma u); coincident points use
    sigma_i, or sqrt(lambda_max(Sigma_i)). Materializes (K, N): use :func:`path_risk` for large
    problems.
    """
    fn = "distance_stats"
    dt = _float_dtype(waypoints, means, sigmas_or_covariances)
    p = _points(fn, "waypoints", waypoints)
    m = _points(fn, "means", means)
    aniso, params = _gaussian_params(fn, "sigmas_or_covariances", sigmas_or_covariances, dt, m.shape[0])
    return _distance_stats_jit(_arr(p, dt), _arr(m, dt), params, aniso)


@partial(jax.jit, static_argnums=(3,))
def _distance_stats_jit(p, m, params, aniso):
    params = tuple(q[None, :] for q in params)
    zero = _runtime_zero(p)
    return _pair_stats(p[:, 0:1], p[:, 1:2], p[:, 2:3], m[None, :, 0], m[None, :, 1], m[None, :, 2], params, aniso, zero)


# --------------------------------------------------------------------------- path risk


def _lexmin(a, i, axis):
    """Minimum of ``a`` along ``axis`` and the lowest ``i`` attaining it."""
    am = jnp.min(a, axis=axis)
    im = jnp.min(jnp.where(a == jnp.expand_dims(am, axis), i, _SENTINEL), axis=axis)
    return am, im


def _merge(a1, i1, a2, i2):
    take = (a2 < a1) | ((a2 == a1) & (i2 < i1))
    return jnp.where(take, a2, a1), jnp.where(take, i2, i1)


def _pow2_floor(x: int) -> int:
    return 1 << (max(int(x), 1).bit_length() - 1)


def _pow2_ceil(x: int) -> int:
    return 1 << (max(int(x), 1) - 1).bit_length()


def _chunk_rows(x, rows: int):
    """Pad ``x`` along axis 0 (repeating row 0) to a multiple of ``rows`` and reshape to chunks."""
    k = x.shape[0]
    nc = -(-k // rows)
    pad = nc * rows - k
    if pad:
        x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])])
    return x.reshape((nc, rows) + x.shape[1:])


def _spread_bits(x):
    x = x.astype(jnp.uint32) & 0x3FF
    x = (x | (x << 16)) & 0x030000FF
    x = (x | (x << 8)) & 0x0300F00F
    x = (x | (x << 4)) & 0x030C30C3
    x = (x | (x << 2)) & 0x09249249
    return x


@jax.jit
def _morton_codes(m, valid):
    """30-bit Morton codes of the centers on a 1024^3 grid over their bounding box; invalid last."""
    big = jnp.asarray(jnp.inf, m.dtype)
    lo = jnp.min(jnp.where(valid[:, None], m, big), axis=0)
    hi = jnp.max(jnp.where(valid[:, None], m, -big), axis=0)
    lo = jnp.where(jnp.isfinite(lo), lo, jnp.zeros_like(lo))
    ext = jnp.max(jnp.where(jnp.isfinite(hi), hi - lo, jnp.zeros_like(hi)))
    ext = jnp.where(ext > 0, ext, jnp.ones_like(ext))
    q = jnp.clip(jnp.floor((m - lo) / ext * 1024), 0, 1023).astype(jnp.uint32)
    code = _spread_bits(q[:, 0]) | (_spread_bits(q[:, 1]) << 1) | (_spread_bits(q[:, 2]) << 2)
    return jnp.where(valid, code, jnp.uint32(1 << 30))


def _spatial_order(m, valid) -> Int[Array, " n"]:
    """Permutation into Morton order (NumPy's sort when eager on CPU: faster than XLA's)."""
    codes = _morton_codes(m, valid)
    if not _is_tracer(codes) and jax.default_backend() == "cpu":
        return jnp.asarray(np.argsort(np.asarray(codes)).astype(np.int32))
    return jnp.argsort(codes).astype(jnp.int32)


def _brute_force(q, m, params, valid, kap, zero, *, aniso: bool, k_chunk: int, n_chunk: int):
    """Exact (alpha, index) by a chunked double loop: lax.map over waypoints, scan over Gaussians."""
    n = m.shape[0]
    nc = -(-n // n_chunk)
    pad = nc * n_chunk - n
    idx = jnp.where(valid, jnp.arange(n, dtype=jnp.int32), _SENTINEL)
    cols = [m[:, 0], m[:, 1], m[:, 2], *params]
    if pad:
        cols = [jnp.concatenate([c, jnp.zeros((pad,), c.dtype)]) for c in cols]
        idx = jnp.concatenate([idx, jnp.full((pad,), _SENTINEL, jnp.int32)])
    cols = [c.reshape(nc, n_chunk) for c in cols]
    idx = idx.reshape(nc, n_chunk)

    def per_chunk(p):
        def step(carry, xs):
            *c, ii = xs
            c = [t[None] for t in c]
            a = _pair_avar(p[:, 0:1], p[:, 1:2], p[:, 2:3], c[0], c[1], c[2], tuple(c[3:]), kap, aniso, zero)
            a = jnp.where(ii[None] == _SENTINEL, jnp.inf, a)
            return _merge(*carry, *_lexmin(a, jnp.broadcast_to(ii[None], a.shape), 1)), None

        init = (jnp.full((p.shape[0],), jnp.inf, m.dtype), jnp.full((p.shape[0],), _SENTINEL, jnp.int32))
        return lax.scan(step, init, (*cols, idx))[0]

    a, i = lax.map(per_chunk, _chunk_rows(q, k_chunk))
    return a.reshape(-1)[: q.shape[0]], i.reshape(-1)[: q.shape[0]]


def _pruned(q, m, params, valid, kap, zero, order, *, aniso: bool, block: int, cand: int, k_chunk: int):
    """Exact (alpha, index) by block pruning (see the module docstring)."""
    n = m.shape[0]
    dt = m.dtype
    u = jnp.finfo(dt).eps
    inf = jnp.asarray(jnp.inf, dt)
    nb = -(-n // block)
    pad = nb * block - n
    if aniso:
        cxx, cyy, czz, cxy, cxz, cyz, lmax = params
        gersh = jnp.maximum(
            jnp.maximum(cxx + jnp.abs(cxy) + jnp.abs(cxz), cyy + jnp.abs(cxy) + jnp.abs(cyz)),
            czz + jnp.abs(cxz) + jnp.abs(cyz),
        )
        radius = kap * jnp.sqrt(jnp.maximum(gersh, lmax)) * (1 + 32 * u)
    else:
        radius = params[0]  # kappa * sigma, exactly as subtracted in _pair_avar
    idx = jnp.where(valid, jnp.arange(n, dtype=jnp.int32), _SENTINEL)[order]
    cols = [c[order] for c in (m[:, 0], m[:, 1], m[:, 2], *params)]
    radius = radius[order]
    if pad:
        cols = [jnp.concatenate([c, jnp.zeros((pad,), dt)]) for c in cols]
        radius = jnp.concatenate([radius, jnp.zeros((pad,), dt)])
        idx = jnp.concatenate([idx, jnp.full((pad,), _SENTINEL, jnp.int32)])
    cols = [c.reshape(nb, block) for c in cols]
    idx = idx.reshape(nb, block)
    ok = idx != _SENTINEL
    lo = [jnp.min(jnp.where(ok, c, inf), axis=1) for c in cols[:3]]
    hi = [jnp.max(jnp.where(ok, c, -inf), axis=1) for c in cols[:3]]
    rmax = jnp.max(jnp.where(ok, radius.reshape(nb, block), 0), axis=1)
    empty = ~jnp.any(ok, axis=1)

    def per_chunk(p):
        kc = p.shape[0]
        gap = []
        for j in range(3):
            pj = p[:, j : j + 1]
            gap.append(jnp.maximum(jnp.maximum(lo[j][None] - pj, pj - hi[j][None]), 0))
        db = jnp.sqrt(gap[0] * gap[0] + gap[1] * gap[1] + gap[2] * gap[2])
        lb = (db - rmax[None]) - 64 * u * (db + jnp.abs(rmax[None]))
        lb = jnp.where(empty[None], inf, lb)
        rows = jnp.arange(kc)[:, None]

        def body(state):
            best_a, best_i, lb, _, rounds = state
            _, bi = lax.top_k(-lb, cand)  # the blocks with the smallest bounds not yet evaluated
            g = [c[bi] for c in cols]  # (kc, cand, block)
            ii = idx[bi]
            px, py, pz = p[:, 0, None, None], p[:, 1, None, None], p[:, 2, None, None]
            a = _pair_avar(px, py, pz, g[0], g[1], g[2], tuple(g[3:]), kap, aniso, zero)
            a = jnp.where(ii == _SENTINEL, inf, a).reshape(kc, -1)
            best_a, best_i = _merge(best_a, best_i, *_lexmin(a, ii.reshape(kc, -1), 1))
            lb = lb.at[rows, bi].set(inf)
            rest = jnp.min(lb, axis=1)
            pending = jnp.any((rest <= best_a) & (rest < inf))
            return best_a, best_i, lb, pending, rounds + 1

        init = (jnp.full((kc,), inf), jnp.full((kc,), _SENTINEL, jnp.int32), lb, jnp.asarray(True), jnp.asarray(0))
        best_a, best_i, _, _, _ = lax.while_loop(lambda s: s[3], body, init)
        return best_a, best_i

    a, i = lax.map(per_chunk, _chunk_rows(q, k_chunk))
    return a.reshape(-1)[: q.shape[0]], i.reshape(-1)[: q.shape[0]]


def _segment_points(p, samples: int):
    """Waypoints followed by ``samples`` points inside each segment, and the (K, M) gather map."""
    k = p.shape[0]
    if samples == 0 or k < 2:
        return p, np.arange(k)[:, None]
    t = np.arange(1, samples + 1) / (samples + 1)
    seg = p[:-1, None, :] + jnp.asarray(t, p.dtype)[None, :, None] * (p[1:] - p[:-1])[:, None, :]
    q = jnp.concatenate([p, seg.reshape(-1, 3)])
    near_start = np.flatnonzero(t <= 0.5)  # attributed to the segment's first waypoint
    near_end = np.flatnonzero(t >= 0.5)  # and to its second
    gather = np.tile(np.arange(k)[:, None], (1, 1 + len(near_start) + len(near_end)))
    for w in range(k):
        cols = []
        if w < k - 1:
            cols += [k + w * samples + j for j in near_start]
        if w > 0:
            cols += [k + (w - 1) * samples + j for j in near_end]
        gather[w, 1 : 1 + len(cols)] = cols
    return q, gather


@partial(jax.jit, static_argnames=("aniso", "method", "block", "cand", "k_chunk", "n_chunk", "samples"))
def _path_risk_jit(p, m, params, valid, e, radius, order, *, aniso, method, block, cand, k_chunk, n_chunk, samples):
    kap = _kappa(e)
    zero = _runtime_zero(p)
    if not aniso:
        params = (kap * params[0],)
    q, gather = _segment_points(p, samples)
    if method == "brute":
        a, i = _brute_force(q, m, params, valid, kap, zero, aniso=aniso, k_chunk=k_chunk, n_chunk=n_chunk)
    else:
        a, i = _pruned(q, m, params, valid, kap, zero, order, aniso=aniso, block=block, cand=cand, k_chunk=k_chunk)
    if gather.shape[1] > 1:
        a, i = _lexmin(a[gather], i[gather], 1)
    none = i == _SENTINEL
    return jnp.where(none, jnp.inf, a - radius), jnp.where(none, -1, i).astype(jnp.int32)


def _plan(k: int, n: int, method: str, block_size: int | None, candidate_blocks: int):
    """Static chunk sizes: about 2^20 pair evaluations per step."""
    if method == "auto":
        method = "brute" if k * n <= _AUTO_BRUTE_PAIRS else "pruned"
    if method == "brute":
        n_chunk = min(_pow2_ceil(n), 1 << 16)
        k_chunk = max(1, min(_pow2_ceil(k), _pow2_floor(_PAIR_BUDGET // n_chunk)))
        return method, 0, 0, k_chunk, n_chunk
    block = int(block_size) if block_size else int(min(1024, max(16, _pow2_ceil(int(math.sqrt(n / 16))))))
    nb = -(-n // block)
    cand = min(int(candidate_blocks), nb)
    k_chunk = max(1, min(512, _pow2_ceil(k), _pow2_floor(_PAIR_BUDGET // max(nb, cand * block))))
    return method, block, cand, k_chunk, 0


def _opacity_filter(fn, valid, opacities, min_opacity, n, dt):
    mo = _check(fn, "min_opacity", _scalar(fn, "min_opacity", _real(fn, "min_opacity", min_opacity)), lambda xp, a: ~((a >= 0) & (a <= 1)), "must lie in [0, 1]")
    if opacities is None:
        if _is_tracer(mo) or float(mo) > 0:
            raise ValueError(f"{fn}: min_opacity > 0 needs opacities (one per Gaussian)")
        return valid
    op = _real(fn, "opacities", opacities)
    if op.shape != (n,):
        raise ValueError(f"{fn}: opacities must have shape ({n},), got {tuple(op.shape)}")
    op = _check(fn, "opacities", op, lambda xp, a: ~((a >= 0) & (a <= 1)), "must lie in [0, 1] (and not be NaN)")
    return valid & (_arr(op, dt) >= _arr(mo, dt))


def path_risk(
    waypoints: Float[ArrayLike, "k 3"],
    means: Float[ArrayLike, "n 3"],
    sigmas_or_covariances: Float[ArrayLike, " n"] | Float[ArrayLike, "n 3 3"],
    eps: ArrayLike = 0.1,
    *,
    obstacle_mask: Bool[ArrayLike, " n"] | None = None,
    robot_radius: ArrayLike = 0.0,
    opacities: Float[ArrayLike, " n"] | None = None,
    min_opacity: ArrayLike = 0.0,
    segment_samples: int = 0,
    method: Literal["auto", "pruned", "brute"] = "auto",
    block_size: int | None = None,
    candidate_blocks: int = 24,
) -> tuple[Float[Array, " k"], Int[Array, " k"]]:
    """Risk alpha_k = min_i AV@R_eps(d(p_k, x_i)) per waypoint and the index of that Gaussian.

    Gaussians where ``obstacle_mask`` is False, or (with ``min_opacity > 0``) whose ``opacities``
    are below ``min_opacity``, are skipped; with none left alpha_k = +inf and the index is -1.
    Ties go to the lowest index. ``robot_radius`` is subtracted from alpha; ``segment_samples``
    adds points inside each segment (module docstring). ``method`` "pruned" is the exact block
    search, "brute" the chunked double loop, "auto" brute force up to 2^20 pairs; ``block_size``
    and ``candidate_blocks`` tune the pruned search (speed only, never the result).
    """
    fn = "path_risk"
    if method not in ("auto", "pruned", "brute"):
        raise ValueError(f"{fn}: method must be 'auto', 'pruned' or 'brute', got {method!r}")
    for name, v, lo in (("segment_samples", segment_samples, 0), ("candidate_blocks", candidate_blocks, 1), ("block_size", block_size, 1)):
        if v is None and name == "block_size":
            continue
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
            raise ValueError(f"{fn}: {name} must be an int >= {lo}, got {v!r}")
    dt = _float_dtype(waypoints, means, sigmas_or_covariances)
    p = _points(fn, "waypoints", waypoints)
    m = _points(fn, "means", means)
    n = m.shape[0]
    aniso, params = _gaussian_params(fn, "sigmas_or_covariances", sigmas_or_covariances, dt, n)
    e = _scalar(fn, "eps", _eps(fn, eps))
    valid = _mask(fn, "obstacle_mask", obstacle_mask, n)
    r = _check(fn, "robot_radius", _scalar(fn, "robot_radius", _real(fn, "robot_radius", robot_radius)), lambda xp, a: ~(xp.isfinite(a) & (a >= 0)), "must be non-negative and finite")
    valid = _opacity_filter(fn, valid, opacities, min_opacity, n, dt)
    k = p.shape[0]
    if k == 0:
        return jnp.zeros((0,), dt), jnp.zeros((0,), jnp.int32)
    if n == 0:
        return jnp.full((k,), jnp.inf, dt), jnp.full((k,), -1, jnp.int32)
    q = k + (k - 1) * int(segment_samples)
    method, block, cand, k_chunk, n_chunk = _plan(q, n, method, block_size, int(candidate_blocks))
    p, m = _arr(p, dt), _arr(m, dt)
    order = _spatial_order(m, valid) if method == "pruned" else jnp.zeros((0,), jnp.int32)
    return _path_risk_jit(
        p, m, params, valid, _arr(e, dt), _arr(r, dt), order,
        aniso=aniso, method=method, block=block, cand=cand, k_chunk=k_chunk, n_chunk=n_chunk,
        samples=int(segment_samples),
    )  # fmt: skip


# --------------------------------------------------------------------------- masks


def obstacle_mask(
    gaussians_or_means: Gaussians | Float[ArrayLike, "n 3"],
    floor_height: ArrayLike | None,
    *,
    margin: ArrayLike = 0.05,
    min_opacity: ArrayLike = 0.0,
) -> Bool[Array, " n"]:
    """Obstacle Gaussians: active, center z > floor_height + margin, opacity >= min_opacity.

    ``floor_height=None`` turns the floor rule off. Given bare means (no opacities, all active),
    ``min_opacity`` must be 0.
    """
    fn = "obstacle_mask"
    if isinstance(gaussians_or_means, Gaussians):
        g = gaussians_or_means
        m = _points(fn, "gaussians.means", g.means)
        keep = g.active_bool
        keep = _opacity_filter(fn, keep, g.opacities, min_opacity, m.shape[0], g.dtype)
    else:
        m = _points(fn, "means", gaussians_or_means)
        keep = _opacity_filter(fn, jnp.ones((m.shape[0],), bool), None, min_opacity, m.shape[0], None)
    if floor_height is None:
        return keep
    dt = _float_dtype(m)
    fh = _finite(fn, "floor_height", _scalar(fn, "floor_height", _real(fn, "floor_height", floor_height)))
    mg = _finite(fn, "margin", _scalar(fn, "margin", _real(fn, "margin", margin)))
    mg = _check(fn, "margin", mg, lambda xp, a: a < 0, "must be non-negative")
    return keep & (_arr(m, dt)[:, 2] > _arr(fh, dt) + _arr(mg, dt))


def masking_radius(alpha: Float[ArrayLike, " k"], beta1: ArrayLike = 0.2, beta2: ArrayLike = 1.0) -> Float[Array, " k"]:
    """RaEM masking radius r_mask(k) = beta_1 exp(-beta_2 alpha_k); alpha_k = +inf gives 0.

    beta_1 > 0 and beta_2 >= 0 (beta_2 = 0 is the uniform radius beta_1).
    """
    fn = "masking_radius"
    dt = _float_dtype(alpha, beta1, beta2)
    a = _no_nan(fn, "alpha", alpha)
    b1 = _check(fn, "beta1", _real(fn, "beta1", beta1), lambda xp, x: ~(xp.isfinite(x) & (x > 0)), "must be positive and finite")
    b2 = _check(fn, "beta2", _real(fn, "beta2", beta2), lambda xp, x: ~(xp.isfinite(x) & (x >= 0)), "must be non-negative and finite")
    a, b1, b2 = _arr(a, dt), _arr(b1, dt), _arr(b2, dt)
    expo = jnp.where(b2 == 0, jnp.zeros_like(a * b2), -b2 * a)
    return b1 * jnp.exp(expo)


def environment_mask(
    waypoints: Float[ArrayLike, "k 3"],
    means: Float[ArrayLike, "n 3"],
    radii: Float[ArrayLike, " k"] | float,
    *,
    obstacle_mask: Bool[ArrayLike, " n"] | None = None,
) -> Bool[Array, " n"]:
    """Masked environment M(p) = {i : ||mu_i - p_k|| <= r_k for some k}, obstacle Gaussians only.

    ``radii`` is per waypoint (K,) or a scalar (the uniform-radius variant); +inf is allowed.
    Chunked over Gaussians (about 2^20 pairs per step).
    """
    fn = "environment_mask"
    dt = _float_dtype(waypoints, means, radii)
    p = _points(fn, "waypoints", waypoints)
    m = _points(fn, "means", means)
    k, n = p.shape[0], m.shape[0]
    r = _real(fn, "radii", radii)
    if r.ndim != 0 and r.shape != (k,):
        raise ValueError(f"{fn}: radii must be a scalar or have shape ({k},) (one per waypoint), got {tuple(r.shape)}")
    r = _check(fn, "radii", r, lambda xp, a: xp.isnan(a) | (a < 0), "must be non-negative (no NaN)")
    valid = _mask(fn, "obstacle_mask", obstacle_mask, n)
    if k == 0 or n == 0:
        return jnp.zeros((n,), bool)
    r = jnp.broadcast_to(_arr(r, dt), (k,))
    n_chunk = max(1, min(_pow2_ceil(n), _pow2_floor(_PAIR_BUDGET // k)))
    return _environment_mask_jit(_arr(p, dt), _arr(m, dt), r, valid, n_chunk=n_chunk)


@partial(jax.jit, static_argnames=("n_chunk",))
def _environment_mask_jit(p, m, r, valid, *, n_chunk):
    def per_chunk(mc):
        dx, dy, dz = mc[:, None, 0] - p[None, :, 0], mc[:, None, 1] - p[None, :, 1], mc[:, None, 2] - p[None, :, 2]
        return jnp.any(jnp.sqrt(dx * dx + dy * dy + dz * dz) <= r[None], axis=1)

    inside = lax.map(per_chunk, _chunk_rows(m, n_chunk)).reshape(-1)[: m.shape[0]]
    return inside & valid
