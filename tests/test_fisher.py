"""Fisher diagonals and EIG against independent references (docs/method.md#fisher-information-and-eig).

The brute force is ``jax.jacfwd`` of the dense float64 reference renderer of ``tests/helpers.py`` (every pixel
against every Gaussian, depth-sorted, the renderer's constants of docs/method.md#rendering), never of ``render`` (whose custom VJP
shares the code under test).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import dense_render, dense_weights, params_of
from raem_jax import fisher
from raem_jax.camera import Camera, look_at, stack_cameras
from raem_jax.gaussians import Gaussians
from raem_jax.rendering import pair_capacity, project, render


# ---------------------------------------------------------------------------------- references
def _brute_diagonal(g: Gaussians, cam: Camera, depth_weight: float):
    """diag(J^T J) from dense forward-mode Jacobians of the reference color and depth images."""
    params = params_of(g)
    jac_rgb, jac_d = jax.jacfwd(lambda p: dense_render(p, cam))(params)
    return {
        k: jnp.sum(jac_rgb[k] ** 2, axis=(0, 1, 2)) + depth_weight * jnp.sum(jac_d[k] ** 2, axis=(0, 1))
        for k in params
    }


def _scene(n=30, seed=0, spread=1.0, center=(0.0, 0.0, 3.0), capacity=32):
    """``n`` Gaussians in front of the identity camera, padded with inactive slots to ``capacity``."""
    rng = np.random.default_rng(seed)
    means = np.asarray(center) + rng.uniform([-spread, -spread, -0.8], [spread, spread, 0.8], (n, 3))
    sigmas = rng.uniform(0.08, 0.25, n)
    opac = rng.uniform(0.2, 0.995, n)
    rgb = rng.uniform(0, 1, (n, 3))
    return Gaussians.create(means, sigmas, opac, rgb, capacity=capacity)


def _camera(width=32, height=32, w2c=None, f=None):
    f = np.float64(f if f is not None else 0.9 * width)  # strong float64 leaves, as look_at gives
    cx, cy = np.float64(width / 2 + 0.3), np.float64(height / 2 - 0.2)
    return Camera(f, 1.05 * f, cx, cy, width, height, np.eye(4) if w2c is None else w2c)


def _shifted(dx, dy=0.0):
    w2c = np.eye(4)
    w2c[:3, 3] = [-dx, -dy, 0.0]
    return _camera(w2c=w2c)


def _by_hand_shares(g, cam, h_train, lam, keep=None, depth_weight=0.0):
    """Per-Gaussian EIG from one view's diagonal pytree: H / (H_train + lam) summed per kept Gaussian."""
    h = fisher.view_fisher_diagonal(g, cam, depth_weight=depth_weight)
    per = 0.0
    for k in ("means", "log_scales", "logit_opacities", "rgb"):
        x = getattr(h, k) / (getattr(h_train, k) + lam)
        per = per + (x.reshape(x.shape[0], -1).sum(-1))
    keep = g.active_bool if keep is None else keep & g.active_bool
    return jnp.where(keep, per, 0.0)


def _by_hand_eig(g, cam, h_train, lam, keep=None, depth_weight=0.0):
    """EIG from one view's diagonal pytree: sum over kept Gaussians of H / (H_train + lam)."""
    return float(jnp.sum(_by_hand_shares(g, cam, h_train, lam, keep, depth_weight)))


