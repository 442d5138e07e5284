"""Renderer against a dense front-to-back reference (every pixel against every Gaussian)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import dense_image, dense_numpy
from raem_jax import Camera, Gaussians, look_at, stack_cameras
from raem_jax._backend import sort_keys_host, sort_keys_plain
from raem_jax.rendering import (
    ALPHA_MIN,
    RenderOutput,
    _traversal,
    bin_tiles,
    composite,
    depth_order,
    pair_capacity,
    project,
    render,
    render_features,
    render_rgbd,
)


# ------------------------------------------------------------------------------ scenes
def random_scene(rng, n, *, sigma=(0.02, 0.2), depth=(1.5, 4.0), spread=1.0, dtype=jnp.float64):
    means = np.c_[rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n), rng.uniform(*depth, n)]
    return Gaussians(
        jnp.asarray(means, dtype),
        jnp.asarray(np.log(rng.uniform(*sigma, n)), dtype),
        jnp.asarray(rng.normal(0.0, 2.0, n), dtype),
        jnp.asarray(rng.uniform(0, 1, (n, 3)), dtype),
    )


def tile_members(g: Gaussians, cam: Camera) -> np.ndarray:
    """(tiles_y, tiles_x, N) bool by brute force: Gaussians whose opacity-aware square meets the 16 x 16 tile."""
    p = project(g, cam)
    uv, r, o = np.asarray(p.uv), np.asarray(p.radius), np.asarray(p.opacity)
    valid = np.asarray(p.valid) & (o > ALPHA_MIN)
    ext = r * np.sqrt(2 * np.log(np.maximum(255 * o, 1.0)))
    tx, ty = -(-cam.width // 16), -(-cam.height // 16)
    members = np.zeros((ty, tx, len(o)), bool)
    for j in range(ty):
        for i in range(tx):
            meet = (uv[:, 0] + ext >= 16 * i) & (uv[:, 0] - ext < 16 * (i + 1))
            meet &= (uv[:, 1] + ext >= 16 * j) & (uv[:, 1] - ext < 16 * (j + 1))
            members[j, i] = valid & meet
    return members


def true_tile_counts(g: Gaussians, cam: Camera) -> np.ndarray:
    """Per-tile list length by brute force."""
    return tile_members(g, cam).sum(-1).reshape(-1)


def rotated_camera(width, height, seed):
    rng = np.random.default_rng(seed)
    eye = np.array([0.0, 0.0, 0.0]) + rng.normal(0, 0.3, 3)
    target = np.array([0.0, 0.0, 2.5]) + rng.normal(0, 0.3, 3)
    return look_at(eye, target, up=(0.3, -1.0, 0.1), width=width, height=height, fov_deg=70.0)


#: The slot count of the small scenes of the edge-case tests: one shape (with a 32 x 32 camera), so
#: that they share one compiled render instead of compiling one per scene size.
SMALL = 64


def small(g: Gaussians) -> Gaussians:
    """``g`` padded with inactive slots to :data:`SMALL` (the edge-case tests' one shape)."""
    return g.with_capacity(SMALL)


CAMERAS = {
    "identity": lambda w, h: Camera(0.8 * w, 0.8 * w, w / 2, h / 2, w, h, np.eye(4)),
    "rotated": lambda w, h: rotated_camera(w, h, 3),
}


# ------------------------------------------------------------------------------ forward
@pytest.mark.parametrize(
    "n,width,height,cam_kind",
    [
        (1, 32, 32, "identity"),
        (17, 48, 40, "rotated"),
        (200, 64, 64, "identity"),
        (500, 96, 96, "rotated"),
        (120, 37, 53, "identity"),  # not a multiple of the tile size
    ],
)
def test_matches_dense_reference(n, width, height, cam_kind):
    rng = np.random.default_rng(n + width)
    g = random_scene(rng, n)
    cam = CAMERAS[cam_kind](width, height)
    out = render(g, cam, tile_capacity=10_000)
    ref = dense_numpy(g, cam)
    assert out.rgb.shape == (height, width, 3)
    assert int(out.overflow) == 0
    np.testing.assert_allclose(out.rgb, ref[..., :3], atol=1e-5)
    np.testing.assert_allclose(out.depth, ref[..., 3], atol=1e-5)
    np.testing.assert_allclose(out.silhouette, ref[..., 4], atol=1e-5)
    assert float(out.silhouette.max()) > 0.01  # the scene is visible


def test_default_is_complete_on_dense_far_surface():
    """A dense surface seen from far puts thousands of Gaussians in a tile: still complete."""
    rng = np.random.default_rng(0)
    n = 6000
    xy = rng.uniform(-0.5, 0.5, (n, 2))
    means = np.c_[xy, 8.0 + 0.02 * rng.normal(size=n)]
    g = Gaussians(
        jnp.asarray(means),
        jnp.full(n, np.log(0.01)),
        jnp.asarray(rng.normal(-1.0, 1.0, n)),
        jnp.asarray(rng.uniform(0, 1, (n, 3))),
    )
    cam = Camera(40.0, 40.0, 16.0, 16.0, 32, 32, np.eye(4))
    counts = true_tile_counts(g, cam)
    assert counts.max() > 1000
    out = render(g, cam)
    ref = dense_numpy(g, cam)
    assert int(out.overflow) == 0
    np.testing.assert_allclose(out.rgb, ref[..., :3], atol=1e-5)
    np.testing.assert_allclose(out.depth, ref[..., 3], atol=1e-5)


@pytest.mark.parametrize("cap,cam_kind", [(1, "identity"), (3, "identity"), (12, "rotated"), (40, "identity")])
def test_capped_render_equals_truncated_dense_reference(cap, cam_kind):
    """A capped render composites, in every 16 x 16 tile, the tile's first ``cap`` Gaussians by depth,
    ``overflow`` counts the tiles whose list was longer (by brute force), and the complete render of
    the same scene truncates none."""
    rng = np.random.default_rng(cap)
    g = random_scene(rng, 200, sigma=(0.03, 0.12))
    cam = CAMERAS[cam_kind](72, 56)
    members = tile_members(g, cam)
    z = np.asarray(project(g, cam).depth, np.float64)
    ref = np.zeros((cam.height, cam.width, 5))
    for j in range(members.shape[0]):
        for i in range(members.shape[1]):
            ids = np.flatnonzero(members[j, i])
            kept = ids[np.argsort(z[ids], kind="stable")[:cap]]
            sub = np.zeros(g.capacity, bool)
            sub[kept] = True
            ref[16 * j : 16 * (j + 1), 16 * i : 16 * (i + 1)] = dense_numpy(g, cam, sub)[16 * j : 16 * (j + 1), 16 * i : 16 * (i + 1)]
    out = render(g, cam, tile_capacity=cap)
    assert int(out.overflow) == int(np.sum(members.sum(-1) > cap)) > 0
    assert int(render(g, cam).overflow) == 0
    np.testing.assert_allclose(out.rgb, ref[..., :3], atol=1e-5)
    np.testing.assert_allclose(out.depth, ref[..., 3], atol=1e-5)
    np.testing.assert_allclose(out.silhouette, ref[..., 4], atol=1e-5)


def test_tile_lists_match_brute_force():
    rng = np.random.default_rng(5)
    g = random_scene(rng, 300)
    cam = CAMERAS["rotated"](64, 48)
    proj = project(g, cam)
    bins = bin_tiles(proj, cam.width, cam.height, pair_capacity(g, cam), tile=16)
    np.testing.assert_array_equal(bins.count, true_tile_counts(g, cam))
    np.testing.assert_array_equal(bins.true_count, bins.count)
    # every list is sorted front to back
    depth = np.asarray(proj.depth)
    for t in range(bins.start.shape[0]):
        ids = np.asarray(bins.gaussian[int(bins.start[t]) : int(bins.start[t] + bins.count[t])])
        assert np.all(np.diff(depth[ids]) >= 0)


def test_small_pair_capacity_is_reported_as_overflow():
    rng = np.random.default_rng(2)
    g = random_scene(rng, 200)
    cam = CAMERAS["identity"](64, 64)
    full = pair_capacity(g, cam)
    out = render(g, cam, pair_capacity=full // 8)
    assert int(out.overflow) > 0


@pytest.mark.parametrize("n", [1, 7, 70_000])
def test_depth_order_is_a_stable_argsort(n):
    rng = np.random.default_rng(n)
    d = rng.uniform(0.5, 5.0, n).astype(np.float32)
    d[::3] = d[0]  # ties, broken by index
    valid = rng.uniform(size=n) > 0.2
    order = np.asarray(depth_order(jnp.asarray(d), jnp.asarray(valid)))
    ref = np.argsort(np.where(valid, d, np.inf), kind="stable")
    assert sorted(order.tolist()) == list(range(n))
    k = int(valid.sum())
    assert valid[order[:k]].all()
    if n <= 65536:
        np.testing.assert_array_equal(order, ref)
    else:  # truncated keys: monotone to the documented relative precision
        dd = d[order[:k]].astype(np.float64)
        assert np.min(np.diff(dd) / dd[:-1]) > -4e-6


# ------------------------------------------------------------------------------ edge cases
def test_empty_and_inactive_scenes_render_zeros():
    cam = CAMERAS["identity"](32, 32)
    empty = Gaussians.empty(SMALL, dtype=jnp.float64)
    out = render(empty, cam)
    for x in (out.rgb, out.depth, out.silhouette):
        assert float(jnp.abs(x).max()) == 0.0
    g = random_scene(np.random.default_rng(0), 20)
    g = small(g.prune(jnp.zeros(20, bool)))
    assert float(jnp.abs(render(g, cam).rgb).max()) == 0.0


def test_behind_and_offscreen_contribute_nothing():
    rng = np.random.default_rng(1)
    g = random_scene(rng, 30)
    cam = CAMERAS["identity"](32, 32)
    base = render(small(g), cam)
    extra = Gaussians(
        jnp.array([[0.0, 0.0, -2.0], [0.0, 0.0, 0.005], [50.0, 0.0, 2.0], [0.0, -60.0, 3.0]]),
        jnp.log(jnp.array([0.3, 0.3, 0.1, 0.1])),
        jnp.full(4, 3.0),
        jnp.ones((4, 3)),
    )
    both = small(g.append(extra, min_capacity=1))
    out = render(both, cam)
    np.testing.assert_allclose(out.rgb, base.rgb, atol=1e-12)
    np.testing.assert_allclose(out.depth, base.depth, atol=1e-12)


def test_inactive_slots_are_ignored():
    rng = np.random.default_rng(4)
    g = random_scene(rng, 40)
    keep = jnp.arange(40) % 3 != 0
    pruned = small(g.prune(keep))
    sub = small(Gaussians(g.means[keep], g.log_scales[keep], g.logit_opacities[keep], g.rgb[keep]))
    cam = CAMERAS["rotated"](32, 32)
    np.testing.assert_allclose(render(pruned, cam).rgb, render(sub, cam).rgb, atol=1e-12)


@pytest.mark.parametrize("tile_capacity", [None, 5])
def test_vmap_over_cameras_equals_loop(tile_capacity):
    rng = np.random.default_rng(3)
    g = small(random_scene(rng, 60))
    cams = [rotated_camera(32, 32, s) for s in range(3)]
    stacked = stack_cameras(cams)
    cap = pair_capacity(g, stacked)
    batched = jax.vmap(lambda c: render(g, c, tile_capacity=tile_capacity, pair_capacity=cap))(stacked)
    assert batched.rgb.shape == (3, 32, 32, 3) and batched.overflow.shape == (3,)
    direct = render(g, stacked, tile_capacity=tile_capacity)
    for i, c in enumerate(cams):
        one = render(g, c, tile_capacity=tile_capacity)
        np.testing.assert_allclose(batched.rgb[i], one.rgb, atol=1e-12)
        np.testing.assert_allclose(direct.depth[i], one.depth, atol=1e-12)
        assert int(batched.overflow[i]) == int(one.overflow)


@pytest.mark.parametrize("sort_keys", [sort_keys_host, sort_keys_plain], ids=["host", "plain"])
@pytest.mark.parametrize("n", [1, 7, 4096, 70_001])
def test_sort_keys_equals_numpy_under_jit_and_vmap(n, sort_keys):
    """The renderer's sorts (a NumPy callback on the CPU backend, or XLA's) sort like np.sort, sentinels included."""
    rng = np.random.default_rng(n)
    keys = rng.integers(0, 2**32, (3, n), dtype=np.uint64).astype(np.uint32)
    keys[:, : n // 3] = 2**32 - 1  # the unused-slot sentinel
    one = jax.jit(sort_keys)(jnp.asarray(keys[0]))
    np.testing.assert_array_equal(one, np.sort(keys[0]))
    batched = jax.jit(jax.vmap(sort_keys))(jnp.asarray(keys))
    np.testing.assert_array_equal(batched, np.sort(keys, axis=-1))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_dtype_is_kept_and_output_is_a_pytree(dtype):
    g = small(random_scene(np.random.default_rng(0), 20, dtype=dtype))
    cam = CAMERAS["identity"](32, 32)
    out = jax.jit(lambda g: render(g, cam, pair_capacity=4096))(g)
    assert isinstance(out, RenderOutput)
    assert out.rgb.dtype == dtype and out.depth.dtype == dtype and out.silhouette.dtype == dtype
    assert out.overflow.dtype == jnp.int32
    ref = dense_numpy(g, cam)
    np.testing.assert_allclose(out.rgb, ref[..., :3], atol=1e-5 if dtype == jnp.float32 else 1e-10)


def test_render_features_composites_extra_channels():
    rng = np.random.default_rng(7)
    g = small(random_scene(rng, 50))
    cam = CAMERAS["identity"](32, 32)
    out, extra = render_features(g, cam, jnp.concatenate([g.rgb[:, :1], jnp.ones((SMALL, 1))], 1))
    np.testing.assert_allclose(extra[..., 0], out.rgb[..., 0], atol=1e-12)
    np.testing.assert_allclose(extra[..., 1], out.silhouette, atol=1e-12)


def test_render_rgbd_is_render_without_the_silhouette():
    """The mapping loss's render: color, depth and their gradients bitwise those of ``render``."""
    rng = np.random.default_rng(8)
    g = small(random_scene(rng, 50))
    cam = CAMERAS["rotated"](32, 32)
    wr, wd = jnp.asarray(rng.normal(size=(32, 32, 3))), jnp.asarray(rng.normal(size=(32, 32)))
    out = render(g, cam)
    rgb, depth, overflow = render_rgbd(g, cam)
    np.testing.assert_array_equal(rgb, out.rgb)
    np.testing.assert_array_equal(depth, out.depth)
    assert int(overflow) == int(out.overflow) == 0
    cap = pair_capacity(g, cam)
    loss = lambda rgb, depth: jnp.sum(wr * rgb) + jnp.sum(wd * jnp.abs(depth))  # noqa: E731
    full = jax.grad(lambda g: (lambda out: loss(out.rgb, out.depth))(render(g, cam, pair_capacity=cap)))(g)
    lean = jax.grad(lambda g: loss(*render_rgbd(g, cam, pair_capacity=cap)[:2]))(g)
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(lean)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="unbatched"):
        render_rgbd(g, stack_cameras([cam, cam]))


def test_bad_arguments():
    g = random_scene(np.random.default_rng(0), 5)
    cam = CAMERAS["identity"](32, 32)
    with pytest.raises(ValueError, match="tile_capacity"):
        render(g, cam, tile_capacity=0)
    with pytest.raises(TypeError, match="Camera"):
        render(g, "camera")
    with pytest.raises(ValueError, match="features"):
        render_features(g, cam, jnp.ones((4, 2)))


# ------------------------------------------------------------------------------ gradients
def _loss(out: RenderOutput, wr, wd, ws):
    return jnp.sum(wr * out.rgb) + jnp.sum(wd * out.depth) + jnp.sum(ws * out.silhouette**2)


def test_vjp_matches_autodiff_of_dense_reference():
    """Custom VJP (reverse traversal) against autodiff through the dense reference."""
    rng = np.random.default_rng(11)
    g = small(random_scene(rng, 40, sigma=(0.05, 0.3)))
    cam = CAMERAS["rotated"](32, 32)
    wr = jnp.asarray(rng.normal(size=(32, 32, 3)))
    wd = jnp.asarray(rng.normal(size=(32, 32)))
    ws = jnp.asarray(rng.normal(size=(32, 32)))
    got = jax.grad(lambda g: _loss(render(g, cam), wr, wd, ws))(g)

    def dense_loss(g):
        out = dense_image(g, cam)
        return _loss(RenderOutput(out[..., :3], out[..., 3], out[..., 4], jnp.int32(0)), wr, wd, ws)

    ref = jax.jit(jax.grad(dense_loss))(g)
    for name in ("means", "log_scales", "logit_opacities", "rgb"):
        a, b = np.asarray(getattr(got, name)), np.asarray(getattr(ref, name))
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-9 * np.abs(b).max(), err_msg=name)


@pytest.mark.parametrize("block_pixels,blocks,n_blocks", [(64, 16, 15), (128, 16, 8), (8192, 16, 1), (64, 4, 5)])
def test_blocks_of_tiles_change_no_pixel_and_no_gradient(monkeypatch, block_pixels, blocks, n_blocks):
    """However the traversals group tiles into blocks (one tile each, pairs with a padded last
    block, all in one, a quarter of the image each), the image is bitwise the same and the VJP
    matches the dense reference's autodiff; only the order of a splat's per-tile sums can differ."""
    rng = np.random.default_rng(5)
    g = small(random_scene(rng, 40, sigma=(0.05, 0.3)))
    cam = CAMERAS["rotated"](40, 24)  # 5 x 3 tiles of 8 x 8 pixels
    wr = jnp.asarray(rng.normal(size=(24, 40, 3)))
    wd = jnp.asarray(rng.normal(size=(24, 40)))
    cap = pair_capacity(g, cam)

    def image(g):  # traced anew at each call: the blocks follow BLOCK_PIXELS and BLOCKS as they are then
        proj = project(g, cam)
        bins = bin_tiles(proj, cam.width, cam.height, cap)
        feats = jnp.concatenate([g.rgb, proj.depth[:, None]], 1)
        return composite(proj, feats, bins, cam.width, cam.height)

    def loss(g):
        img = image(g)
        return jnp.sum(wr * img[..., :3]) + jnp.sum(wd * img[..., 3])

    before = np.asarray(jax.jit(image)(g))
    assert before[..., :3].max() > 0.05  # the scene is in view
    monkeypatch.setattr(_traversal, "BLOCK_PIXELS", block_pixels)
    monkeypatch.setattr(_traversal, "BLOCKS", blocks)
    bins = bin_tiles(project(g, cam), cam.width, cam.height, cap)
    assert _traversal._blocks(bins, bins.count, g.dtype).start.shape[0] == n_blocks
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda g: image(g))(g)), before)
    got = jax.jit(jax.grad(loss))(g)

    def dense_loss(g):
        out = dense_image(g, cam)
        return jnp.sum(wr * out[..., :3]) + jnp.sum(wd * out[..., 3])

    ref = jax.jit(jax.grad(dense_loss))(g)
    for name in ("means", "log_scales", "logit_opacities", "rgb"):
        a, b = np.asarray(getattr(got, name)), np.asarray(getattr(ref, name))
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-9 * np.abs(b).max(), err_msg=name)


