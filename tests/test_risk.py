"""Tests of raem_jax.risk against independent references (scipy, quadrature, Monte Carlo, loops)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import integrate
from scipy.spatial.transform import Rotation
from scipy.stats import norm

from raem_jax import risk
from raem_jax.gaussians import Gaussians

EPS_GRID = np.concatenate([[1e-4, 3e-4, 1e-3, 0.01, 0.05], np.linspace(0.1, 0.9, 9), [0.95, 0.99, 0.999, 0.9999]])
SIGMA_GRID = np.array([1e-8, 1e-6, 1e-4, 1e-2, 0.1, 1.0, 10.0])
# Stated tolerances, relative to the scale |mu| + sigma (|z| + kappa) of the result.
TOL = {np.float32: 4e-6, np.float64: 1e-11}


def _truncated_mean_std_normal(e: float) -> float:
    """E[Z | Z < Phi^-1(e)] by quadrature of z phi(z), independent of the closed form."""
    z = norm.ppf(e)
    f = lambda t: t * norm.pdf(t)  # noqa: E731
    if z <= 0:
        num = integrate.quad(f, -np.inf, z, epsabs=0, epsrel=1e-12, limit=200)[0]
    else:  # the whole integral is 0 (zero mean): integrate the upper tail, free of cancellation
        num = -integrate.quad(f, z, np.inf, epsabs=0, epsrel=1e-12, limit=200)[0]
    return num / norm.cdf(z)


def _random_spd(rng, n, scale=0.1):
    a = rng.normal(size=(n, 3, 3)) * scale
    return a @ np.swapaxes(a, 1, 2) + 1e-4 * np.eye(3)


# --------------------------------------------------------------------------- closed forms vs scipy


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_var_and_avar_match_scipy_and_quadrature(dtype):
    e = EPS_GRID.astype(dtype)[:, None]
    s = SIGMA_GRID.astype(dtype)[None, :]
    mu = dtype(0.7)
    e64 = e.astype(np.float64)  # the reference at the eps actually represented in dtype
    z = norm.ppf(e64)
    trunc = np.array([_truncated_mean_std_normal(float(x)) for x in e64[:, 0]])[:, None]
    var_ref = 0.7 + s.astype(np.float64) * z
    avar_ref = 0.7 + s.astype(np.float64) * trunc
    var = risk.value_at_risk(mu, s, e)
    av = risk.avar(mu, s, e)
    assert var.dtype == dtype and av.dtype == dtype
    scale = 0.7 + s.astype(np.float64) * (np.abs(z) + np.abs(trunc))
    np.testing.assert_array_less(np.abs(np.asarray(var, np.float64) - var_ref) / scale, TOL[dtype])
    np.testing.assert_array_less(np.abs(np.asarray(av, np.float64) - avar_ref) / scale, TOL[dtype])
    # kappa itself, relatively: kappa = -E[Z | Z < z]
    k = np.asarray(risk.kappa(e[:, 0]), np.float64)
    np.testing.assert_allclose(k, -trunc[:, 0], rtol=TOL[dtype], atol=0)


def test_kappa_matches_paper_erfinv_form():
    from scipy.special import erfinv

    e = EPS_GRID
    iota = erfinv(2 * e - 1)
    paper = 1.0 / (np.sqrt(2 * np.pi) * e * np.exp(iota**2))
    np.testing.assert_allclose(np.asarray(risk.kappa(e)), paper, rtol=1e-9)
    assert float(risk.kappa(0.1)) == pytest.approx(1.7549833193248685, rel=1e-12)


def test_elementwise_broadcasting_and_dtype():
    mu = np.ones((4, 1), np.float32)
    s = np.full((1, 3), 0.1, np.float32)
    out = risk.avar(mu, s, 0.1)
    assert out.shape == (4, 3) and out.dtype == np.float32
    assert risk.kappa(np.float32(0.2)).dtype == np.float32
    assert risk.value_at_risk(1.0, 0.5, np.array([0.1, 0.5])).shape == (2,)
    assert float(risk.avar(np.inf, 0.3)) == np.inf  # no obstacle stays infinitely far
    out = jax.jit(risk.avar)(jnp.ones(3, jnp.float32), jnp.full(3, 0.2, jnp.float32), 0.3)
    assert out.dtype == jnp.float32


def test_levelset_and_expected_distance():
    ds = 0.5
    sig = np.array([0.0, 0.1, 0.1, 0.2, 0.0, 0.05])
    mu = np.array([0.8, 0.7, 0.3, 0.2, 0.0, np.inf])
    a = mu - norm.pdf(norm.ppf(0.1)) / 0.1 * sig
    ref = np.where(a >= ds, 0.0, np.where(a > 0, ds / np.where(a > 0, a, 1) - 1, np.inf))
    out = np.asarray(risk.levelset_risk(mu, sig, 0.1, ds))
    np.testing.assert_allclose(out, ref, rtol=1e-12)
    assert out[0] == 0 and np.isinf(out[3]) and np.isinf(out[4]) and out[5] == 0 and 0 < out[2] < np.inf
    np.testing.assert_array_equal(np.asarray(risk.expected_distance(mu)), mu)
    assert risk.expected_distance(np.float32(2.0)).dtype == np.float32


# --------------------------------------------------------------------------- Monte Carlo


def _mc_tail_mean(d, e):
    """Empirical AV@R (mean of the lowest e-fraction) and its standard error."""
    n = d.size
    q = np.quantile(d, e)
    tail = np.minimum(d - q, 0.0)
    est = q + tail.mean() / e
    se = tail.std() / (e * math.sqrt(n))
    return est, se


@pytest.mark.parametrize("anisotropic", [False, True])
def test_lemma1_and_avar_monte_carlo(anisotropic):
    rng = np.random.default_rng(7)
    n = 2_000_000
    p = np.array([0.3, -0.2, 0.3])
    mu_i = np.array([1.1, 0.4, 0.9])
    if anisotropic:
        cov = _random_spd(rng, 1, 0.2)[0]
        x = rng.multivariate_normal(mu_i, cov, size=n)
        g = cov[None]
    else:
        sigma = 0.25
        x = mu_i + sigma * rng.normal(size=(n, 3))
        g = np.array([sigma])
    u = (mu_i - p) / np.linalg.norm(mu_i - p)
    d = (x - p) @ u
    mu, sg = risk.distance_stats(p[None], mu_i[None], g)
    mu, sg = float(mu[0, 0]), float(sg[0, 0])
    se_mean = d.std() / math.sqrt(n)
    se_std = d.std() / math.sqrt(2 * n)
    assert abs(d.mean() - mu) < 5 * se_mean
    assert abs(d.std() - sg) < 5 * se_std
    for e in (0.05, 0.1, 0.3):
        est, se = _mc_tail_mean(d, e)
        assert abs(est - float(risk.avar(mu, sg, e))) < 5 * se
        assert abs(np.quantile(d, e) - float(risk.value_at_risk(mu, sg, e))) < 5 * math.sqrt(e * (1 - e) / n) / norm.pdf(norm.ppf(e)) * sg


def test_distance_stats_shapes_coincident_rule_and_dtype():
    rng = np.random.default_rng(0)
    means = rng.normal(size=(7, 3))
    cov = _random_spd(rng, 7)
    p = np.concatenate([means[2:3], rng.normal(size=(2, 3))])  # waypoint 0 sits on Gaussian 2
    mu, sg = risk.distance_stats(p, means, cov)
    assert mu.shape == sg.shape == (3, 7)
    assert float(mu[0, 2]) == 0.0
    lmax = np.linalg.eigvalsh(cov[2])[-1]
    np.testing.assert_allclose(float(sg[0, 2]) ** 2, lmax, rtol=1e-10)
    # the rule is the limit along the top eigenvector, and the directional formula elsewhere
    w, v = np.linalg.eigh(cov[2])
    mu2, sg2 = risk.distance_stats(means[2:3] - 1e-9 * v[:, -1], means, cov)
    np.testing.assert_allclose(float(sg2[0, 2]) ** 2, lmax, rtol=1e-8)
    d = means[None] - p[1:, None]
    uu = d / np.linalg.norm(d, axis=-1, keepdims=True)
    ref = np.sqrt(np.einsum("kni,nij,knj->kn", uu, cov, uu))
    np.testing.assert_allclose(np.asarray(sg[1:]), ref, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(mu[1:]), np.linalg.norm(d, axis=-1), rtol=1e-14)
    sig = rng.uniform(0.01, 0.1, 7)
    mu3, sg3 = risk.distance_stats(p.astype(np.float32), means.astype(np.float32), sig.astype(np.float32))
    assert mu3.dtype == sg3.dtype == np.float32
    np.testing.assert_array_equal(np.asarray(sg3), np.broadcast_to(sig.astype(np.float32), (3, 7)))
    # isotropic covariance sigma^2 I gives the isotropic answer, coincident point included
    _, sg4 = risk.distance_stats(p, means, (sig**2)[:, None, None] * np.eye(3))
    np.testing.assert_allclose(np.asarray(sg4), np.broadcast_to(sig, (3, 7)), rtol=1e-14)


# --------------------------------------------------------------------------- path_risk vs brute force


def _loop_reference(waypoints, means, sigmas, kap, mask=None):
    """The brute-force double loop, in the input dtype, in the order the docstring states."""
    dt = means.dtype.type
    k, n = len(waypoints), len(means)
    alpha = np.full(k, np.inf, dt)
    index = np.full(k, -1, np.int64)
    ks = (dt(kap) * sigmas).astype(dt)
    for a in range(k):
        d = means - waypoints[a]
        dist = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
        av = dist - ks
        for i in range(n):  # the scalar loop decides the minimum and its tie-breaking
            if mask is not None and not mask[i]:
                continue
            if av[i] < alpha[a]:
                alpha[a], index[a] = av[i], i
    return alpha, index


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_path_risk_matches_double_loop_bit_for_bit(dtype):
    rng = np.random.default_rng(3)
    n, k = 3000, 40
    means = rng.uniform(0, 4, (n, 3)).astype(dtype)
    sig = rng.uniform(0.01, 0.1, n).astype(dtype)
    wp = rng.uniform(0, 4, (k, 3)).astype(dtype)
    mask = rng.uniform(size=n) > 0.3
    kap = np.asarray(risk.kappa(dtype(0.1)))
    ref_a, ref_i = _loop_reference(wp, means, sig, kap, mask)
    for kw in (dict(method="brute"), dict(method="pruned"), dict(method="pruned", block_size=16, candidate_blocks=1)):
        a, i = risk.path_risk(wp, means, sig, 0.1, obstacle_mask=mask, **kw)
        assert a.dtype == dtype and i.dtype == jnp.int32
        np.testing.assert_array_equal(np.asarray(a), ref_a)
        np.testing.assert_array_equal(np.asarray(i), ref_i)


@pytest.mark.parametrize("anisotropic", [False, True])
def test_pruned_equals_brute_force_on_clustered_scenes(anisotropic):
    """Clusters, far waypoints, huge and zero sigmas, masks: pruned == brute, bit for bit."""
    rng = np.random.default_rng(11)
    n = 4000
    centers = rng.uniform(-5, 5, (8, 3))
    means = (centers[rng.integers(0, 8, n)] + 0.3 * rng.normal(size=(n, 3))).astype(np.float32)
    if anisotropic:
        g = _random_spd(rng, n, 0.05).astype(np.float32)
        g[:10] *= 400.0  # a few very wide Gaussians
    else:
        g = rng.uniform(0.0, 0.1, n).astype(np.float32)
        g[:10] = 3.0
        g[10:20] = 0.0
    wp = np.concatenate([rng.uniform(-6, 6, (50, 3)), rng.uniform(-60, 60, (10, 3)), means[100:105]]).astype(np.float32)
    mask = rng.uniform(size=n) > 0.2
    a0, i0 = risk.path_risk(wp, means, g, 0.1, obstacle_mask=mask, method="brute")
    for bs, c in ((None, 24), (32, 1), (8, 3)):
        a, i = risk.path_risk(wp, means, g, 0.1, obstacle_mask=mask, method="pruned", block_size=bs, candidate_blocks=c)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(a0))
        np.testing.assert_array_equal(np.asarray(i), np.asarray(i0))
    # against an independent float64 evaluation (direction normalized the plain way)
    d = means[None].astype(np.float64) - wp[:, None].astype(np.float64)
    dist = np.linalg.norm(d, axis=-1)
    if anisotropic:
        u = d / np.where(dist > 0, dist, 1)[..., None]
        s = np.sqrt(np.einsum("kni,nij,knj->kn", u, g.astype(np.float64), u))
        lmax = np.linalg.eigvalsh(g.astype(np.float64))[:, -1]
        s = np.where(dist > 0, s, np.sqrt(lmax)[None])
    else:
        s = np.broadcast_to(g.astype(np.float64), dist.shape)
    av = np.where(mask[None], dist - float(risk.kappa(0.1)) * s, np.inf)
    best = av.min(1)
    np.testing.assert_allclose(np.asarray(a0, np.float64), best, rtol=2e-6, atol=2e-6)
    chosen = av[np.arange(len(wp)), np.asarray(i0)]
    np.testing.assert_allclose(chosen, best, rtol=2e-6, atol=2e-6)  # the index attains the minimum


def test_path_risk_ties_go_to_lowest_index():
    """Exact ties (dyadic coordinates: every operation is exact), spread over many blocks."""
    rng = np.random.default_rng(5)
    base = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    far = rng.integers(4, 40, (600, 3)) * 0.25
    means = np.concatenate([far, base, far[:50], base, base]).astype(np.float32)
    perm = rng.permutation(len(means))
    means = means[perm]
    sig = np.full(len(means), 0.125, np.float32)
    wp = np.zeros((3, 3), np.float32)
    wp[1] = [0.0, 0.0, 0.0]
    wp[2] = [10.0, 10.0, 10.0]
    d = np.linalg.norm(means.astype(np.float64) - wp[:, None], axis=-1)
    av = d - np.float64(np.float32(risk.kappa(np.float32(0.1))) * np.float32(0.125))
    expect = np.array([np.flatnonzero(row == row.min()).min() for row in av])
    assert (av[0] == av[0].min()).sum() == 15  # fifteen exact ties for waypoint 0
    for kw in (dict(method="brute"), dict(method="pruned", block_size=4, candidate_blocks=2), dict(method="pruned", block_size=16, candidate_blocks=1)):
        a, i = risk.path_risk(wp, means, sig, **kw)
        np.testing.assert_array_equal(np.asarray(i), expect)
    # masking the winner moves the choice to the next lowest tied index
    mask = np.ones(len(means), bool)
    mask[expect[0]] = False
    _, i = risk.path_risk(wp, means, sig, obstacle_mask=mask, method="pruned", block_size=4, candidate_blocks=2)
    ties = np.flatnonzero(av[0] == av[0].min())
    assert int(i[0]) == ties[1]


def test_path_risk_no_obstacles_and_empty_inputs():
    rng = np.random.default_rng(0)
    means = rng.normal(size=(50, 3))
    sig = np.full(50, 0.1)
    wp = rng.normal(size=(4, 3))
    for method in ("brute", "pruned"):
        a, i = risk.path_risk(wp, means, sig, obstacle_mask=np.zeros(50, bool), method=method)
        assert np.all(np.isinf(np.asarray(a))) and np.all(np.asarray(a) > 0)
        np.testing.assert_array_equal(np.asarray(i), -1)
    a, i = risk.path_risk(wp, np.zeros((0, 3)), np.zeros(0))
    assert a.shape == (4,) and np.all(np.isinf(np.asarray(a))) and np.all(np.asarray(i) == -1)
    a, i = risk.path_risk(np.zeros((0, 3)), means, sig)
    assert a.shape == i.shape == (0,)
    # float 0/1 masks (as Gaussians.mask stores them) are accepted
    a1, i1 = risk.path_risk(wp, means, sig, obstacle_mask=(np.arange(50) % 2).astype(np.float64))
    a2, i2 = risk.path_risk(wp, means, sig, obstacle_mask=np.arange(50) % 2 == 1)
    np.testing.assert_array_equal(np.asarray(i1), np.asarray(i2))


def test_path_risk_options():
    rng = np.random.default_rng(1)
    n = 400
    means = rng.uniform(0, 3, (n, 3))
    sig = rng.uniform(0.01, 0.1, n)
    opac = rng.uniform(0, 1, n)
    wp = np.stack([np.linspace(0, 3, 6), np.full(6, 1.5), np.full(6, 0.3)], 1)
    a0, i0 = risk.path_risk(wp, means, sig)
    # robot radius: subtracted from alpha, same Gaussian
    a, i = risk.path_risk(wp, means, sig, robot_radius=0.2)
    np.testing.assert_allclose(np.asarray(a), np.asarray(a0) - 0.2, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(i), np.asarray(i0))
    # minimum opacity: the same as masking the faint ones out
    a, i = risk.path_risk(wp, means, sig, opacities=opac, min_opacity=0.5, method="pruned", block_size=16)
    a2, i2 = risk.path_risk(wp, means, sig, obstacle_mask=opac >= 0.5, method="brute")
    np.testing.assert_array_equal(np.asarray(a), np.asarray(a2))
    np.testing.assert_array_equal(np.asarray(i), np.asarray(i2))
    # segment samples: waypoint k covers the half-segments on either side (midpoint to both)
    s = 3
    a, i = risk.path_risk(wp, means, sig, segment_samples=s)
    t = np.arange(1, s + 1) / (s + 1)
    ref_a = []
    for k in range(len(wp)):
        pts = [wp[k]]
        if k + 1 < len(wp):
            pts += [wp[k] + tt * (wp[k + 1] - wp[k]) for tt in t if tt <= 0.5]
        if k > 0:
            pts += [wp[k - 1] + tt * (wp[k] - wp[k - 1]) for tt in t if tt >= 0.5]
        ra, _ = risk.path_risk(np.array(pts), means, sig, method="brute")
        ref_a.append(np.min(np.asarray(ra)))
    np.testing.assert_array_equal(np.asarray(a), np.array(ref_a))
    assert np.all(np.asarray(a) <= np.asarray(a0))
    mu, sg = risk.distance_stats(wp, means, sig)  # the index is consistent with alpha (no samples)
    np.testing.assert_array_equal(np.asarray(risk.avar(mu, sg))[np.arange(6), np.asarray(i0)], np.asarray(a0))


def test_path_risk_under_jit_and_dtypes():
    rng = np.random.default_rng(2)
    means = rng.uniform(0, 2, (2000, 3))
    sig = rng.uniform(0.01, 0.1, 2000)
    wp = rng.uniform(0, 2, (700, 3))
    for dt in (np.float32, np.float64):
        args = (wp.astype(dt), means.astype(dt), sig.astype(dt))
        a, i = risk.path_risk(*args, method="pruned")
        f = jax.jit(lambda w, m, s, e: risk.path_risk(w, m, s, e, method="pruned"))
        aj, ij = f(*args, dt(0.1))
        assert a.dtype == aj.dtype == dt
        np.testing.assert_array_equal(np.asarray(aj), np.asarray(a))  # jnp.argsort inside jit
        np.testing.assert_array_equal(np.asarray(ij), np.asarray(i))
    ab, ib = risk.path_risk(*args)  # auto: 1.4e6 pairs > 2^20 takes the pruned path
    np.testing.assert_array_equal(np.asarray(ib), np.asarray(i))


def test_path_risk_memory_is_bounded():
    """K = 1e3 by N = 1e6 compiles to a program whose buffers are far below one K x N array."""
    k, n = 1000, 1_000_000
    f32 = jnp.float32
    plan = risk._search.plan(k, n, "pruned", None, 24)
    spec = jax.ShapeDtypeStruct
    lowered = risk._search.path_risk_jit.lower(
        spec((k, 3), f32), spec((n, 3), f32), (spec((n,), f32),), spec((n,), jnp.bool_), spec((), f32),
        spec((), f32), spec((n,), jnp.int32),
        aniso=False, method="pruned", block=plan[1], cand=plan[2], k_chunk=plan[3], n_chunk=0, samples=0,
    )  # fmt: skip
    mem = lowered.compile().memory_analysis()
    kxn_bytes = k * n * 4
    assert mem.temp_size_in_bytes < kxn_bytes / 20, mem
    text = lowered.as_text()
    assert f"{k}x{n}" not in text and f"{n}x{k}" not in text


# --------------------------------------------------------------------------- masks


def test_obstacle_mask():
    rng = np.random.default_rng(4)
    means = rng.uniform(-0.2, 1.0, (300, 3))
    op = rng.uniform(0.01, 0.99, 300)
    g = Gaussians.create(means, 0.05, op).with_capacity(512)
    m = np.asarray(risk.obstacle_mask(g, 0.1))
    ref = np.zeros(512, bool)
    ref[:300] = means[:, 2] > 0.15
    np.testing.assert_array_equal(m, ref)
    m = np.asarray(risk.obstacle_mask(g, 0.1, margin=0.0, min_opacity=0.5))
    ref[:300] = (means[:, 2] > 0.1) & (np.asarray(g.opacities)[:300] >= 0.5)
    np.testing.assert_array_equal(m, ref)
    np.testing.assert_array_equal(np.asarray(risk.obstacle_mask(g, None)), np.arange(512) < 300)
    np.testing.assert_array_equal(np.asarray(risk.obstacle_mask(means, 0.0)), means[:, 2] > 0.05)
    # exactly at floor + margin is floor
    assert not bool(risk.obstacle_mask(np.array([[0.0, 0.0, 0.25]]), 0.125, margin=0.125)[0])
    with pytest.raises(ValueError, match="min_opacity"):
        risk.obstacle_mask(means, 0.0, min_opacity=0.1)


def test_masking_radius():
    alpha = np.array([-0.5, 0.0, 0.1, 0.17, 1.0, np.inf])
    np.testing.assert_allclose(np.asarray(risk.masking_radius(alpha)), 0.2 * np.exp(-alpha), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(risk.masking_radius(alpha, 2.0, 0.5)), 2.0 * np.exp(-0.5 * alpha), rtol=1e-15)
    np.testing.assert_array_equal(np.asarray(risk.masking_radius(alpha, 1.5, 0.0)), np.full(6, 1.5))
    assert risk.masking_radius(np.float32(0.3)).dtype == np.float32


def test_environment_mask_vs_brute_force():
    rng = np.random.default_rng(6)
    n, k = 5000, 12
    means = rng.uniform(0, 3, (n, 3))
    wp = rng.uniform(0, 3, (k, 3))
    radii = rng.uniform(0.0, 0.4, k)
    obst = rng.uniform(size=n) > 0.25
    d = np.linalg.norm(means[:, None] - wp[None], axis=-1)
    ref = np.any(d <= radii[None], axis=1) & obst
    out = risk.environment_mask(wp, means, radii, obstacle_mask=obst)
    assert out.dtype == jnp.bool_ and out.shape == (n,)
    np.testing.assert_array_equal(np.asarray(out), ref)
    ref = np.any(d <= 0.3, axis=1)
    np.testing.assert_array_equal(np.asarray(risk.environment_mask(wp, means, 0.3)), ref)
    np.testing.assert_array_equal(np.asarray(risk.environment_mask(wp.astype(np.float32), means.astype(np.float32), 0.3)), ref)
    # the ball is closed; radius 0 keeps a coincident center; +inf keeps everything
    m2 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    np.testing.assert_array_equal(np.asarray(risk.environment_mask(np.zeros((1, 3)), m2, 1.0)), [True, True, False])
    np.testing.assert_array_equal(np.asarray(risk.environment_mask(np.zeros((1, 3)), m2, 0.0)), [False, True, False])
    np.testing.assert_array_equal(np.asarray(risk.environment_mask(np.zeros((1, 3)), m2, np.inf)), [True, True, True])
    assert not np.any(np.asarray(risk.environment_mask(np.zeros((0, 3)), m2, 1.0)))


def test_raem_pipeline_default_mask_nonempty_only_near_obstacles():
    """docs/method.md#raem-mask: with beta1 = 0.2 the mask holds Gaussians only where alpha_k < about 0.17 m."""
    means = np.array([[0.0, 0.1, 0.3], [5.0, 1.0, 0.3], [5.0, -1.0, 0.3]])
    sig = np.array([0.01, 0.01, 0.01])
    wp = np.array([[0.0, 0.0, 0.3], [5.0, 0.0, 0.3]])
    alpha, idx = risk.path_risk(wp, means, sig)
    r = risk.masking_radius(alpha)
    np.testing.assert_array_equal(np.asarray(idx), [0, 1])
    np.testing.assert_array_equal(np.asarray(risk.environment_mask(wp, means, r)), [True, False, False])


