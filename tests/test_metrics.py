"""Tests of raem_jax.metrics: W2 against float64 and POT, closest distance against brute force."""

import jax
import jax.numpy as jnp
import numpy as np
import ot
import pytest
from scipy.stats import norm

from raem_jax import metrics, risk


def test_w2_normal_matches_float64_formula_and_dtype():
    rng = np.random.default_rng(0)
    mu, mu_hat = rng.uniform(0, 5, (2, 100))
    s, s_hat = rng.uniform(0, 0.5, (2, 100))
    ref = np.sqrt((mu - mu_hat) ** 2 + (s - s_hat) ** 2)
    np.testing.assert_allclose(np.asarray(metrics.w2_normal(mu, s, mu_hat, s_hat)), ref, rtol=1e-14)
    out32 = metrics.w2_normal(*(x.astype(np.float32) for x in (mu, s, mu_hat, s_hat)))
    assert out32.dtype == np.float32
    np.testing.assert_allclose(np.asarray(out32, np.float64), ref, rtol=2e-6, atol=1e-7)
    assert float(metrics.w2_normal(1.0, 0.1, 1.0, 0.1)) == 0.0
    assert float(metrics.w2_normal(np.inf, 0.0, np.inf, 0.001)) == pytest.approx(0.001)
    assert float(metrics.w2_normal(np.inf, 0.0, 1.0, 0.001)) == np.inf
    assert jax.jit(metrics.w2_normal)(jnp.float32(1), jnp.float32(0.1), jnp.float32(2), jnp.float32(0.1)).dtype == jnp.float32


@pytest.mark.parametrize("mu,s,mu_hat,s_hat", [(1.0, 0.3, 1.4, 0.05), (0.2, 0.01, 0.2, 0.2), (3.0, 1.0, -1.0, 0.5)])
def test_w2_normal_matches_pot_on_samples(mu, s, mu_hat, s_hat):
    w2 = float(metrics.w2_normal(mu, s, mu_hat, s_hat))
    # quantile-grid "samples": the empirical measures converge to the normals as n grows
    n = 200_000
    q = norm.ppf((np.arange(n) + 0.5) / n)
    grid = np.sqrt(ot.wasserstein_1d(mu + s * q, mu_hat + s_hat * q, p=2))
    assert grid == pytest.approx(w2, rel=2e-3, abs=2e-4)
    # random samples, exact OT by the network simplex on a squared-distance cost
    rng = np.random.default_rng(1)
    m = 600
    x = mu + s * rng.normal(size=m)
    y = mu_hat + s_hat * rng.normal(size=m)
    cost = ot.dist(x[:, None], y[:, None], metric="sqeuclidean")
    emd = np.sqrt(ot.emd2(np.full(m, 1 / m), np.full(m, 1 / m), cost))
    assert emd == pytest.approx(w2, abs=6 * (s + s_hat) / np.sqrt(m) + 1e-3)


def test_path_w2_per_waypoint_mean_and_joint():
    rng = np.random.default_rng(2)
    mu = rng.uniform(0.1, 2, 10)
    s = rng.uniform(0, 0.2, 10)
    d_hat = rng.uniform(0.1, 2, 10)
    per, mean, joint = metrics.path_w2(mu, s, d_hat)
    ref = np.sqrt((mu - d_hat) ** 2 + (s - 1e-3) ** 2)
    np.testing.assert_allclose(np.asarray(per), ref, rtol=1e-14)
    assert float(mean) == pytest.approx(ref.mean(), rel=1e-14)
    assert float(joint) == pytest.approx(np.sqrt(np.sum((mu - d_hat) ** 2) + np.sum((s - 1e-3) ** 2)), rel=1e-14)
    per, _, _ = metrics.path_w2(mu, s, d_hat, sigma_hat=np.full(10, 0.01))
    np.testing.assert_allclose(np.asarray(per), np.sqrt((mu - d_hat) ** 2 + (s - 0.01) ** 2), rtol=1e-14)
    per32, mean32, joint32 = metrics.path_w2(*(x.astype(np.float32) for x in (mu, s, d_hat)))
    assert per32.dtype == mean32.dtype == joint32.dtype == np.float32
    # a waypoint without obstacles in both map and ground truth contributes its sigma term only
    per, mean, _ = metrics.path_w2(np.array([1.0, np.inf]), np.array([0.1, 0.0]), np.array([1.0, np.inf]))
    np.testing.assert_allclose(np.asarray(per), [0.099, 0.001], rtol=1e-12)
    per, mean, joint = metrics.path_w2(np.array([1.0, np.inf]), np.array([0.1, 0.0]), np.array([1.0, 2.0]))
    assert np.isinf(float(per[1])) and np.isinf(float(mean)) and np.isinf(float(joint))