# ---------------------------------------------------------------------------------- tests
@pytest.mark.parametrize(
    ("width", "height", "depth_weight"), [(32, 32, 0.0), (36, 20, 2.0)]  # 36 x 20: partial tiles
)
def test_view_fisher_diagonal_matches_dense_jacobian(width, height, depth_weight):
    g = _scene(seed=width + height)
    cam = _camera(width, height)
    # The dense reference is a different renderer: check it renders the same image first.
    out = render(g, cam)
    ref_rgb, ref_depth = dense_render(params_of(g), cam)
    np.testing.assert_allclose(out.rgb, ref_rgb, atol=1e-10)
    np.testing.assert_allclose(out.depth, ref_depth, atol=1e-9)

    h = fisher.view_fisher_diagonal(g, cam, depth_weight=depth_weight)
    ref = _brute_diagonal(g, cam, depth_weight)
    for k, r in ref.items():
        got = getattr(h, k)
        assert got.shape == r.shape and got.dtype == jnp.float64
        assert float(jnp.max(r)) > 0.0, k
        err = float(jnp.max(jnp.abs(got - r)) / jnp.max(jnp.abs(r)))
        assert err <= 1e-4, (k, err)
        # per entry, where not negligible
        big = np.asarray(r) > 1e-6 * float(jnp.max(r))
        np.testing.assert_allclose(np.asarray(got)[big], np.asarray(r)[big], rtol=1e-4)
    inactive = ~np.asarray(g.active_bool)
    assert inactive.any()
    for k in ref:
        assert np.all(np.asarray(getattr(h, k))[inactive] == 0.0)
    assert h.active is g.active


def test_image_jacobian_matches_autodiff_of_the_projection():
    """The analytic d theta / d w (theta = u, v, r, o, rgb, z) equals forward-mode autodiff of ``project``."""
    g = _scene(seed=3)
    rot = np.array([[np.cos(0.3), 0.0, np.sin(0.3)], [0.0, 1.0, 0.0], [-np.sin(0.3), 0.0, np.cos(0.3)]])
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = rot, [0.1, -0.2, 0.4]
    cam = _camera(40, 32, w2c=w2c)
    proj = project(g, cam)

    def theta(packed):
        gg = fisher.unpack_parameters(packed, g)
        p = project(gg, cam)
        return jnp.concatenate([p.uv, p.radius[:, None], p.opacity[:, None], gg.rgb, p.depth[:, None]], -1)

    full = jax.jacfwd(theta)(fisher.pack_parameters(g))  # (n, 8, n, 8); Gaussians do not interact
    idx = np.arange(g.capacity)
    want = np.asarray(full[idx, :, idx, :]) * np.asarray(proj.valid)[:, None, None]
    got = np.zeros_like(want)
    for t, row in enumerate(fisher._moments.image_jacobian(cam, proj)):
        for j, x in row.items():
            got[:, t, j] = x
    assert np.asarray(proj.valid).sum() == 30
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("depth_weight", [0.0, 1.0])
def test_float32_scores_agree_with_float64(depth_weight):
    """Scores in float32 stay within 1e-5 of float64 on an overlapping scene (measured 5e-7)."""
    g = _scene(n=200, seed=11, spread=1.2, capacity=256)
    h_train = fisher.accumulate(g, [_shifted(0.2)], chunk=1)
    w2c = np.eye(4)
    w2c[:3, 3] = [0.3, 0.1, 0.2]
    cams = [_camera(48, 40), _camera(48, 40, w2c=w2c)]
    want = np.asarray(fisher.eig_scores(g, cams, h_train, depth_weight=depth_weight, chunk=2))
    g32, h32 = g.astype(jnp.float32), h_train.astype(jnp.float32)
    got = np.asarray(fisher.eig_scores(g32, cams, h32, depth_weight=depth_weight, chunk=2))
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_culled_and_unseen_gaussians_get_zero():
    g = _scene(n=6, seed=3)
    means = np.asarray(g.means).copy()
    means[0] = [0.0, 0.0, -2.0]  # behind the camera
    means[1] = [40.0, 0.0, 3.0]  # outside the image
    g = Gaussians(jnp.asarray(means), g.log_scales, g.logit_opacities, g.rgb, g.active)
    h = fisher.view_fisher_diagonal(g, _camera())
    packed = np.asarray(fisher.pack_parameters(h))
    assert np.all(packed[:2] == 0.0)
    assert np.all(packed[2:6].sum(-1) > 0.0)