# --------------------------------------------------------------------------- hypothesis properties

_f = st.floats(0.0, 50.0, allow_nan=False, allow_subnormal=False)  # XLA's CPU backend flushes subnormals to 0
_s = st.floats(1e-6, 10.0, allow_nan=False)
_e = st.floats(1e-4, 0.9999, allow_nan=False)
_settings = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
_avar_jit = jax.jit(lambda m, s, e: (risk.avar(m, s, e), risk.value_at_risk(m, s, e)))


@_settings
@given(st.lists(st.tuples(_f, _s, _e), min_size=8, max_size=8))
def test_property_avar_below_var_and_mean(rows):
    mu, s, e = (np.array(c) for c in zip(*rows))
    av, var = (np.asarray(x) for x in _avar_jit(mu, s, e))
    slack = 1e-12 * (np.abs(mu) + 10 * s)
    assert np.all(av <= var + slack)
    assert np.all(av <= mu + slack)
    z = norm.ppf(e)
    clear = np.abs(z) * s > 1e-9 * (np.abs(mu) + 1)  # where VaR differs from the mean in float64
    assert np.all((var <= mu)[clear] == (e <= 0.5)[clear])
    assert np.all(var[e <= 0.5] <= mu[e <= 0.5])
    assert np.all(var[e >= 0.5] >= mu[e >= 0.5])


