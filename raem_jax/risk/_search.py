"""Exact pruned search for the per-waypoint minimum AV@R (docs/method.md#risk), and its brute-force twin.

The Gaussians are sorted once per call into Morton (Z-order) order and cut into fixed-size blocks;
each block keeps its bounding box and the largest ``kappa * sigma`` of its members (anisotropic:
``kappa * sqrt(lambda_max)``, a Gershgorin bound). ``dist(p, box) - max kappa sigma`` is a lower
bound on every member's AV@R, made safe against rounding by a relative slack of 64 ulps. Per
waypoint, rounds of a ``lax.while_loop`` evaluate exactly the ``candidate_blocks`` blocks with the
smallest bound not yet evaluated, until the smallest remaining bound is *strictly* greater than
the best AV@R found: no skipped Gaussian can then be lower or tie. Shapes are static, so it runs
under ``jit``; the loop ends after at most ``ceil(n_blocks / candidate_blocks)`` rounds, so it is
exact on every input and memory stays at O(chunk x n_blocks + chunk x candidate_blocks x
block_size), never O(K N). The Morton sort is :func:`raem_jax._backend.spatial_argsort` (NumPy when
eager on CPU); the order only affects speed, never the result.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Int

from .._backend import rounding_zero, spatial_argsort
from .._checks import is_traced, pow2_ceil, pow2_floor
from ._stats import kappa_of, pair_avar

__all__ = ["path_risk_jit", "plan", "row_chunks", "spatial_order"]

_SENTINEL = np.iinfo(np.int32).max
_PAIR_BUDGET = 1 << 20  # elements per chunk in the chunked evaluations
_AUTO_BRUTE_PAIRS = 1 << 20  # method="auto" uses brute force up to this many pairs


def _lexmin(a, i, axis):
    """Minimum of ``a`` along ``axis`` and the lowest ``i`` attaining it."""
    am = jnp.min(a, axis=axis)
    im = jnp.min(jnp.where(a == jnp.expand_dims(am, axis), i, _SENTINEL), axis=axis)
    return am, im


def _merge(a1, i1, a2, i2):
    take = (a2 < a1) | ((a2 == a1) & (i2 < i1))
    return jnp.where(take, a2, a1), jnp.where(take, i2, i1)


def row_chunks(x, rows: int):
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


@partial(jax.jit, static_argnames=("all_valid",))
def _morton_codes(m, valid, *, all_valid: bool = False):
    """30-bit Morton codes of the centers on a 1024^3 grid over their bounding box; invalid last.

    ``all_valid``: every center is valid, so the bounding box takes plain reductions (cheaper than
    masked ones on XLA's CPU backend); the codes are the same.
    """
    if all_valid:
        lo, hi = jnp.min(m, axis=0), jnp.max(m, axis=0)
    else:
        big = jnp.asarray(jnp.inf, m.dtype)
        lo = jnp.min(jnp.where(valid[:, None], m, big), axis=0)
        hi = jnp.max(jnp.where(valid[:, None], m, -big), axis=0)
    lo = jnp.where(jnp.isfinite(lo), lo, jnp.zeros_like(lo))
    ext = jnp.max(jnp.where(jnp.isfinite(hi), hi - lo, jnp.zeros_like(hi)))
    ext = jnp.where(ext > 0, ext, jnp.ones_like(ext))
    q = jnp.clip(jnp.floor((m - lo) / ext * 1024), 0, 1023).astype(jnp.uint32)
    code = _spread_bits(q[:, 0]) | (_spread_bits(q[:, 1]) << 1) | (_spread_bits(q[:, 2]) << 2)
    return jnp.where(valid, code, jnp.uint32(1 << 30))


def spatial_order(m, valid) -> Int[Array, " n"]:
    """Permutation into Morton order (:func:`raem_jax._backend.spatial_argsort`)."""
    all_valid = not is_traced(valid) and bool(jnp.all(valid))
    return spatial_argsort(_morton_codes(m, valid, all_valid=all_valid))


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
            a = pair_avar(p[:, 0:1], p[:, 1:2], p[:, 2:3], c[0], c[1], c[2], tuple(c[3:]), kap, aniso, zero)
            a = jnp.where(ii[None] == _SENTINEL, jnp.inf, a)
            return _merge(*carry, *_lexmin(a, jnp.broadcast_to(ii[None], a.shape), 1)), None

        init = (jnp.full((p.shape[0],), jnp.inf, m.dtype), jnp.full((p.shape[0],), _SENTINEL, jnp.int32))
        return lax.scan(step, init, (*cols, idx))[0]

    a, i = lax.map(per_chunk, row_chunks(q, k_chunk))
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
    # The padding slots of the last block repeat Gaussian 0 and are marked empty (index _SENTINEL).
    slot = jnp.concatenate([order, jnp.zeros((pad,), jnp.int32)]) if pad else order
    idx = jnp.where(valid[slot] & (jnp.arange(nb * block) < n), slot, _SENTINEL).reshape(nb, block)
    cols = [c[slot].reshape(nb, block) for c in (m[:, 0], m[:, 1], m[:, 2], *params)]
    radius = radius[slot].reshape(nb, block) if aniso else cols[3]
    ok = idx != _SENTINEL
    lo = [jnp.min(jnp.where(ok, c, inf), axis=1) for c in cols[:3]]
    hi = [jnp.max(jnp.where(ok, c, -inf), axis=1) for c in cols[:3]]
    rmax = jnp.max(jnp.where(ok, radius, 0), axis=1)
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
            a = pair_avar(px, py, pz, g[0], g[1], g[2], tuple(g[3:]), kap, aniso, zero)
            a = jnp.where(ii == _SENTINEL, inf, a).reshape(kc, -1)
            best_a, best_i = _merge(best_a, best_i, *_lexmin(a, ii.reshape(kc, -1), 1))
            lb = lb.at[rows, bi].set(inf)
            rest = jnp.min(lb, axis=1)
            pending = jnp.any((rest <= best_a) & (rest < inf))
            return best_a, best_i, lb, pending, rounds + 1

        init = (jnp.full((kc,), inf), jnp.full((kc,), _SENTINEL, jnp.int32), lb, jnp.asarray(True), jnp.asarray(0))
        best_a, best_i, _, _, _ = lax.while_loop(lambda s: s[3], body, init)
        return best_a, best_i

    a, i = lax.map(per_chunk, row_chunks(q, k_chunk))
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
def path_risk_jit(p, m, params, valid, e, radius, order, *, aniso, method, block, cand, k_chunk, n_chunk, samples):
    kap = kappa_of(e)
    zero = rounding_zero(p)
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


def plan(k: int, n: int, method: str, block_size: int | None, candidate_blocks: int):
    """Static chunk sizes: about 2^20 pair evaluations per step."""
    if method == "auto":
        method = "brute" if k * n <= _AUTO_BRUTE_PAIRS else "pruned"
    if method == "brute":
        n_chunk = min(pow2_ceil(n), 1 << 16)
        k_chunk = max(1, min(pow2_ceil(k), pow2_floor(_PAIR_BUDGET // n_chunk)))
        return method, 0, 0, k_chunk, n_chunk
    block = int(block_size) if block_size else int(min(1024, max(16, pow2_ceil(int(math.sqrt(n / 16))))))
    nb = -(-n // block)
    cand = min(int(candidate_blocks), nb)
    k_chunk = max(1, min(512, pow2_ceil(k), pow2_floor(_PAIR_BUDGET // max(nb, cand * block))))
    return method, block, cand, k_chunk, 0