def test_accumulate_and_batched_scores_equal_one_at_a_time():
    g = _scene(seed=1)
    train = [_shifted(0.0), _shifted(0.3, 0.1)]
    cands = [_shifted(-0.4), _shifted(0.5), _shifted(0.1, -0.3)]
    h_train = fisher.accumulate(g, train, chunk=2)
    singles = [fisher.view_fisher_diagonal(g, c) for c in train]
    for k in ("means", "log_scales", "logit_opacities", "rgb"):
        np.testing.assert_allclose(getattr(h_train, k), sum(getattr(s, k) for s in singles), rtol=1e-12)
    # a stacked Camera and a list give the same scores; 3 candidates in chunks of 2 (padding path)
    lam = 0.1
    batched = fisher.eig_scores(g, stack_cameras(cands), h_train, lam=lam, chunk=2)
    listed = fisher.eig_scores(g, cands, h_train, lam=lam, chunk=2)
    one_by_one = [_by_hand_eig(g, c, h_train, lam) for c in cands]
    assert batched.shape == (3,)
    np.testing.assert_allclose(batched, one_by_one, rtol=1e-10)
    np.testing.assert_allclose(listed, batched, rtol=1e-12)
    assert len(set(np.round(np.asarray(batched), 6))) == 3  # distinct views, distinct scores
    # chunks of one view: the second and third run concurrently from host threads
    np.testing.assert_allclose(fisher.eig_scores(g, cands, h_train, lam=lam, chunk=1), batched, rtol=1e-12)


@pytest.mark.parametrize(("width", "height"), [(48, 24), (33, 20)])
def test_strips_sum_to_the_whole_view(width, height):
    # an even-width view is computed as two concurrent strips; an odd one in one piece
    g = _scene(seed=3)
    cam = _camera(width=width, height=height)
    assert (fisher._views.strips(fisher.canonical_camera(cam, g.dtype), 2) is None) == bool(width % 2)
    h = fisher.view_fisher_diagonal(g, cam, depth_weight=0.5)
    cap = pair_capacity(g, cam)
    whole = fisher._view_diagonal_jit(g, fisher.canonical_camera(cam, g.dtype), 0.5, cap, True)
    np.testing.assert_allclose(fisher.pack_parameters(h), whole, rtol=1e-11, atol=1e-14 * float(jnp.max(whole)))


def test_map_chunks_keeps_order_whatever_the_workers():
    cams = stack_cameras([_shifted(0.1 * k) for k in range(7)])
    fn = lambda c, w: (c.w2c[:, 0, 3], w)  # noqa: E731
    outs = {k: fisher.map_chunks(fn, cams, 2, workers=k) for k in (1, 3)}
    for k, parts in outs.items():
        xs = np.concatenate([p[0] for p in parts])
        np.testing.assert_allclose(xs[:7], cams.w2c[:, 0, 3])
        np.testing.assert_array_equal(np.concatenate([p[1] for p in parts]), [1] * 7 + [0])
    with pytest.raises(ValueError, match="workers"):
        fisher.map_chunks(fn, cams, 2, workers=0)


@pytest.mark.parametrize(("width", "height", "depth_weight"), [(32, 32, 0.0), (36, 20, 0.5)])  # the diagonal test's image sizes
def test_contracted_scores_equal_the_contracted_diagonal(width, height, depth_weight):
    """Scores contract every slot with 1 / (H_train + lam) directly; the diagonal route is independent."""
    g = _scene(seed=7)
    rng = np.random.default_rng(7)
    h_train = fisher.unpack_parameters(jnp.asarray(rng.uniform(0.0, 50.0, (g.capacity, 8))), g)
    w2c = np.eye(4)
    w2c[:3, 3] = [0.2, -0.1, 0.3]
    cams = [_camera(width, height), _camera(width, height, w2c=w2c)]
    got = fisher.eig_scores(g, cams, h_train, lam=0.05, depth_weight=depth_weight, chunk=2)
    want = [_by_hand_eig(g, c, h_train, 0.05, depth_weight=depth_weight) for c in cams]
    np.testing.assert_allclose(got, want, rtol=1e-10)
    shares = fisher.eig_per_gaussian(g, cams[1], h_train, lam=0.05, depth_weight=depth_weight)
    np.testing.assert_allclose(shares, _by_hand_shares(g, cams[1], h_train, 0.05, depth_weight=depth_weight), rtol=1e-9, atol=1e-14)