@_settings
@given(_f, _s, _s, _e, _e)
def test_property_avar_monotone(mu, s1, s2, e1, e2):
    (s1, s2), (e1, e2) = sorted([s1, s2]), sorted([e1, e2])
    mu_a = np.full(2, mu)
    av, _ = _avar_jit(mu_a, np.array([s1, s1]), np.array([e1, e2]))
    av = np.asarray(av)
    tol = 1e-12 * (mu + 10 * s1)
    assert av[0] <= av[1] + tol  # increasing in eps
    av, _ = _avar_jit(mu_a, np.array([s1, s2]), np.array([e1, e1]))
    av = np.asarray(av)
    assert av[0] + tol >= av[1]  # decreasing in sigma


_K, _N = 4, 24
_risk_jit = jax.jit(lambda w, m, c: risk.path_risk(w, m, c, 0.1, method="pruned", block_size=4, candidate_blocks=2))


@_settings
@given(st.integers(0, 2**31 - 1), st.floats(-100, 100), st.booleans())
def test_property_invariant_under_rigid_motion(seed, shift, anisotropic):
    rng = np.random.default_rng(seed)
    wp = rng.uniform(-2, 2, (_K, 3))
    means = rng.uniform(-2, 2, (_N, 3))
    cov = _random_spd(rng, _N, 0.1) if anisotropic else (rng.uniform(0.01, 0.2, _N) ** 2)[:, None, None] * np.eye(3)
    rot = Rotation.random(random_state=rng).as_matrix()
    t = np.array([shift, -0.5 * shift, 2.0])
    a0, i0 = (np.asarray(x) for x in _risk_jit(wp, means, cov))
    a1, i1 = (np.asarray(x) for x in _risk_jit(wp @ rot.T + t, means @ rot.T + t, rot @ cov @ rot.T))
    np.testing.assert_allclose(a1, a0, rtol=0, atol=1e-11 * (1 + abs(shift)))
    # the same Gaussian, unless another is within rounding of it
    mu, sg = risk.distance_stats(wp, means, cov)
    av = np.asarray(risk.avar(mu, sg))
    for k in range(_K):
        assert i1[k] == i0[k] or abs(av[k, i1[k]] - av[k, i0[k]]) < 1e-10 * (1 + abs(shift))