def _smooth_scene():
    """Few wide, semi-transparent Gaussians: no cut-off or clamp is crossed near the point."""
    means = np.array([[0.1, -0.05, 2.0], [-0.2, 0.1, 2.5], [0.05, 0.2, 3.0], [0.0, 0.0, 3.5]])
    return Gaussians(
        jnp.asarray(means),
        jnp.log(jnp.array([1.0, 1.1, 1.5, 1.6])),
        jnp.array([-0.4, 0.2, -0.1, 0.3]),
        jnp.array([[0.9, 0.1, 0.2], [0.2, 0.8, 0.3], [0.1, 0.3, 0.9], [0.5, 0.5, 0.5]]),
    )


@pytest.mark.parametrize("output", ["rgb", "depth", "silhouette"])
def test_gradient_matches_finite_differences(output):
    g = _smooth_scene()
    cam = Camera(16.0, 16.0, 12.0, 12.0, 24, 24, np.eye(4))
    rng = np.random.default_rng(0)
    weights = jnp.asarray(rng.normal(size=(24, 24, 3) if output == "rgb" else (24, 24)))

    def loss(g):
        return jnp.sum(weights * getattr(render(g, cam, pair_capacity=8192), output))

    # Every pixel gets every Gaussian above the 1/255 cut-off and below the 0.99 clamp.
    p = project(g, cam)
    uu, vv = np.meshgrid(np.arange(24) + 0.5, np.arange(24) + 0.5)
    d2 = (uu[..., None] - np.asarray(p.uv[:, 0])) ** 2 + (vv[..., None] - np.asarray(p.uv[:, 1])) ** 2
    alpha = np.asarray(p.opacity) * np.exp(-d2 / (2 * np.asarray(p.radius) ** 2))
    assert alpha.min() > 2 * ALPHA_MIN and alpha.max() < 0.9
    grads = jax.grad(loss)(g)
    h = 1e-6
    for field in ("means", "log_scales", "logit_opacities", "rgb"):
        grad, x = getattr(grads, field), getattr(g, field)
        for idx in np.ndindex(*x.shape):
            plus = eqx.tree_at(lambda q: getattr(q, field), g, x.at[idx].add(h))
            minus = eqx.tree_at(lambda q: getattr(q, field), g, x.at[idx].add(-h))
            fd = (loss(plus) - loss(minus)) / (2 * h)
            scale = max(abs(float(fd)), 1e-3 * float(jnp.abs(grad).max()))
            assert abs(float(grad[idx]) - float(fd)) <= 1e-4 * scale, (field, output, idx, grad[idx], fd)