@pytest.mark.parametrize("anisotropic", [False, True])
def test_closest_distance_vs_brute_force(anisotropic):
    rng = np.random.default_rng(3)
    n, k = 500, 10
    means = rng.uniform(0, 3, (n, 3))
    if anisotropic:
        a = rng.normal(size=(n, 3, 3)) * 0.05
        g = a @ np.swapaxes(a, 1, 2)
    else:
        g = rng.uniform(0.01, 0.1, n)
    wp = rng.uniform(0, 3, (k, 3))
    obst = rng.uniform(size=n) > 0.3
    mu, sg = risk.distance_stats(wp, means, g)
    av = np.where(obst[None], np.asarray(risk.avar(mu, sg)), np.inf)
    best = np.argmin(av, axis=1)
    cm, cs = metrics.closest_distance(wp, means, g, obstacle_mask=obst)
    np.testing.assert_array_equal(np.asarray(cm), np.asarray(mu)[np.arange(k), best])
    np.testing.assert_array_equal(np.asarray(cs), np.asarray(sg)[np.arange(k), best])
    np.testing.assert_allclose(np.asarray(cm), np.linalg.norm(means[best] - wp, axis=1), rtol=1e-14)
    cm, cs = metrics.closest_distance(wp, means, g, obstacle_mask=np.zeros(n, bool))
    assert np.all(np.isinf(np.asarray(cm))) and np.all(np.asarray(cs) == 0)
    cm32, cs32 = metrics.closest_distance(wp.astype(np.float32), means.astype(np.float32), g.astype(np.float32))
    assert cm32.dtype == cs32.dtype == np.float32


_BAD = [
    ("mu", lambda: metrics.w2_normal(np.nan, 0.1, 1.0, 0.1)),
    ("sigma", lambda: metrics.w2_normal(1.0, -0.1, 1.0, 0.1)),
    ("mu_hat", lambda: metrics.w2_normal(1.0, 0.1, -np.inf, 0.1)),
    ("sigma_hat", lambda: metrics.w2_normal(1.0, 0.1, 1.0, np.nan)),
    ("d_hat", lambda: metrics.path_w2(np.ones(3), np.zeros(3), np.array([1.0, np.nan, 1.0]))),
    ("sigma_hat", lambda: metrics.path_w2(np.ones(3), np.zeros(3), np.ones(3), -1e-3)),
    # these two shapes disagree with the annotations too: jaxtyping's check would answer first (own_checks)
    pytest.param("same shape", lambda: metrics.path_w2(np.ones(3), np.zeros(2), np.ones(3)), marks=pytest.mark.own_checks),
    pytest.param("sigma_hat", lambda: metrics.path_w2(np.ones(3), np.zeros(3), np.ones(3), np.ones(2)), marks=pytest.mark.own_checks),
    ("waypoints", lambda: metrics.closest_distance(np.full((2, 3), np.nan), np.zeros((4, 3)), np.ones(4))),
    ("eps", lambda: metrics.closest_distance(np.ones((2, 3)), np.zeros((4, 3)), np.ones(4), 0.0)),
]


@pytest.mark.parametrize("name,call", _BAD, ids=[f"{i}-{getattr(b, 'values', b)[0]}" for i, b in enumerate(_BAD)])
def test_bad_input_raises(name, call):
    with pytest.raises(ValueError, match=name):
        call()


def test_closest_distance_ignores_inactive_slots():
    from raem_jax.gaussians import Gaussians

    rng = np.random.default_rng(4)
    means = np.column_stack([rng.uniform(0.5, 3, 8), rng.uniform(-1, 1, 8), rng.uniform(0.2, 1, 8)])
    path = np.array([[0.0, 0.0, 0.1], [1.0, 0.0, 0.3]])
    g = Gaussians.create(means, 0.05, 0.8, capacity=32, dtype=np.float64)
    # the reference: the padded arrays with the first 8 (the active slots) as the obstacles
    ref = metrics.closest_distance(path, np.asarray(g.means), np.asarray(g.sigmas), 0.1, obstacle_mask=np.arange(32) < 8)
    for mask in (None, np.ones(32, bool)):
        got = metrics.closest_distance(path, g, 0.1, obstacle_mask=mask)
        for x, y in zip(got, ref):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    mu, sigma = metrics.closest_distance(path, Gaussians.empty(32), 0.1)
    assert np.all(np.isposinf(np.asarray(mu))) and np.all(np.asarray(sigma) == 0)


def test_path_w2_of_no_waypoint_is_an_error():
    with pytest.raises(ValueError, match="path_w2: mu, sigma and d_hat are empty"):
        metrics.path_w2(np.zeros(0), np.zeros(0), np.zeros(0))