# --------------------------------------------------------------------------- bad input

_M = np.zeros((5, 3))
_S = np.full(5, 0.1)
_W = np.ones((2, 3))
_bad_cov = np.tile(np.eye(3), (5, 1, 1))


def _with(a, idx, v):
    a = np.array(a, dtype=float)
    a[idx] = v
    return a


def _own(name, call):
    """A wrong shape or option that the annotations state too: under jaxtyping's pytest option its
    ``TypeCheckError`` would come first, so the case runs with those checks off (``own_checks``)."""
    return pytest.param(name, call, marks=pytest.mark.own_checks)


def _case_id(i, case):
    name = getattr(case, "values", case)[0]  # a (name, call) tuple or a pytest.param
    return f"{i}-{name.split('.')[0]}"


_BAD = [
    ("eps", lambda: risk.avar(1.0, 0.1, 0.0)),
    ("eps", lambda: risk.avar(1.0, 0.1, 1.0)),
    ("eps", lambda: risk.value_at_risk(1.0, 0.1, np.nan)),
    ("eps", lambda: risk.kappa(-0.1)),
    ("eps", lambda: risk.levelset_risk(1.0, 0.1, 1.5)),
    ("eps", lambda: risk.path_risk(_W, _M, _S, 1.0)),
    ("eps", lambda: risk.path_risk(_W, _M, _S, np.array([0.1, 0.2]))),
    ("sigma", lambda: risk.avar(1.0, -0.1)),
    ("sigma", lambda: risk.avar(1.0, np.inf)),
    ("mu", lambda: risk.avar(np.nan, 0.1)),
    ("mu", lambda: risk.value_at_risk(-np.inf, 0.1)),
    ("mu", lambda: risk.expected_distance([1.0, np.nan])),
    ("d_s", lambda: risk.levelset_risk(1.0, 0.1, 0.1, 0.0)),
    ("waypoints", lambda: risk.path_risk(_with(_W, (0, 1), np.nan), _M, _S)),
    ("waypoints", lambda: risk.path_risk(_with(_W, (1, 2), np.inf), _M, _S)),
    _own("waypoints", lambda: risk.path_risk(np.ones((2, 2)), _M, _S)),
    ("means", lambda: risk.path_risk(_W, _with(_M, (3, 0), np.nan), _S)),
    _own("means", lambda: risk.distance_stats(_W, np.ones(5), _S)),
    ("sigmas_or_covariances", lambda: risk.path_risk(_W, _M, _with(_S, 2, -0.1))),
    ("sigmas_or_covariances", lambda: risk.path_risk(_W, _M, _with(_S, 2, np.nan))),
    _own("sigmas_or_covariances", lambda: risk.path_risk(_W, _M, np.full(4, 0.1))),
    _own("sigmas_or_covariances", lambda: risk.distance_stats(_W, _M, np.ones((5, 3)))),
    ("sigmas_or_covariances.*symmetric", lambda: risk.path_risk(_W, _M, _with(_bad_cov, (1, 0, 1), 0.5))),
    ("sigmas_or_covariances.*positive semi-definite", lambda: risk.path_risk(_W, _M, _with(_bad_cov, (1, 2, 2), -0.1))),
    ("sigmas_or_covariances.*positive semi-definite", lambda: risk.distance_stats(_W, _M, np.tile([[1, 2, 0], [2, 1, 0], [0, 0, 1.0]], (5, 1, 1)))),
    ("sigmas_or_covariances", lambda: risk.path_risk(_W, _M, _with(_bad_cov, (0, 0, 0), np.inf))),
    _own("obstacle_mask", lambda: risk.path_risk(_W, _M, _S, obstacle_mask=np.ones(4, bool))),
    ("robot_radius", lambda: risk.path_risk(_W, _M, _S, robot_radius=-0.1)),
    ("min_opacity", lambda: risk.path_risk(_W, _M, _S, min_opacity=0.2)),
    ("opacities", lambda: risk.path_risk(_W, _M, _S, opacities=np.full(5, 1.5), min_opacity=0.2)),
    _own("opacities", lambda: risk.path_risk(_W, _M, _S, opacities=np.full(3, 0.5))),
    ("segment_samples", lambda: risk.path_risk(_W, _M, _S, segment_samples=-1)),
    _own("method", lambda: risk.path_risk(_W, _M, _S, method="fast")),
    ("block_size", lambda: risk.path_risk(_W, _M, _S, block_size=0)),
    ("floor_height", lambda: risk.obstacle_mask(_M, np.nan)),
    ("margin", lambda: risk.obstacle_mask(_M, 0.0, margin=-1.0)),
    ("means", lambda: risk.obstacle_mask(_with(_M, (0, 0), np.inf), 0.0)),
    ("alpha", lambda: risk.masking_radius(np.array([0.1, np.nan]))),
    ("beta1", lambda: risk.masking_radius(0.1, 0.0)),
    ("beta2", lambda: risk.masking_radius(0.1, 0.2, -1.0)),
    ("radii", lambda: risk.environment_mask(_W, _M, np.array([0.1, np.nan]))),
    ("radii", lambda: risk.environment_mask(_W, _M, -0.1)),
    _own("radii", lambda: risk.environment_mask(_W, _M, np.ones(3))),
    ("waypoints", lambda: risk.environment_mask(_with(_W, (0, 0), np.nan), _M, 0.1)),
    _own("obstacle_mask", lambda: risk.environment_mask(_W, _M, 0.1, obstacle_mask=np.ones(6, bool))),
]