def test_masked_score_is_the_restricted_sum():
    g = _scene(seed=2)
    h_train = fisher.accumulate(g, [_shifted(0.2)], chunk=2)
    cands = [_shifted(0.0), _shifted(-0.5)]
    mask = np.asarray(g.means[:, 0] > 0.0)  # some Gaussians only
    assert 0 < mask.sum() < 30
    got = fisher.eig_scores(g, cands, h_train, mask=jnp.asarray(mask), chunk=2)
    want = [_by_hand_eig(g, c, h_train, 0.1, keep=jnp.asarray(mask)) for c in cands]
    np.testing.assert_allclose(got, want, rtol=1e-10)
    full = fisher.eig_scores(g, cands, h_train, chunk=2)
    assert np.all(np.asarray(got) < np.asarray(full))
    # the masked and unmasked parts add up to the full score
    rest = fisher.eig_scores(g, cands, h_train, mask=jnp.asarray(~mask), chunk=2)
    np.testing.assert_allclose(np.asarray(got) + np.asarray(rest), full, rtol=1e-10)


def test_unobserved_gaussians_score_higher():
    left = _scene(n=15, seed=4, spread=0.5, center=(-2.0, 0.0, 3.0), capacity=15)
    right = _scene(n=15, seed=5, spread=0.5, center=(2.0, 0.0, 3.0), capacity=15)
    g = Gaussians.create(
        np.concatenate([left.means, right.means]),
        np.exp(np.concatenate([left.log_scales, right.log_scales])),
        np.asarray(jax.nn.sigmoid(np.concatenate([left.logit_opacities, right.logit_opacities]))),
        np.concatenate([left.rgb, right.rgb]),
        capacity=32,
    )
    # both cameras sit at the origin-ish and look at one cluster each (same size, same focal)
    look = lambda eye, tgt: look_at(eye, tgt, (0.0, -1.0, 0.0), width=32, height=32, fov_deg=60.0)  # noqa: E731
    train = [look((-2.0, 0.0, 0.0), (-2.0, 0.0, 3.0)), look((-1.7, 0.2, 0.0), (-2.0, 0.0, 3.0))]
    h_train = fisher.accumulate(g, train, chunk=2)
    seen_again = look((-2.2, -0.1, 0.0), (-2.0, 0.0, 3.0))
    unseen = look((2.2, -0.1, 0.0), (2.0, 0.0, 3.0))
    scores = np.asarray(fisher.eig_scores(g, [seen_again, unseen], h_train, chunk=2))
    # the two candidates carry comparable raw information ...
    raw = [float(jnp.sum(fisher.pack_parameters(fisher.view_fisher_diagonal(g, c)))) for c in (seen_again, unseen)]
    assert 0.1 < raw[0] / raw[1] < 10.0
    # ... but the one of unobserved Gaussians gains far more
    assert scores[1] > 5.0 * scores[0] > 0.0


def test_uncertainty_image_composites_per_gaussian_uncertainty():
    g = _scene(seed=6)
    cam = _camera()
    h_train = fisher.accumulate(g, [_shifted(0.3)], chunk=2)
    img = fisher.uncertainty_image(g, cam, h_train, lam=0.1)
    u = jnp.mean(1.0 / (fisher.pack_parameters(h_train) + 0.1), -1) * g.mask
    w, _ = dense_weights(params_of(g), cam)
    np.testing.assert_allclose(img, (w @ u).reshape(32, 32), rtol=1e-9, atol=1e-12)
    assert img.shape == (32, 32) and float(jnp.max(img)) > 0.0


