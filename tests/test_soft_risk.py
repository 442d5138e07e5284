"""The soft-minimum risk and its closed-form gradient (``raem_jax.risk._soft``) against autodiff and the hard minimum.

References: ``jax.grad`` of a direct float64 soft minimum written here (``logsumexp`` over the
obstacle Gaussians), the exact minimum AV@R of :func:`raem_jax.risk.path_risk` (itself tested
against brute force), and explicit NumPy sums over waypoints and parameters.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from raem_jax import Gaussians, fisher, risk


def _map(n=40, seed=0, capacity=48):
    rng = np.random.default_rng(seed)
    means = rng.uniform(-1.0, 1.0, (n, 3))
    g = Gaussians.create(means, rng.uniform(0.02, 0.12, n), rng.uniform(0.1, 0.95, n), rng.uniform(0, 1, (n, 3)), capacity=capacity)
    path = rng.uniform(-1.0, 1.0, (6, 3))
    obstacles = np.asarray(g.active_bool) & (rng.uniform(size=capacity) > 0.3)
    return g, path, obstacles


def _soft_by_autodiff(path, g, obstacles, eps, tau):
    """alpha_k of a direct soft minimum and its jax.grad in the means and log scales, per waypoint."""
    kap = norm.pdf(norm.ppf(eps)) / eps

    def alpha(means, log_scales, p):
        a = jnp.linalg.norm(means - p, axis=-1) - kap * jnp.exp(log_scales)
        return -tau * jax.scipy.special.logsumexp(jnp.where(obstacles, -a / tau, -jnp.inf))

    grads = [jax.grad(alpha, argnums=(0, 1))(g.means, g.log_scales, p) for p in jnp.asarray(path)]
    vals = [alpha(g.means, g.log_scales, p) for p in jnp.asarray(path)]
    return np.asarray(vals), np.stack([d[0] for d in grads]), np.stack([d[1] for d in grads])


@pytest.mark.parametrize("eps,tau", [(0.1, 0.02), (0.3, 0.2), (0.05, 1.0)])
def test_gradient_matches_autodiff(eps, tau):
    g, path, obst = _map(seed=1)
    alpha, d_mu, d_ls = risk.soft_risk_gradient(path, g, eps, tau=tau, obstacle_mask=obst)
    ref_alpha, ref_mu, ref_ls = _soft_by_autodiff(path, g, obst, eps, tau)
    np.testing.assert_allclose(alpha, ref_alpha, rtol=1e-12)
    np.testing.assert_allclose(d_mu, ref_mu, atol=1e-12)
    np.testing.assert_allclose(d_ls, ref_ls, atol=1e-12)
    assert np.all(np.asarray(d_mu)[:, ~obst] == 0) and np.all(np.asarray(d_ls)[:, ~obst] == 0)  # padding and non-obstacles
    np.testing.assert_allclose(risk.soft_path_risk(path, g, eps, tau=tau, obstacle_mask=obst), alpha, rtol=1e-12)
    # the softmax weights sum to 1: |d alpha / d mu_i| summed over i
    np.testing.assert_allclose(np.linalg.norm(np.asarray(d_mu), axis=-1).sum(1), 1.0, rtol=1e-12)


@pytest.mark.parametrize("tau", [1e-2, 1e-3, 1e-5])
def test_soft_minimum_tends_to_the_hard_minimum(tau):
    g, path, obst = _map(seed=2)
    hard, index = risk.path_risk(path, g, 0.1, obstacle_mask=obst)
    soft = np.asarray(risk.soft_path_risk(path, g, 0.1, tau=tau, obstacle_mask=obst))
    n = int(obst.sum())
    assert np.all(soft <= np.asarray(hard) + 1e-12) and np.all(soft >= np.asarray(hard) - tau * np.log(n) - 1e-12)
    if tau <= 1e-3:  # the gradient goes to the closest Gaussian's alone
        _, d_mu, _ = risk.soft_risk_gradient(path, g, 0.1, tau=tau, obstacle_mask=obst)
        weight = np.linalg.norm(np.asarray(d_mu), axis=-1)
        np.testing.assert_array_equal(np.argmax(weight, 1), index)


def test_no_obstacle_gives_inf_and_zero_gradient():
    g, path, _ = _map(seed=3)
    none = np.zeros(g.capacity, bool)
    alpha, d_mu, d_ls = risk.soft_risk_gradient(path, g, tau=0.05, obstacle_mask=none)
    assert np.all(np.isinf(alpha)) and not np.any(d_mu) and not np.any(d_ls)
    s = risk.risk_sensitivity(path, g, np.ones(len(path)), tau=0.05, obstacle_mask=none)
    assert not np.any(s.means) and not np.any(s.log_scales)


@pytest.mark.parametrize("k", [1, 6])
def test_sensitivity_and_variance_equal_explicit_sums(k):
    g, path, obst = _map(seed=4)
    path = path[:k]
    rng = np.random.default_rng(5)
    w = rng.uniform(0.0, 2.0, k)
    _, d_mu, d_ls = (np.asarray(x) for x in risk.soft_risk_gradient(path, g, tau=0.05, obstacle_mask=obst))
    s = risk.risk_sensitivity(path, g, w, tau=0.05, obstacle_mask=obst)
    np.testing.assert_allclose(s.means, np.einsum("k,kni->ni", w, d_mu**2), rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(s.log_scales, np.einsum("k,kn->n", w, d_ls**2), rtol=1e-12, atol=1e-300)
    # it lines up with the Fisher diagonal's packed order: means x, y, z, log scale, then zeros
    packed = np.asarray(fisher.pack_parameters(s))
    np.testing.assert_array_equal(packed[:, :3], np.asarray(s.means))
    np.testing.assert_array_equal(packed[:, 3], np.asarray(s.log_scales))
    assert not np.any(packed[:, 4:])
    # V_k = sum_j g_kj^2 / P_j, explicitly per parameter
    prec = fisher.unpack_parameters(jnp.asarray(rng.uniform(0.5, 3.0, (g.capacity, 8))), g)
    p = np.asarray(fisher.pack_parameters(prec))
    want = np.einsum("kni,ni->k", d_mu**2, 1 / p[:, :3]) + np.einsum("kn,n->k", d_ls**2, 1 / p[:, 3])
    np.testing.assert_allclose(risk.soft_risk_variance(path, g, prec, tau=0.05, obstacle_mask=obst), want, rtol=1e-12)


def test_chunked_over_many_waypoints_equals_one_chunk(monkeypatch):
    g, _, obst = _map(seed=6)
    path = np.random.default_rng(7).uniform(-1, 1, (37, 3))
    w = np.linspace(0.1, 1.0, 37)
    whole = risk.risk_sensitivity(path, g, w, tau=0.05, obstacle_mask=obst)
    from raem_jax.risk import _soft

    monkeypatch.setattr(_soft, "_PAIR_BUDGET", 5 * g.capacity)  # chunks of 4 waypoints, the last padded
    assert _soft.waypoint_chunk(37, g.capacity) == 4
    parts = risk.risk_sensitivity(path, g, w, tau=0.05, obstacle_mask=obst)
    np.testing.assert_allclose(parts.means, whole.means, rtol=1e-12)
    np.testing.assert_allclose(parts.log_scales, whole.log_scales, rtol=1e-12)
    np.testing.assert_allclose(risk.soft_path_risk(path, g, tau=0.05, obstacle_mask=obst), risk.soft_risk_gradient(path, g, tau=0.05, obstacle_mask=obst)[0], rtol=1e-12)


@pytest.mark.own_checks  # the functions' own one-line errors, not jaxtyping's
def test_argument_errors():
    g, path, _ = _map()
    with pytest.raises(ValueError, match="tau"):
        risk.soft_path_risk(path, g, tau=0.0)
    with pytest.raises(ValueError, match="eps"):
        risk.soft_path_risk(path, g, 1.5)
    with pytest.raises(ValueError, match="waypoints"):
        risk.soft_path_risk(path[:, :2], g)
    with pytest.raises(ValueError, match="weights"):
        risk.risk_sensitivity(path, g, np.ones(2))
    with pytest.raises(ValueError, match="weights"):
        risk.risk_sensitivity(path, g, -np.ones(len(path)))
    with pytest.raises(ValueError, match="precision"):
        risk.soft_risk_variance(path, g, jax.tree.map(jnp.zeros_like, g))
    with pytest.raises(TypeError, match="Gaussians"):
        risk.soft_path_risk(path, np.zeros((3, 3)))