@pytest.mark.parametrize("name,call", _BAD, ids=[_case_id(i, b) for i, b in enumerate(_BAD)])
def test_bad_input_raises_value_error_naming_the_argument(name, call):
    with pytest.raises(ValueError, match=name):
        call()


def test_bad_input_under_jit_is_caught_at_run_time():
    f = jax.jit(lambda w, s: risk.path_risk(w, _M, s))
    f(_W, _S)  # fine
    with pytest.raises(Exception, match="waypoints contains NaN"):
        jax.block_until_ready(f(_with(_W, (0, 0), np.nan), _S))
    with pytest.raises(Exception, match="non-negative"):
        jax.block_until_ready(f(_W, _with(_S, 0, -1.0)))
    g = jax.jit(lambda e: risk.avar(1.0, 0.1, e))
    with pytest.raises(Exception, match="eps"):
        jax.block_until_ready(g(1.5))


def test_inactive_slots_are_never_obstacles():
    """A Gaussians' padding slots (mean 0, sigma 1 m) never count, with or without an obstacle_mask."""
    rng = np.random.default_rng(11)
    means = np.column_stack([rng.uniform(0.5, 3, 10), rng.uniform(-1, 1, 10), rng.uniform(0.2, 1, 10)])
    path = np.array([[0.0, 0.0, 0.1], [1.0, 0.0, 0.3], [2.0, 0.5, 0.3]])
    g = Gaussians.create(means, 0.05, 0.8, capacity=64, dtype=np.float64)
    assert float(risk.path_risk(path, np.asarray(g.means), np.asarray(g.sigmas), 0.1)[0][0]) < 0, "padding is near the path"
    # the reference: the padded arrays with the first 10 (the active slots) as the obstacles
    ref_a, ref_i = risk.path_risk(path, np.asarray(g.means), np.asarray(g.sigmas), 0.1, obstacle_mask=np.arange(64) < 10)
    assert np.all(np.asarray(ref_i) < 10)
    for mask in (None, np.ones(64, bool)):
        for method in ("brute", "pruned"):
            a, i = risk.path_risk(path, g, 0.1, obstacle_mask=mask, method=method)
            np.testing.assert_array_equal(np.asarray(a), np.asarray(ref_a))
            np.testing.assert_array_equal(np.asarray(i), np.asarray(ref_i))
        masked = np.asarray(risk.environment_mask(path, g, 10.0, obstacle_mask=mask))
        assert masked[:10].all() and not masked[10:].any()
    a, i = risk.path_risk(path, Gaussians.empty(64), 0.1)
    assert np.all(np.isposinf(np.asarray(a))) and np.all(np.asarray(i) == -1)
    assert not np.asarray(risk.environment_mask(path, Gaussians.empty(64), 10.0)).any()