def test_gradient_ignores_inactive_and_keeps_mask():
    g = small(random_scene(np.random.default_rng(9), 30).prune(jnp.arange(30) >= 5))
    cam = CAMERAS["rotated"](32, 32)
    grad = jax.grad(lambda g: _loss(render(g, cam), 1.0, 1.0, 1.0))(g)
    assert float(jnp.abs(grad.means[5:30]).max()) > 0.0
    assert float(jnp.abs(grad.means[:5]).max()) == 0.0
    assert float(jnp.abs(grad.active).max()) == 0.0


def test_nan_means_are_an_error_not_a_black_image():
    """NaN means in active slots: an error eagerly, under jax.jit and under checked_jit (not a black
    image with finite gradients); finite means render as usual."""
    from raem_jax._checks import checked_jit

    g = random_scene(np.random.default_rng(0), 12)
    cam = CAMERAS["identity"](32, 32)
    cap = pair_capacity(g, cam)
    nan = jnp.full_like(g.means, jnp.nan)

    def image(means):
        return render(eqx.tree_at(lambda x: x.means, g, means), cam, pair_capacity=cap)

    with pytest.raises(ValueError, match=r"render: gaussians.means contains NaN"):
        image(nan)
    with pytest.raises(ValueError, match=r"render: gaussians.means contains NaN"):
        checked_jit(image)(nan)
    jitted = jax.jit(image)
    with pytest.raises(Exception, match=r"render: gaussians.means contains NaN"):
        jax.block_until_ready(jitted(nan))
    # a NaN in an inactive slot is not rendered, and not an error
    off = Gaussians(g.means, g.log_scales, g.logit_opacities, g.rgb, jnp.ones(12, g.dtype).at[0].set(0.0))
    out = render(eqx.tree_at(lambda x: x.means, off, g.means.at[0].set(jnp.nan)), cam, pair_capacity=cap)
    assert np.all(np.isfinite(np.asarray(out.rgb)))
    # under jit the check leaves the image bitwise that of the renderer's core without it
    from raem_jax.rendering import _render

    checked = jitted(g.means)
    core, _ = jax.jit(lambda m: _render(eqx.tree_at(lambda x: x.means, g, m), cam, None, None, cap))(g.means)
    np.testing.assert_array_equal(np.asarray(checked.rgb), np.asarray(core[..., :3]))
    np.testing.assert_array_equal(np.asarray(checked.depth), np.asarray(core[..., 3]))
