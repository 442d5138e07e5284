"""Next-best-view policies (docs/method.md#policies): one interface by name, masks by hand, ray entropy by a dense reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from helpers import dense_entropy
from raem_jax import Gaussians, fisher, policies, risk, unseen
from raem_jax.policies import ExpectedDistance, Oracle, PolicyConfig, RaEMFisherRF, RaEMRayEntropy, Selection, TrainState, UniformRadius
from test_fisher import _scene, _shifted

CONFIG = PolicyConfig(chunk=2)


@pytest.fixture(scope="module")
def setup():
    g = _scene(seed=11)
    train = [_shifted(0.0), _shifted(0.4, 0.2)]
    cands = [_shifted(-0.6), _shifted(0.2, -0.3), _shifted(0.7, 0.4)]
    depths = np.random.default_rng(0).uniform(1.8, 3.5, (2, 32, 32))  # the captured views' depth (the risk_eig coverage)
    state = policies.train_state(g, train, depths=depths, chunk=2)
    means = np.asarray(g.means)
    # a path passing right next to a few Gaussians (safety-critical waypoints) and far from the rest
    path = np.stack([means[3] + [0.05, 0.0, 0.0], means[7] + [0.0, 0.04, 0.0], [0.0, 0.0, 0.5]])
    return g, cands, state, path


def test_ray_entropy_matches_dense_weights(setup):
    g, cands, _, _ = setup
    keep = np.asarray(g.means[:, 0] > 0.0) & np.asarray(g.active_bool)
    img = policies.ray_entropy_image(g, cands[1])
    np.testing.assert_allclose(img, dense_entropy(g, cands[1], g.active_bool), atol=1e-9)
    assert float(img.max()) > 0.5  # pixels with several contributions
    for mask, k in ((None, g.active_bool), (jnp.asarray(keep), keep)):
        got = policies.ray_entropy_scores(g, cands, mask=mask, chunk=2)
        want = [dense_entropy(g, c, k).sum() for c in cands]
        np.testing.assert_allclose(got, want, rtol=1e-9)


def _by_hand_mask(g, path, radius_fn, floor=None, margin=0.05):
    """M(p) from numpy distances: radius per waypoint from ``radius_fn(dist (K, N), sigma (N,))``."""
    means, sig = np.asarray(g.means), np.exp(np.asarray(g.log_scales))
    obst = np.array(g.active_bool)
    if floor is not None:
        obst &= means[:, 2] > floor + margin
    dist = np.linalg.norm(means[None] - np.asarray(path)[:, None], axis=-1)
    r = radius_fn(np.where(obst[None], dist, np.inf), sig)
    return np.any(dist <= r[:, None], 0) & obst


def test_masks_by_hand(setup):
    g, _, _, path = setup
    cfg = PolicyConfig(eps=0.1)
    kap = norm.pdf(norm.ppf(0.1)) / 0.1
    avar = lambda d, s: np.min(d - kap * s[None], 1)  # noqa: E731
    raem = _by_hand_mask(g, path, lambda d, s: 0.2 * np.exp(-avar(d, s)))
    ed = _by_hand_mask(g, path, lambda d, s: 0.2 * np.exp(-np.min(d, 1)))
    uni = _by_hand_mask(g, path, lambda d, s: np.full(d.shape[0], 0.9))
    np.testing.assert_array_equal(policies.policy_mask("raem_fisherrf", g, path, cfg), raem)  # the defaults: the paper's
    np.testing.assert_array_equal(policies.policy_mask(RaEMRayEntropy(beta1=0.2, beta2=1.0), g, path, cfg), raem)
    np.testing.assert_array_equal(policies.policy_mask(ExpectedDistance(beta1=0.2), g, path, cfg), ed)
    np.testing.assert_array_equal(policies.policy_mask(UniformRadius(radius=0.9), g, path, cfg), uni)
    wide = _by_hand_mask(g, path, lambda d, s: 0.6 * np.exp(-0.5 * avar(d, s)))  # a policy's own parameters
    np.testing.assert_array_equal(policies.policy_mask(RaEMFisherRF(beta1=0.6, beta2=0.5), g, path, cfg), wide)
    assert wide.sum() > raem.sum()
    assert 0 < raem.sum() < uni.sum() < 30 and ed.sum() <= raem.sum()
    floor = float(np.median(np.asarray(g.means)[:30, 2]))
    cfg_floor = PolicyConfig(floor_height=floor)
    uni_floor = _by_hand_mask(g, path, lambda d, s: np.full(d.shape[0], 0.9), floor=floor)
    np.testing.assert_array_equal(policies.policy_mask(UniformRadius(radius=0.9), g, path, cfg_floor), uni_floor)
    assert uni_floor.sum() < uni.sum()
    for name in ("fisherrf", "ray_entropy", "random"):
        assert policies.policy_mask(name, g, path, cfg) is None


def test_each_policy_by_name(setup):
    g, cands, state, path = setup
    key = jax.random.PRNGKey(0)
    unmasked_eig = fisher.eig_scores(g, cands, state.h_train, chunk=2)
    truth = policies.GroundTruth(path, lambda idx: np.asarray([0.1 * (i + 1) for i in idx]))
    for name in policies.policy_names():
        sel = policies.select(name, g, path, cands, state._replace(ground_truth=truth), key, config=CONFIG)
        assert isinstance(sel, Selection)
        index, scores, mask_size, fallback, seen = sel
        assert scores.shape == (3,) and bool(jnp.all(jnp.isfinite(scores)) or name == "oracle")
        assert index == int(np.argmax(np.asarray(scores))) and isinstance(index, int)
        assert fallback is None and sel.fell_back is False
        mask = policies.policy_mask(name, g, path, CONFIG)
        if mask is None:
            assert mask_size == 30 and seen is None  # every active Gaussian
        else:
            assert mask_size == int(mask.sum()) > 0 and seen == int(np.sum(np.asarray(scores) > 0)) > 0
        if name == "fisherrf":
            np.testing.assert_allclose(scores, unmasked_eig, rtol=1e-12)
        elif name in ("raem_fisherrf", "uniform_radius", "expected_distance"):
            want = fisher.eig_scores(g, cands, state.h_train, mask=mask, chunk=2)
            np.testing.assert_allclose(scores, want, rtol=1e-12)
            assert np.all(np.asarray(scores) < np.asarray(unmasked_eig))
        elif name == "raem_ray_entropy":
            np.testing.assert_allclose(scores, policies.ray_entropy_scores(g, cands, mask=mask, chunk=2), rtol=1e-12)
    # H_train may also be accumulated on the fly from the captured views
    lazy = policies.select("fisherrf", g, path, cands, TrainState(None, state.cameras), None, config=CONFIG)
    np.testing.assert_allclose(lazy.scores, unmasked_eig, rtol=1e-12)


def test_empty_mask_falls_back_to_the_unmasked_score(setup):
    g, cands, state, _ = setup
    far = np.array([[0.0, 0.0, -40.0], [5.0, 0.0, -40.0]])  # every Gaussian ~40 m away: radius ~ 0
    for masked, plain in (("raem_fisherrf", "fisherrf"), ("raem_ray_entropy", "ray_entropy")):
        assert int(policies.policy_mask(masked, g, far, CONFIG).sum()) == 0
        sel = policies.select(masked, g, far, cands, state, None, config=CONFIG)
        ref = policies.select(plain, g, far, cands, state, None, config=CONFIG)
        assert sel.fallback == policies.EMPTY_MASK and sel.mask_size == 0 and sel.mask_seen is None
        np.testing.assert_allclose(sel.scores, ref.scores, rtol=1e-12)
        assert sel.index == ref.index


def test_random_policy_and_errors(setup):
    g, cands, state, path = setup
    a = policies.select("random", g, path, cands, None, jax.random.PRNGKey(1), config=CONFIG)
    b = policies.select("random", g, path, cands, None, jax.random.PRNGKey(1), config=CONFIG)
    c = policies.select("random", g, path, cands, None, jax.random.PRNGKey(2), config=CONFIG)
    np.testing.assert_array_equal(a.scores, b.scores)
    assert not np.array_equal(np.asarray(a.scores), np.asarray(c.scores))
    with pytest.raises(ValueError, match="key"):
        policies.select("random", g, path, cands, None, None)
    with pytest.raises(ValueError, match="unknown policy"):
        policies.select("fisher", g, path, cands, state, None)
    with pytest.raises(ValueError, match="TrainState"):
        policies.select("raem_fisherrf", g, path, cands, None, None, config=CONFIG)
    with pytest.raises(ValueError, match="eps"):
        PolicyConfig(eps=1.5)


def _with_pair(g, center):
    """``g`` plus two small overlapping Gaussians at ``center`` (a masked pair that shares pixels)."""
    extra = Gaussians.create(np.asarray(center) + [[0.0, 0.0, 0.0], [0.0, 0.03, 0.1]], 0.05, 0.9, [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return g.append(extra)


@pytest.mark.parametrize("masked, plain", [("raem_fisherrf", "fisherrf"), ("raem_ray_entropy", "ray_entropy")])
def test_a_mask_no_candidate_sees_falls_back(setup, masked, plain):
    """Only the pair near the waypoint is masked. In view of the third candidate alone (its center
    projects inside that image and 3.5 px outside the others'), the masked score picks it; behind
    every camera, every masked score sits at the noise floor and the unmasked score chooses."""
    g, cands, _, _ = setup
    for center, want_seen in (((2.2, 0.0, 3.0), 1), ((2.2, 0.0, -3.0), 0)):
        g2 = _with_pair(g, center)
        path = np.asarray([np.asarray(center) + [0.05, 0.0, 0.0]])
        mask = np.asarray(policies.policy_mask(masked, g2, path, CONFIG))
        assert np.flatnonzero(mask).tolist() == [30, 31]  # the pair, after the 30 Gaussians of the scene
        # the independent reference: which candidates the pair's centers project into
        inside = []
        for c in cands:
            pc = np.asarray(g2.means)[mask] @ np.asarray(c.w2c)[:3, :3].T + np.asarray(c.w2c)[:3, 3]
            u = float(c.fx) * pc[:, 0] / pc[:, 2] + float(c.cx)
            inside.append(bool(np.any((pc[:, 2] > 0) & (u >= 0) & (u < c.width))))
        assert sum(inside) == want_seen
        state = policies.train_state(g2, [_shifted(0.0), _shifted(0.4, 0.2)], chunk=2)
        sel = policies.select(masked, g2, path, cands, state, None, config=CONFIG)
        ref = policies.select(plain, g2, path, cands, state, None, config=CONFIG)
        assert sel.mask_size == 2 and sel.mask_seen == want_seen
        if want_seen:
            assert sel.fallback is None and sel.index == inside.index(True)
        else:
            assert sel.fallback == policies.UNSEEN_MASK
            np.testing.assert_allclose(sel.scores, ref.scores, rtol=1e-12)
            assert sel.index == ref.index


def test_oracle_keeps_the_lowest_true_w2_of_its_subset(setup):
    g, cands, state, path = setup
    w2 = np.array([0.3, 0.1, 0.2])
    asked = []

    def true_w2(idx):
        asked.append(list(idx))
        return w2[list(idx)]

    assert Oracle.uses == ("fisherrf", "raem_fisherrf", "risk_eig")  # the methods the ceiling bounds
    own = {policies.select(p, g, path, cands, state, None, config=CONFIG).index for p in Oracle.uses}
    st = state._replace(ground_truth=policies.GroundTruth(path, true_w2))
    for subset in (1, 2, 3, 10):
        asked.clear()
        sel = policies.select(Oracle(subset=subset), g, path, cands, st, jax.random.PRNGKey(subset), config=CONFIG)
        (tried,) = asked  # one call per step, each candidate at most once
        assert own <= set(tried) and len(set(tried)) == len(tried) == max(len(own), min(subset, 3))
        best = min(tried, key=lambda i: w2[i])
        assert sel.index == best and float(sel.scores[best]) == pytest.approx(-w2[best])
        assert all(np.isneginf(float(sel.scores[i])) for i in range(3) if i not in tried)
    assert policies.get_policy("oracle").diagnostic and not policies.get_policy("fisherrf").diagnostic
    with pytest.raises(ValueError, match="ground truth"):
        policies.select("oracle", g, path, cands, state, jax.random.PRNGKey(0), config=CONFIG)
    with pytest.raises(ValueError, match="Oracle: subset"):
        Oracle(subset=0)


def test_risk_eig_scores_are_its_normalized_terms(setup):
    g, cands, state, path = setup
    cfg = PolicyConfig(chunk=2)
    pol = policies.RiskEIG(tau=0.05, mix=0.3, coverage_radius=0.8, voxel=0.1, rays=8)
    # the variance term from the module functions: w_k = exp(-beta2 alpha_k) on the soft-minimum risk
    alpha = risk.soft_path_risk(path, g, tau=0.05)
    sens = risk.risk_sensitivity(path, g, np.exp(-np.asarray(alpha)), tau=0.05)
    dv = np.asarray(fisher.variance_reduction_scores(g, cands, state.h_train, sens, chunk=2))
    cov = np.asarray(unseen.coverage_scores(g, cands, path, state.cameras, state.depths, radius=0.8, voxel=0.1, rays=8, chunk=2))
    assert dv.min() > 0 and cov.max() > 0
    sel = policies.select(pol, g, path, cands, state, None, config=cfg)
    want = 0.7 * dv / dv.max() + 0.3 * cov / cov.max()
    np.testing.assert_allclose(sel.scores, want, rtol=1e-6)
    assert sel.index == int(np.argmax(want)) and sel.fallback is None and sel.mask_size == 30
    # the two ablations are the terms alone; the stage-1 variant runs its own stage 1
    for cls, term in ((policies.RiskEIGVariance, dv), (policies.RiskEIGCoverage, cov)):
        one = policies.select(cls(tau=0.05, coverage_radius=0.8, rays=8), g, path, cands, state, None, config=cfg)
        np.testing.assert_allclose(one.scores, term / term.max(), rtol=1e-6)
    assert policies.get_policy("risk_eig").stage1_name == "fisherrf"
    assert policies.get_policy("risk_eig_s1").stage1_name == "risk_eig_s1"
    assert policies.get_policy("risk_eig_variance").mix == 0.0 and policies.get_policy("risk_eig_coverage").mix == 1.0
    assert pol.column == "risk_eig tau=0.05,mix=0.3,coverage_radius=0.8,rays=8" and policies.get_policy("risk_eig").column == "risk_eig"


def test_risk_eig_errors(setup):
    g, cands, state, path = setup
    for kw, key in (({"tau": 0.0}, "tau"), ({"mix": 1.5}, "mix"), ({"coverage_radius": -1.0}, "coverage_radius"), ({"rays": 0}, "rays"), ({"voxel": 0.0}, "voxel")):
        with pytest.raises(ValueError, match=f"RiskEIG: {key} must"):
            policies.RiskEIG(**kw)
    with pytest.raises(ValueError, match="depth images"):
        policies.select("risk_eig", g, path, cands, state._replace(depths=None), None, config=CONFIG)
    with pytest.raises(ValueError, match="TrainState"):
        policies.select("risk_eig", g, path, cands, None, None, config=CONFIG)