def test_obstacle_mask_leaves_floor_labelled_gaussians_out_whatever_their_height():
    """A labelled floor splat lifted above the margin (up to 1 m) is no obstacle while the floor rule
    is on; the height rule still covers the unlabelled ones; no floor rule, no exclusion. Reference:
    the rule written per Gaussian."""
    rng = np.random.default_rng(12)
    n = 200
    z = np.concatenate([rng.uniform(-0.02, 0.05, 50), rng.uniform(0.051, 1.0, 150)])
    means = np.column_stack([rng.uniform(0, 4, n), rng.uniform(0, 4, n), z])
    labels = rng.random(n) < 0.4
    opac = rng.uniform(0.01, 0.99, n)
    g = Gaussians.create(means, 0.03, opac, floor=labels, capacity=256, dtype=np.float64).prune(np.arange(256) % 7 > 0)
    active = np.asarray(g.active_bool)[:n]
    assert (labels & (z > 0.05) & active).sum() > 40  # lifted floor splats: the case the labels are for
    for floor_height, min_opacity in ((0.0, 0.0), (0.0, 0.3), (-0.01, 0.0), (None, 0.3)):
        got = np.asarray(risk.obstacle_mask(g, floor_height, min_opacity=min_opacity))
        want = np.zeros(256, bool)
        for i in range(n):
            floor = floor_height is not None and (z[i] <= floor_height + 0.05 or labels[i])
            want[i] = active[i] and opac[i] >= min_opacity and not floor
        np.testing.assert_array_equal(got, want)
    unlabelled = Gaussians(g.means, g.log_scales, g.logit_opacities, g.rgb, g.active)
    height_only = np.asarray(risk.obstacle_mask(unlabelled, 0.0))
    assert (height_only & np.asarray(g.floor_bool)).sum() > 40  # the labels are what leaves those out
    np.testing.assert_array_equal(np.asarray(risk.obstacle_mask(means, 0.0)), z > 0.05)  # bare means: height alone