def test_argument_errors():
    g = _scene(seed=7)
    cam = _camera()
    with pytest.raises(ValueError, match="unbatched"):
        fisher.view_fisher_diagonal(g, stack_cameras([cam, cam]))
    with pytest.raises(ValueError, match="depth_weight"):
        fisher.view_fisher_diagonal(g, cam, depth_weight=-1.0)
    with pytest.raises(ValueError, match="lam"):
        fisher.eig_scores(g, [cam], g, lam=0.0)
    with pytest.raises(ValueError, match="mask"):
        fisher.eig_scores(g, [cam], g, mask=jnp.ones(5, bool))
    with pytest.raises(ValueError, match="cameras"):
        fisher.accumulate(g, [])


def test_variance_reduction_equals_an_explicit_parameter_sum():
    """dV(x) = sum_j S_j (1 / P_j - 1 / (P_j + H(x)_j)) with every diagonal from dense Jacobians, summed in NumPy."""
    g = _scene(n=20, seed=21, capacity=24)
    width, height = 24, 20  # partial 16 x 16 tiles
    train = [_camera(width, height, w2c=_shifted(0.5, 0.2).w2c)]
    cands = [_camera(width, height, w2c=_shifted(dx, dy).w2c) for dx, dy in ((-0.6, 0.0), (0.3, -0.4))]
    keys = ("means", "log_scales", "logit_opacities", "rgb")
    brute = lambda cam: np.concatenate([np.asarray(_brute_diagonal(g, cam, 0.0)[k]).reshape(g.capacity, -1) for k in keys], 1)  # noqa: E731
    h_train = sum(brute(c) for c in train)
    rng = np.random.default_rng(3)
    sens = rng.uniform(0.0, 1.0, (g.capacity, 8)) * (rng.uniform(size=(g.capacity, 1)) < 0.3)  # a few Gaussians only
    sens[:, 4:] = 0.0
    lam = 0.1
    got = fisher.variance_reduction_scores(g, cands, fisher.unpack_parameters(jnp.asarray(h_train), g), fisher.unpack_parameters(jnp.asarray(sens), g), lam=lam, chunk=2)
    active = np.asarray(g.active_bool)
    want = []
    for c in cands:
        h = brute(c)
        total = 0.0
        for i in np.flatnonzero(active):
            for j in range(8):
                p = h_train[i, j] + lam
                total += sens[i, j] * (1.0 / p - 1.0 / (p + h[i, j]))
        want.append(total)
    np.testing.assert_allclose(got, want, rtol=1e-9)
    assert np.all(np.asarray(want) > 0)


def test_culled_tiles_keep_the_kept_gaussians_exact():
    from raem_jax.fisher._moments import view_diagonal

    g = _scene(seed=22)
    cam = fisher.canonical_camera(_camera(40, 24), g.dtype)
    cap = pair_capacity(g, cam)
    keep = np.zeros(g.capacity)
    keep[[2, 9, 17]] = 1.0
    full = np.asarray(view_diagonal(g, cam, 0.0, cap, False))
    culled = np.asarray(view_diagonal(g, cam, 0.0, cap, False, jnp.asarray(keep)))
    np.testing.assert_allclose(culled[keep > 0], full[keep > 0], rtol=1e-12)
    assert not np.allclose(culled, full)  # other Gaussians lost the tiles they share with none of the kept


@pytest.mark.own_checks
def test_variance_reduction_errors():
    g = _scene(seed=7)
    cam = _camera()
    with pytest.raises(ValueError, match="sensitivity must be a Gaussians"):
        fisher.variance_reduction_scores(g, [cam], g, g.means)
    with pytest.raises(ValueError, match="non-negative"):
        fisher.variance_reduction_scores(g, [cam], g, jax.tree.map(lambda x: -jnp.ones_like(x), g))
    with pytest.raises(ValueError, match="lam"):
        fisher.variance_reduction_scores(g, [cam], g, g, lam=-1.0)