def test_concrete_range_checks_agree_with_the_entrywise_ones():
    """The checks on concrete arrays decide from the minimum and maximum: the same verdict as every entry's."""
    from raem_jax.risk import _validate as validate

    checks = [
        (validate.check_finite, lambda a: ~np.isfinite(a)),
        (validate.check_no_nan, lambda a: np.isnan(a) | (a == -np.inf)),
        (validate.check_sigma, lambda a: ~np.isfinite(a) | (a < 0)),
        (lambda fn, name, a: validate.check_mask(fn, name, a, a.shape[0]), lambda a: np.isnan(a)),
        (lambda fn, name, a: validate.opacity_filter(fn, True, a, 0.0, a.shape[0], a.dtype), lambda a: ~((a >= 0) & (a <= 1))),
    ]
    rng = np.random.default_rng(12)
    arrays = [np.zeros(0), np.array([-0.0, 0.0]), np.arange(5), np.array([True, False]), rng.uniform(0, 1, 9).astype(np.float32)]
    for v in (np.nan, np.inf, -np.inf, -1.0, 2.0, -0.0):
        for where in (0, 4, 8):
            x = rng.uniform(0, 1, 9)
            x[where] = v
            arrays += [x, x.astype(np.float32)]
    for check, bad in checks:
        for a in arrays:
            if a.dtype == bool and check is checks[3][0]:
                continue  # a boolean mask is never checked for NaN
            if np.any(bad(a)):
                with pytest.raises(ValueError, match="^f: (x|opacities) "):
                    check("f", "x", a)
            else:
                check("f", "x", a)


def test_morton_codes_of_all_valid_centers_take_the_plain_bounds():
    from raem_jax.risk import _search as search

    m = jnp.asarray(np.random.default_rng(13).normal(size=(500, 3)).astype(np.float32))
    valid = jnp.ones(500, bool)
    plain = search._morton_codes(m, valid, all_valid=True)
    np.testing.assert_array_equal(plain, search._morton_codes(m, valid))
    np.testing.assert_array_equal(search.spatial_order(m, valid), jnp.argsort(plain).astype(jnp.int32))
