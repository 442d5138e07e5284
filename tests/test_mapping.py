"""Mapping (docs/method.md#mapping): initialization, densification, the optimistix fit, the Mapper's state, resume and errors."""

import dataclasses
import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import monitoring

from raem_jax import ConfigError, Frame, Gaussians, load_config, look_at, render, render_features
from raem_jax.camera import stack_cameras
from raem_jax.mapping import (
    Mapper,
    MappingConfig,
    MappingError,
    View,
    densify_mask,
    fit,
    fit_views,
    surface_normals,
    surface_points,
    surface_sampling,
    unproject,
    view_quality,
    view_terms,
    window_value_and_grad,
    window_views,
)
from raem_jax.mapping import _fitting as fitting
from raem_jax.rendering import pair_capacity

# ----------------------------------------------------------------------------- fixtures


def _wall(n=12, sigma=0.03, seed=0, dtype=jnp.float64) -> Gaussians:
    """A rough wall of n x n Gaussians 3 m ahead (depths jittered by +-8 cm, so no two neighbors tie in depth order)."""
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.linspace(-0.6, 0.6, n), np.linspace(-0.6, 0.6, n))
    means = np.c_[xs.ravel(), ys.ravel(), 3.0 + rng.uniform(-0.08, 0.08, n * n)]
    return Gaussians.create(means, sigma, rng.uniform(0.6, 0.9, n * n), rng.uniform(0.1, 0.9, (n * n, 3)), capacity=1024, dtype=dtype)


EYES = [(-0.6, -0.4, 0.0), (0.6, -0.4, 0.0), (0.0, 0.6, 0.0), (0.0, 0.0, 0.0)]


def _camera(eye, size, fov_deg=40.0):
    return look_at(eye, [0.0, 0.0, 3.0], up=[0.0, -1.0, 0.0], width=size, height=size, fov_deg=fov_deg)


def _frames(size=16, count=4) -> list[Frame]:
    """Frames of a dense wall (sigma 6 cm) that fills the view: rgb as uint8, normalized depth."""
    truth = _wall(sigma=0.06)
    out = []
    for eye in (EYES * 2)[:count]:
        cam = _camera(np.asarray(eye) * 0.3, size, fov_deg=20.0)
        r = render(truth, cam)
        rgb = np.clip(np.round(np.asarray(r.rgb) * 255.0), 0, 255).astype(np.uint8)
        depth = np.where(np.asarray(r.silhouette) > 0.5, np.asarray(r.depth / r.silhouette), 0.0).astype(np.float32)
        out.append(Frame(rgb, depth, cam))
    return out


#: One small config for every Mapper test (so they share one compiled step).
SMALL = MappingConfig(iterations=4, window=2)


def _same(a: Gaussians, b: Gaussians) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


# ----------------------------------------------------------------------------- initialization


@pytest.mark.parametrize("stride", [1, 3])
def test_unprojected_centers_project_to_pixel_centers(stride):
    cam = look_at([0.3, -1.0, 1.2], [0.5, 2.0, 0.8], width=40, height=32, fov_deg=75.0)
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 3.0, (32, 40)).astype(np.float32)
    depth[5, 7] = 0.0  # invalid pixels are skipped
    depth[::stride, ::stride][2, 2] = 0.0
    rgb = rng.integers(0, 256, (32, 40, 3), dtype=np.uint8)
    g = unproject(rgb, depth, cam, stride=stride)
    vv, uu = np.mgrid[0:32:stride, 0:40:stride]
    ok = depth[vv, uu] > 0
    assert g.capacity == ok.sum()
    uv, z = cam.project(g.means)
    np.testing.assert_allclose(np.asarray(uv), np.c_[uu[ok] + 0.5, vv[ok] + 0.5], atol=1e-6)
    np.testing.assert_allclose(np.asarray(z), depth[vv, uu][ok], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g.sigmas), stride * depth[vv, uu][ok] / float(cam.fx), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g.rgb), rgb[vv, uu][ok] / 255.0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(g.opacities), 0.5)


def test_unproject_mask_keeps_only_masked_valid_pixels():
    cam = look_at([0, 0, 1], [0, 1, 1], width=8, height=6)
    depth = np.full((6, 8), 2.0, np.float32)
    depth[0, :] = 0.0
    mask = np.zeros((6, 8), bool)
    mask[:3, :4] = True
    g = unproject(np.zeros((6, 8, 3), np.uint8), depth, cam, mask=mask)
    uv, _ = cam.project(g.means)
    expected = [(u + 0.5, v + 0.5) for v in range(1, 3) for u in range(4)]
    np.testing.assert_allclose(np.asarray(uv), expected, atol=1e-6)


def test_rendered_depth_of_unprojected_view_is_close():
    """Re-rendering the initialization reproduces the observed depth where coverage is full."""
    cam = look_at([0.0, 0.0, 1.0], [0.0, 3.0, 1.0], width=32, height=32, fov_deg=60.0)
    depth = np.full((32, 32), 3.0, np.float32)
    rgb = np.full((32, 32, 3), 128, np.uint8)
    g = unproject(rgb, depth, cam, capacity="bucket")
    out = render(g, cam)
    inner = (slice(4, -4), slice(4, -4))
    # normalized depth (depth / silhouette) is the plane's depth
    np.testing.assert_allclose(np.asarray(out.depth / out.silhouette)[inner], 3.0, rtol=1e-3)


@pytest.mark.own_checks  # rgb and depth of different sizes: unproject's own error, not jaxtyping's "h w"
def test_unproject_bad_input():
    cam = look_at([0, 0, 1], [0, 1, 1], width=8, height=8)
    with pytest.raises(ValueError, match="do not match"):
        unproject(np.zeros((8, 8, 3)), np.ones((4, 8)), cam)
    with pytest.raises(ValueError, match="stride"):
        unproject(np.zeros((8, 8, 3)), np.ones((8, 8)), cam, stride=0)


# ----------------------------------------------------------------------------- densification


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_densify_mask_matches_pixelwise_rule(seed):
    """The vectorized rule against a per-pixel loop of the densify rule as docs/method.md#mapping words it."""
    rng = np.random.default_rng(seed)
    h, w = 9, 11
    depth = rng.uniform(1.0, 4.0, (h, w))
    depth[rng.random((h, w)) < 0.2] = 0.0
    sil = rng.uniform(0.0, 1.0, (h, w))
    rendered = depth + rng.normal(0.0, 0.01, (h, w))
    far = rng.random((h, w)) < 0.15
    rendered[far] += rng.uniform(0.5, 2.0, far.sum())  # map surface far behind
    got = densify_mask(sil, rendered, depth)
    errors = sorted(abs(rendered[v, u] - depth[v, u]) for v in range(h) for u in range(w) if depth[v, u] > 0)
    m = len(errors)
    median = errors[m // 2] if m % 2 else 0.5 * (errors[m // 2 - 1] + errors[m // 2])
    for v in range(h):
        for u in range(w):
            if depth[v, u] <= 0:
                expect = False
            else:
                behind = rendered[v, u] > depth[v, u] and abs(rendered[v, u] - depth[v, u]) > 50 * median
                expect = sil[v, u] < 0.5 or behind
            assert got[v, u] == expect, (v, u)


@pytest.mark.parametrize("cap", [0.3, 1.0])
def test_densify_cap_admits_new_surfaces_that_fill_most_of_the_view(cap):
    """Most of the view sees a surface 0.5-2 m in front of the map: the median error is that gap, so
    SplaTAM's uncapped threshold (50 x median) admits none of it; a cap admits the pixels whose gap
    exceeds it (a per-pixel loop as reference)."""
    rng = np.random.default_rng(3)
    h, w = 9, 11
    depth = rng.uniform(1.0, 2.0, (h, w))
    sil = np.ones((h, w))
    gap = np.where(rng.random((h, w)) < 0.7, rng.uniform(0.5, 2.0, (h, w)), rng.normal(0.0, 0.01, (h, w)))
    rendered = depth + gap
    assert not densify_mask(sil, rendered, depth).any()
    got = densify_mask(sil, rendered, depth, depth_error_cap=cap)
    median = np.median(np.abs(gap))
    for v in range(h):
        for u in range(w):
            assert got[v, u] == (gap[v, u] > min(50 * median, cap)), (v, u)
    assert got.sum() > 0.3 * h * w


def test_densification_adds_gaussians_only_where_the_map_misses():
    """A box in front of the mapped wall and an uncovered area gain Gaussians; invalid pixels never do."""
    frames = _frames(size=16, count=1)
    mapper = Mapper(dataclasses.replace(SMALL, iterations=80), seed=0)  # fitted well: depth errors of a few mm
    mapper.add_frame(frames[0])
    base = frames[0]
    depth = base.depth.copy()
    box = np.zeros(depth.shape, bool)
    box[6:10, 6:10] = True
    depth[box] = 1.5  # an obstacle 1.5 m in front of the 3 m wall: the map's depth is far behind
    depth[0:3, 0:3] = 0.0  # no observation here
    before = mapper.gaussians
    out = render(before, base.camera)
    expected = densify_mask(np.asarray(out.silhouette), np.asarray(out.depth), depth)
    assert np.all(expected[box]) and not np.any(expected[0:3, 0:3])
    step = mapper.add_frame(Frame(base.rgb, depth, base.camera))
    assert step.added == int(expected.sum()) and step.added >= box.sum()
    n0 = int(np.asarray(before.active_bool).sum())
    new = mapper.gaussians.means[n0 : n0 + step.added]  # appended after the old ones (then fitted a little)
    uv, z = base.camera.project(new)
    cols, rows = np.floor(np.asarray(uv)).astype(int).T
    assert np.all(expected[rows, cols])
    np.testing.assert_allclose(np.sort(np.asarray(z))[: box.sum()], 1.5, atol=0.03)  # moved by the short fit


def test_frame_without_valid_depth_adds_nothing_and_is_fitted_on_color():
    frames = _frames(size=16, count=2)
    mapper = Mapper(SMALL, seed=0)
    mapper.add_frame(frames[0])
    before = mapper.gaussians
    blind = Frame(frames[1].rgb, np.zeros_like(frames[1].depth), frames[1].camera)
    step = mapper.add_frame(blind)
    assert step.added == 0
    assert len(step.losses) == SMALL.iterations and step.losses[-1] < step.losses[0]
    assert not np.array_equal(np.asarray(before.rgb), np.asarray(mapper.gaussians.rgb))
    # the depth term is zero on this view: its loss is the color L1 alone
    view = View(blind.camera, jnp.asarray(blind.rgb / 255.0), jnp.zeros((16, 16)), jnp.zeros((16, 16)))
    l_rgb, l_depth, _ = view_terms(before, view, 4096)
    assert float(l_depth) == 0.0 and float(l_rgb) > 0


# ----------------------------------------------------------------------------- the fit


def _views(g, count=3, size=16) -> list[View]:
    return [View(f.camera, jnp.asarray(f.rgb / 255.0), jnp.asarray(f.depth, g.dtype), jnp.asarray(f.depth > 0, g.dtype)) for f in _frames(size=size, count=count)]


def _direct_loss(views, cap, depth_weight=0.5):
    """The window loss written out as one function (the reference the per-view evaluation must match)."""

    def loss(g):
        terms = [view_terms(g, v, cap) for v in views]
        return sum(l_rgb + depth_weight * l_depth for l_rgb, l_depth, _ in terms)

    return loss


@pytest.mark.parametrize("workers", [1, 2])
def test_window_evaluation_is_the_gradient_of_the_summed_loss(workers):
    """Per-view values and gradients, summed from host threads, equal autodiff of the whole window's loss."""
    g = _wall()
    views = _views(g)
    steps = fitting.compiled_steps(SMALL, 4096)
    ev = window_value_and_grad(steps, g, views, workers=workers)
    value, grad = jax.jit(jax.value_and_grad(_direct_loss(views, 4096)))(g)
    np.testing.assert_allclose(float(ev.value), float(value), rtol=1e-12)
    for x, y in zip(jax.tree.leaves(ev.grad), jax.tree.leaves(grad)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-10, atol=1e-12)
    # the sum's order is fixed: the same bits whatever the number of threads
    assert _same(ev.grad, window_value_and_grad(steps, g, views, workers=3).grad)


def test_solver_step_on_the_supplied_gradient_equals_a_step_on_the_loss():
    """optimistix's step through WindowLoss is the step it takes when it differentiates the loss itself."""
    g = _wall()
    views = _views(g)
    steps = fitting.compiled_steps(SMALL, 4096)
    solver = fitting.make_solver(SMALL)
    direct = _direct_loss(views, 4096, SMALL.depth_weight)

    def objective(y, args):
        return direct(y), jnp.zeros((), jnp.int32)

    f_struct, aux_struct = jax.ShapeDtypeStruct((), g.dtype), jax.ShapeDtypeStruct((), jnp.int32)
    state = solver.init(objective, g, None, {}, f_struct, aux_struct, frozenset())
    ours, ours_state = g, steps.init(g, window_value_and_grad(steps, g, views))
    for _ in range(3):
        g, state, _ = jax.jit(lambda y, s: solver.step(objective, y, None, {}, s, frozenset()))(g, state)
        ours, ours_state, loss, _, _ = steps.step(ours, ours_state, window_value_and_grad(steps, ours, views))
        np.testing.assert_allclose(float(loss), float(state.f), rtol=1e-12)
    for x, y in zip(jax.tree.leaves(ours), jax.tree.leaves(g)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-9, atol=1e-12)


def _observed(g, cam) -> View:
    """A view of g as the fit reads it (float rgb, depth ``sum w z``, valid where the silhouette > 0.5)."""
    r = render(g, cam)
    return View(cam, r.rgb, r.depth, (r.silhouette > 0.5).astype(g.dtype))


def test_fit_recovers_a_known_scene():
    """Perturbed centers (2 mm), colors and opacities come back: loss / 100, observed centers within 1 mm."""
    truth = _wall()
    n = 144
    rng = np.random.default_rng(1)
    active = np.asarray(truth.active)
    start = dataclasses.replace(
        truth,
        means=truth.means + jnp.asarray(rng.normal(0.0, 0.002, (1024, 3)) * active[:, None]),
        logit_opacities=truth.logit_opacities + jnp.asarray(rng.normal(0.0, 1.0, 1024) * active),
        rgb=jnp.clip(truth.rgb + jnp.asarray(rng.normal(0.0, 0.2, (1024, 3))), 0.0, 1.0) * active[:, None],
    )
    cams = [_camera(e, 32) for e in EYES]
    window = [_observed(truth, c) for c in cams]
    cap = pair_capacity(truth, stack_cameras(cams), headroom=2.0)
    coarse = MappingConfig(iterations=150, lr_means=1e-4, lr_rgb=5e-3, lr_logit_opacities=2e-2, lr_log_scales=1e-4)
    fine = MappingConfig(iterations=250, lr_means=1e-5, lr_rgb=5e-4, lr_logit_opacities=2e-3, lr_log_scales=1e-5)
    first = fit(start, lambda i: window, coarse, cap)
    second = fit(first.gaussians, lambda i: window, fine, cap)
    assert first.result == second.result == "max_steps_reached" and second.overflow == 0
    assert second.losses[-1] < first.losses[0] / 100.0
    # well observed: inside the wall's border (neighbors on every side) and with half a pixel's weight or
    # more, summed over the pixels, in every one of the four views
    seen = np.stack([np.asarray(render_features(truth, c, jnp.eye(1024)[:, :n])[1].sum((0, 1))) for c in cams])
    inner = np.all(np.abs(np.asarray(truth.means)[:n, :2]) < 0.5, axis=1)
    observed = inner & np.all(seen > 0.5, axis=0)
    assert observed.sum() >= 64
    err = np.linalg.norm(np.asarray(second.gaussians.means - truth.means)[:n], axis=1)
    err0 = np.linalg.norm(np.asarray(start.means - truth.means)[:n], axis=1)
    assert err0[observed].max() > 2e-3
    assert err[observed].max() < 1e-3


def test_window_rule():
    for view in range(4):
        assert window_views(0, view, 5, 3) == list(range(view + 1))
    picks = [window_views(7, 9, i, 3) for i in range(200)]
    assert all(len(p) == 4 and p[-1] == 9 and p[:-1] == sorted(set(p[:-1])) and max(p[:-1]) < 9 for p in picks)
    assert picks == [window_views(7, 9, i, 3) for i in range(200)]  # seeded, reproducible
    counts = np.bincount(np.concatenate([p[:-1] for p in picks]), minlength=9)
    assert counts.min() > 40  # every earlier view is drawn (600 draws over 9 views)
    assert window_views(8, 9, 0, 3) != window_views(7, 9, 0, 3) or window_views(8, 9, 1, 3) != window_views(7, 9, 1, 3)


# ----------------------------------------------------------------------------- the Mapper


def test_deterministic_and_resumable(tmp_path):
    """The same frames, config and seed give bitwise the same map; save, restore and continue equals it too."""
    frames = _frames(size=16, count=4)
    full = Mapper(SMALL, seed=3)
    for f in frames:
        full.add_frame(f)
    again = fit_views(frames, SMALL, seed=3)
    assert _same(full.gaussians, again)
    assert full.gaussians.floor is None  # no floor height, no labels

    part = Mapper(SMALL, seed=3)
    for f in frames[:2]:
        part.add_frame(f)
    part.save(tmp_path / "state.npz")
    resumed = Mapper.restore(tmp_path / "state.npz")
    assert resumed.config == SMALL and resumed.seed == 3 and len(resumed.frames) == 2
    assert _same(resumed.gaussians, part.gaussians)
    for f in frames[2:]:
        resumed.add_frame(f)
    assert _same(resumed.gaussians, full.gaussians)
    assert [s.losses for s in resumed.steps] == [s.losses for s in full.steps]
    assert [s.result for s in full.steps] == ["max_steps_reached"] * 4
    assert list(tmp_path.iterdir()) == [tmp_path / "state.npz"]  # no temporary file left


def test_one_compile_per_capacity_bucket(monkeypatch):
    """No retrace per iteration or per view: the loss is traced once per capacity bucket and pair table."""
    traces = []
    original = fitting.view_terms

    def counting(g, view, cap):
        traces.append((g.capacity, cap, view.rgb.shape))
        return original(g, view, cap)

    monkeypatch.setattr(fitting, "view_terms", counting)
    densify_renders = []
    mapper_module = importlib.import_module("raem_jax.mapping._mapper")

    def recording_render(g, camera, **kw):
        densify_renders.append((g.capacity, kw.get("pair_capacity")))
        return render(g, camera, **kw)

    monkeypatch.setattr(mapper_module, "render", recording_render)
    config = dataclasses.replace(SMALL, lr_means=SMALL.lr_means * 1.01)  # a config no other test compiled
    mapper = Mapper(config, seed=0)
    compiles = []

    def listener(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append((len(mapper.frames), duration))

    monitoring.register_event_duration_secs_listener(listener)
    try:
        for f in _frames(size=16, count=5):
            mapper.add_frame(f)
    finally:
        monitoring.unregister_event_duration_listener(listener)
    # once the bucket's programs exist (views 0 and 1), a view compiles nothing, though each adds
    # a new number of Gaussians and the window grows
    assert {view for view, _ in compiles} <= {0, 1}
    variants = {(s.capacity, s.pair_capacity) for s in mapper.steps}
    assert len(variants) == 1
    assert len(traces) == 1
    # the densify renders of views 1-4 use the bucket's pair table: one compiled render, not one per view
    assert len(densify_renders) == 4 and set(densify_renders) == variants


@pytest.mark.parametrize(
    "change, message",
    [
        # not frame-like at all (FrameLike, the annotation, refuses them too): add_frame's own error
        pytest.param(lambda f: Frame.__new__(Frame), "expected a Frame|rgb", marks=pytest.mark.own_checks),
        (lambda f: _Raw(f.rgb[:8], f.depth, f.camera), "rgb must be uint8 of shape"),
        (lambda f: _Raw(f.rgb.astype(np.float32) / 255, f.depth, f.camera), "rgb must be uint8"),
        (lambda f: _Raw(f.rgb, f.depth[:, :8], f.camera), "depth must have shape"),
        (lambda f: _Raw(f.rgb, np.where(f.depth > 0, np.nan, 0).astype(np.float32), f.camera), "NaN"),
        (lambda f: _Raw(f.rgb, -f.depth, f.camera), "non-negative"),
        (lambda f: _Raw(f.rgb, f.depth, _camera(EYES[0], 8)), "shape"),
        pytest.param(lambda f: "frame.png", "expected a Frame", marks=pytest.mark.own_checks),
    ],
)
def test_bad_frames_are_refused_and_leave_the_state(change, message):
    frames = _frames(size=16, count=1)
    mapper = Mapper(SMALL, seed=0)
    mapper.add_frame(frames[0])
    g, steps = mapper.gaussians, mapper.steps
    with pytest.raises(MappingError, match=message) as info:
        mapper.add_frame(change(frames[0]))
    assert "frame 1" in str(info.value)
    assert mapper.gaussians is g and mapper.steps == steps and len(mapper.frames) == 1


@dataclasses.dataclass
class _Raw:
    """A frame-like object that skips Frame's own checks (as a user's own type might)."""

    rgb: np.ndarray
    depth: np.ndarray
    camera: object


def test_nan_loss_names_view_and_iteration_and_keeps_the_map(monkeypatch):
    frames = _frames(size=16, count=2)
    mapper = Mapper(SMALL, seed=0)
    mapper.add_frame(frames[0])
    g = mapper.gaussians
    real = fitting.compiled_steps

    def poisoned(config, cap):
        steps = real(config, cap)
        calls = []

        def bad_step(g, state, evaluation):
            calls.append(1)
            g, state, loss, over, done = steps.step(g, state, evaluation)
            return g, state, loss * (jnp.nan if len(calls) == 3 else 1.0), over, done

        return fitting.Steps(steps.value_and_grad, steps.init, bad_step)

    monkeypatch.setattr(fitting, "compiled_steps", poisoned)
    with pytest.raises(MappingError, match=r"frame 1: the loss became nan at iteration 2"):
        mapper.add_frame(frames[1])
    assert mapper.gaussians is g and len(mapper.frames) == 1 and len(mapper.steps) == 1


def test_restore_refuses_other_files(tmp_path):
    with pytest.raises(MappingError, match="not found"):
        Mapper.restore(tmp_path / "missing.npz")
    (tmp_path / "x.npz").write_bytes(b"not a zip")
    with pytest.raises(MappingError, match="not a saved mapper"):
        Mapper.restore(tmp_path / "x.npz")
    with pytest.raises(MappingError, match="does not exist"):
        Mapper(SMALL).save(tmp_path / "nope" / "state.npz")


def test_version_1_files_continue_with_the_rules_they_ran(tmp_path):
    """A mapper file from before floor labels and refinement restores with SplaTAM's uncapped,
    unrefined rule (what it ran), unless its config names a cap; today's files keep their config."""
    import json

    Mapper(dataclasses.replace(SMALL, refine="naive"), seed=2, floor_height=0.25).save(tmp_path / "v2.npz")
    now = Mapper.restore(tmp_path / "v2.npz")
    assert (now.config.refine, now.config.densify_cap, now.floor_height, now.seed) == ("naive", 0.1, 0.25, 2)
    for extra, cap in (("", None), ("depth_error_cap = 0.2\n", 0.2)):
        with np.load(tmp_path / "v2.npz") as data:
            arrays = {k: data[k] for k in data.files if k != "g_floor"}
        meta = json.loads(str(arrays["meta"]))
        lines = [line for line in meta["config"].splitlines() if line.split(" = ")[0] not in ("depth_error_cap", "refine", "refine_factor", "floor_tolerance", "floor_max_tilt_deg")]
        meta.update(version=1, config="\n".join(lines) + "\n" + extra)
        del meta["floor_height"]
        arrays["meta"] = np.array(json.dumps(meta))
        np.savez(tmp_path / "v1.npz", **arrays)
        old = Mapper.restore(tmp_path / "v1.npz")
        assert (old.config.refine, old.config.densify_cap, old.floor_height, old.config.iterations) == ("off", cap, None, SMALL.iterations)


def test_config_from_toml_is_strict():
    cfg = load_config(MappingConfig, "iterations = 30\nlr_means = 1e-3\nwindow = 2\n")
    assert (cfg.iterations, cfg.lr_means, cfg.window, cfg.depth_weight) == (30, 1e-3, 2, 0.5)
    with pytest.raises(ConfigError, match="itertions"):
        load_config(MappingConfig, "itertions = 30\n")
    with pytest.raises(ConfigError, match="lr_rgb must be a finite number > 0"):
        load_config(MappingConfig, "lr_rgb = -1.0\n")
    with pytest.raises(ConfigError, match="min_opacity"):
        load_config(MappingConfig, "min_opacity = 1.5\n")
    defaults = MappingConfig()
    assert (defaults.iterations, defaults.depth_weight, defaults.lr_logit_opacities, defaults.lr_log_scales) == (60, 0.5, 0.05, 1e-3)
    assert (defaults.silhouette_threshold, defaults.depth_error_factor, defaults.min_opacity, defaults.adam_eps) == (0.5, 50.0, 0.005, 1e-15)


def test_densify_cap_and_refinement_settings():
    """The defaults (cap 0.1 m, refinement on), the TOML spelling of SplaTAM's plain uncapped rule, and
    the one-line errors naming the key."""
    from raem_jax import dump_config

    defaults = MappingConfig()
    assert (defaults.depth_error_cap, defaults.densify_cap, defaults.refine, defaults.refine_factor) == (0.1, 0.1, "supersede", 2.0)
    old = load_config(MappingConfig, 'depth_error_cap = "off"\nrefine = "off"\n')
    assert old.densify_cap is None and old.refine == "off"
    assert load_config(MappingConfig, dump_config(old)) == old  # the resolved config, written and read back
    assert MappingConfig(depth_error_cap=None) == MappingConfig(depth_error_cap=float("inf")) == dataclasses.replace(old, refine="supersede")
    assert load_config(MappingConfig, "depth_error_cap = 0.25\n").densify_cap == 0.25
    for text, key in (("refine_factor = 1.0", "refine_factor must be a finite number > 1"),
                      ("refine_factor = 0.5", "refine_factor"),
                      ('refine = "always"', "refine"),
                      ('depth_error_cap = "none"', "depth_error_cap"),
                      ("depth_error_cap = -0.1", "depth_error_cap"),
                      ("floor_tolerance = 0.0", "floor_tolerance"),
                      ("floor_max_tilt_deg = 90.0", "floor_max_tilt_deg")):
        with pytest.raises(ConfigError, match=key) as info:
            load_config(MappingConfig, text + "\n")
        assert "\n" not in str(info.value)


def _plane_gaussians(rng, n, cam, plane_z):
    """Centers around the plane z = plane_z, spread beyond the camera's image, sigmas from 1 to 40 cm."""
    origins, dirs = (np.asarray(x, np.float64) for x in cam.pixel_rays(normalize=False))
    h, w = cam.height, cam.width
    u, v = rng.uniform(-0.15 * w, 1.15 * w, n), rng.uniform(-0.15 * h, 1.15 * h, n)
    iu, iv = np.clip(u.astype(int), 0, w - 1), np.clip(v.astype(int), 0, h - 1)
    t = (plane_z - origins[iv, iu, 2]) / dirs[iv, iu, 2]
    means = origins[iv, iu] + t[:, None] * dirs[iv, iu]
    means[:, 2] += rng.uniform(-0.4, 0.4, n)
    return Gaussians.create(means, np.exp(rng.uniform(np.log(0.01), np.log(0.4), n)), capacity=n + 24, dtype=jnp.float64)


@pytest.mark.parametrize("rule", ["supersede", "naive"])
def test_superseded_by_matches_the_rule_written_per_gaussian(rule):
    """A tilted view of the plane z = 3: the rule of ``mapping.refine`` per Gaussian, with the plane's
    analytic normal (+z) and the pinhole projection written out, as the reference."""
    from raem_jax.mapping import superseded_by

    frame = _plane_frame([0.6, -0.4, 0.5], size=48)
    cam = frame.camera
    g = _plane_gaussians(np.random.default_rng(3), 1000, cam, 3.0).prune(np.arange(1024) % 9 > 0)
    got = superseded_by(g, frame, rule=rule, factor=2.0)
    w2c = np.asarray(cam.w2c, np.float64)
    f = float(cam.fx)
    means, sigmas, active = np.asarray(g.means, np.float64), np.asarray(g.sigmas, np.float64), np.asarray(g.active_bool)
    want = np.zeros(g.capacity, bool)
    for i in range(g.capacity):
        x, y, z = w2c[:3, :3] @ means[i] + w2c[:3, 3]
        if not active[i] or z <= cam.near:
            continue
        u, v, r = f * x / z + float(cam.cx), f * y / z + float(cam.cy), 3.0 * f * sigmas[i] / z
        if rule == "naive":
            inside = 0 <= u < 48 and 0 <= v < 48
        else:
            inside = r <= u <= 48 - r and r <= v <= 48 - r
        if not inside:
            continue
        d = float(frame.depth[int(v), int(u)])
        gap = abs(z - d) if rule == "naive" else abs(means[i, 2] - 3.0)
        want[i] = d > 0 and sigmas[i] > 2.0 * d / f and gap <= 2.0 * sigmas[i]
    assert 40 < want.sum() < active.sum() - 300  # superseded and kept ones of every kind
    np.testing.assert_array_equal(got, want)
    if rule == "supersede":  # on the plane, the naive rule also drops the Gaussians only partly in view
        on_plane = np.abs(means[:, 2] - 3.0) < 0.05
        assert (superseded_by(g, frame, rule="naive", factor=2.0) & ~got & on_plane).sum() > 10
    assert not superseded_by(g, frame, rule="off").any()
    with pytest.raises(ValueError, match="factor"):
        superseded_by(g, frame, factor=1.0)


# ----------------------------------------------------------------------------- quality and surface sampling


def _plane_frame(eye, size=64, plane_z=3.0, fov_deg=60.0, rgb=128) -> Frame:
    """A view of the plane z = plane_z (world), its z-depth from the exact ray-plane intersection."""
    cam = look_at(eye, [0.0, 0.0, plane_z], up=[0.0, -1.0, 0.0], width=size, height=size, fov_deg=fov_deg)
    origins, dirs = (np.asarray(x, np.float64) for x in cam.pixel_rays(normalize=False))
    depth = (plane_z - origins[..., 2]) / dirs[..., 2]  # the ray parameter of a unit-z direction is z-depth
    return Frame(np.full((size, size, 3), rgb, np.uint8), np.where(depth > 0, depth, 0.0).astype(np.float32), cam)


def _plane_cosine(frame: Frame, training, visible=None) -> np.ndarray:
    """The reference: max over the training views whose image holds the point of |z - c_z| / |x - c| (normal +z)."""
    origins, dirs = (np.asarray(x, np.float64) for x in frame.camera.pixel_rays(normalize=False))
    points = origins + dirs * np.asarray(frame.depth, np.float64)[..., None]
    best = np.zeros(frame.depth.shape)
    for k, t in enumerate(training):
        uv, z = (np.asarray(x, np.float64) for x in t.camera.project(jnp.asarray(points)))
        u, v = np.floor(uv[..., 0]).astype(int), np.floor(uv[..., 1]).astype(int)
        inside = (z > 0) & (u >= 0) & (u < t.camera.width) & (v >= 0) & (v < t.camera.height)
        if visible is not None:
            inside &= visible[k][np.clip(v, 0, t.camera.height - 1), np.clip(u, 0, t.camera.width - 1)]
        ray = points - np.asarray(t.camera.position, np.float64)
        cos = np.abs(ray[..., 2]) / np.linalg.norm(ray, axis=-1)
        best = np.where(inside, np.maximum(best, cos), best)
    return best


def test_surface_points_project_to_their_pixel_centers_at_their_depth():
    frame = _plane_frame([0.4, -0.2, 0.3], size=32)
    points = surface_points(frame)
    uv, z = (np.asarray(x) for x in frame.camera.project(jnp.asarray(points)))
    v, u = np.mgrid[0:32, 0:32]
    np.testing.assert_allclose(uv, np.stack([u + 0.5, v + 0.5], -1), atol=1e-4)
    np.testing.assert_allclose(z, frame.depth, rtol=1e-5)
    np.testing.assert_allclose(points[..., 2], 3.0, atol=1e-5)


def test_normals_at_a_depth_edge_keep_their_own_surface():
    """Two fronto-parallel planes (3 m left, 2 m right): +-z everywhere, the edge columns included."""
    cam = look_at([0.0, 0.0, 0.0], [0.0, 0.0, 3.0], up=[0.0, -1.0, 0.0], width=32, height=32, fov_deg=60.0)
    depth = np.full((32, 32), 3.0, np.float32)
    depth[:, 16:] = 2.0
    depth[0, 0] = 0.0  # a pixel without depth: no point, no normal
    n = surface_normals(Frame(np.zeros((32, 32, 3), np.uint8), depth, cam))
    assert np.isnan(n[0, 0]).all()
    ok = ~np.isnan(n[..., 0])
    assert ok.sum() == 32 * 32 - 1
    np.testing.assert_allclose(np.abs(n[ok][:, 2]), 1.0, atol=1e-6)


def test_surface_sampling_of_a_plane_is_the_most_frontal_view_cosine():
    held = _plane_frame([0.5, 0.3, 0.2])
    training = [_plane_frame([0.0, 0.0, 0.0]), _plane_frame([-2.5, 0.0, 1.5]), _plane_frame([0.0, 2.8, 2.2])]
    got = surface_sampling(held, training)
    want = _plane_cosine(held, training)
    assert (want == 0).any() and (want > 0.9).any() and ((want > 0) & (want < 0.6)).any()  # unseen, frontal and grazing pixels
    # pixels whose point lands within half a pixel of a training view's border may round either way
    assert np.mean(np.abs(got - want) < 2e-5) > 0.995  # float32 depth and rays in the reference
    # each view alone, and the views as a set (the max)
    singles = [surface_sampling(held, [t]) for t in training]
    np.testing.assert_array_equal(got, np.maximum.reduce(singles))


def test_surface_sampling_respects_occlusion_and_depth_agreement():
    held = _plane_frame([0.3, 0.1, 0.4])
    front = _plane_frame([0.0, 0.0, 0.0])
    depth = front.depth.copy()
    plate = np.zeros(depth.shape, bool)
    plate[16:40, 20:48] = True
    depth[plate] = 1.5  # a plate 1.5 m ahead hides that part of the plane from this view
    occluded = Frame(front.rgb, depth, front.camera)
    got = surface_sampling(held, [occluded])
    want = _plane_cosine(held, [occluded], visible=[~plate])
    assert (want == 0).sum() > (_plane_cosine(held, [front]) == 0).sum() + 300
    assert np.mean(np.abs(got - want) < 2e-5) > 0.995  # float32 depth and rays in the reference
    # a training depth 10 cm off everywhere saw none of these points (default tolerance 1 cm + 2 % of z)
    shifted = Frame(front.rgb, front.depth + np.float32(0.1 + 0.02 * 3.0), front.camera)
    assert not surface_sampling(held, [shifted]).any()
    assert surface_sampling(held, [shifted], atol=0.2).max() > 0.9
    with pytest.raises(ValueError, match="atol"):
        surface_sampling(held, [front], atol=-0.01)


def test_view_quality_against_numpy():
    g = _wall(sigma=0.06, dtype=jnp.float32)
    cam = _camera([0.1, 0.0, 0.0], 24, fov_deg=30.0)
    out = render(g, cam)
    rgb, depth, sil = (np.asarray(x, np.float64) for x in (out.rgb, out.depth, out.silhouette))
    rgb8 = np.clip(np.round(rgb * 255.0 + 3.0), 0, 255).astype(np.uint8)
    observed = np.where(sil > 0.7, depth + 0.01, 0.0).astype(np.float32)
    frame = Frame(rgb8, observed, cam)
    where = np.zeros((24, 24), bool)
    where[:, :12] = True
    for covered_only, sel in ((False, np.ones((24, 24), bool)), (True, sil > 0.5)):
        for mask in (None, where):
            s = sel if mask is None else sel & mask
            valid = s & (observed > 0)
            q = view_quality(g, frame, covered_only=covered_only, where=mask)
            assert (q.color_pixels, q.depth_pixels) == (s.sum(), valid.sum())
            np.testing.assert_allclose(q.psnr, -10 * np.log10(np.mean((rgb[s] - rgb8[s] / 255.0) ** 2)), rtol=1e-5)
            np.testing.assert_allclose(q.depth_l1, np.mean(np.abs(depth - observed)[valid]), rtol=1e-4)
            np.testing.assert_allclose(q.expected_depth_l1, np.mean(np.abs(depth / np.maximum(sil, 1e-12) - observed)[valid]), rtol=1e-4)
            np.testing.assert_allclose(q.relative_depth_l1, np.mean(np.abs(depth - observed)[valid] / observed[valid]), rtol=1e-4)
    empty = view_quality(g, frame, where=np.zeros((24, 24), bool))
    assert empty.color_pixels == empty.depth_pixels == 0 and np.isnan(empty.psnr) and np.isnan(empty.depth_l1) and np.isnan(empty.relative_depth_l1)
    with pytest.raises(ValueError, match="where must have the frame's shape"):
        view_quality(g, frame, where=np.ones((3, 3), bool))


# ----------------------------------------------------------------------------- floor labels

#: Low cameras looking across the floor of the procedural ``default`` room: the far floor is seen
#: at grazing angles (incidence down to a few degrees).
GRAZING = [([0.6, 0.5, 0.35], [3.6, 3.2, 0.0]), ([3.6, 2.0, 0.25], [0.3, 2.2, 0.0]), ([2.0, 3.6, 0.4], [2.2, 0.2, 0.05])]


@pytest.fixture(scope="module")
def grazing_frames():
    from raem_jax.groundtruth import RGBDRenderer
    from raem_jax.scenes import procedural

    scene = procedural("default")
    cams = [look_at(eye, target, width=64, height=64) for eye, target in GRAZING]
    with RGBDRenderer(scene) as gt:
        return scene, [Frame(*gt.render(c), c) for c in cams]


def _ray_floor(scene, camera):
    """Independent reference: whether each pixel's center ray first hits one of the mesh's floor faces."""
    from raem_jax.scenes._geometry import first_hits

    origins, dirs = (np.asarray(x, np.float64).reshape(-1, 3) for x in camera.pixel_rays(normalize=False))
    _, face = first_hits(scene.mesh, origins, dirs)
    floor = (face >= 0) & scene.floor_faces()[np.maximum(face, 0)]
    return floor.reshape(camera.height, camera.width)


def _edge(classes):
    """Pixels whose 3 x 3 neighbourhood (clipped at the border) holds both classes."""
    h, w = classes.shape
    pad = np.pad(classes, 1, mode="edge")
    near = np.stack([pad[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w] for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
    return near.any(0) & ~near.all(0)


def test_floor_pixels_are_the_pixels_whose_rays_hit_floor_faces(grazing_frames):
    """The label from depth (at the floor's height, facing up) against ray casting the mesh, on a
    floor seen at grazing angles; they may differ only at edge pixels (a neighbour of the other class)."""
    from raem_jax.mapping import floor_pixels

    scene, frames = grazing_frames
    for frame in frames:
        got = floor_pixels(frame, scene.floor_height)
        want = _ray_floor(scene, frame.camera)
        assert want.sum() > 1500 and (~want & (frame.depth > 0)).sum() > 800  # floor and obstacles in view
        differ = got != want
        assert not (differ & ~_edge(want)).any()
        assert differ.sum() <= 0.01 * want.sum()
    # grazing: the far floor is seen within 10 degrees of the surface
    rays = np.asarray(frames[0].camera.pixel_rays()[1], np.float64)
    assert (np.abs(rays[..., 2])[_ray_floor(scene, frames[0].camera)] < np.sin(np.deg2rad(10))).sum() > 100
    # the tolerance and the tilt: a floor 10 cm off is not floor; obstacles' sides at floor height
    # are floor only once the tilt admits vertical normals
    assert not floor_pixels(frames[0], scene.floor_height + 0.1, tolerance=0.05).any()
    assert floor_pixels(frames[0], scene.floor_height, max_tilt_deg=89.0).sum() > floor_pixels(frames[0], scene.floor_height).sum()
    with pytest.raises(ValueError, match="tolerance"):
        floor_pixels(frames[0], 0.0, tolerance=-1.0)


@pytest.fixture(scope="module")
def floor_mapper(grazing_frames):
    """The grazing views mapped with the defaults and the scene's floor height, 60 iterations each."""
    scene, frames = grazing_frames
    mapper = Mapper(MappingConfig(), seed=0, floor_height=scene.floor_height)
    for frame in frames:
        mapper.add_frame(frame)
    return mapper


def test_floor_labels_keep_floor_splats_out_of_the_risk_after_fitting(floor_mapper, grazing_frames, tmp_path):
    """After 60 iterations per grazing view: no floor-labelled Gaussian is an obstacle, whatever its
    center's height; the Gaussians near the floor and away from obstacles are labelled; those on
    obstacles are not. The labels survive save / restore and the PLY round trip."""
    from raem_jax import risk
    from raem_jax.groundtruth import surface_distance
    from raem_jax.ply import load_ply, save_ply

    scene, _ = grazing_frames
    g = floor_mapper.gaussians
    active, floor = np.asarray(g.active_bool), np.asarray(g.floor_bool)
    means = np.asarray(g.means, np.float64)
    obstacles = np.asarray(risk.obstacle_mask(g, scene.floor_height))
    assert floor[active].sum() > 3000 and not (floor & obstacles).any()
    # labelled splats that the height rule alone would count: lift them 0.2 m, still no obstacle
    lifted = dataclasses.replace(g, means=g.means + jnp.asarray(np.where(floor[:, None], [0.0, 0.0, 0.2], 0.0), g.dtype))
    assert not (np.asarray(lifted.floor_bool) & np.asarray(risk.obstacle_mask(lifted, scene.floor_height))).any()
    assert np.asarray(risk.obstacle_mask(lifted, None))[floor & active].all()  # no floor rule: every one counts
    clearance = surface_distance(scene, means)  # to the obstacles (the mesh without its floor faces)
    low = active & (np.abs(means[:, 2] - scene.floor_height) < 0.03) & (clearance > 0.08)
    assert low.sum() > 3000 and floor[low].mean() > 0.999  # all but edge pixels' Gaussians (measured: 1 of 4,600)
    on_obstacles = active & (clearance < 0.02) & (means[:, 2] > scene.floor_height + 0.1)
    assert on_obstacles.sum() > 500 and not floor[on_obstacles].any()
    assert np.abs(means[floor & active, 2] - scene.floor_height).max() < 0.05 + 0.06  # tolerance + 3 views' drift
    floor_mapper.save(tmp_path / "floor.npz")
    back = Mapper.restore(tmp_path / "floor.npz")
    assert back.floor_height == scene.floor_height and _same(back.gaussians, g)
    save_ply(tmp_path / "floor.ply", g)
    np.testing.assert_array_equal(np.asarray(load_ply(tmp_path / "floor.ply").floor_bool), floor[active])
    assert Mapper(SMALL).floor_height is None
    # labels off: the same frame densifies the same Gaussians, none labelled
    unlabelled = Mapper(dataclasses.replace(SMALL, floor_labels=False), floor_height=scene.floor_height)
    assert unlabelled.floor_height is None
    unlabelled.add_frame(grazing_frames[1][0])
    assert unlabelled.gaussians.floor is None or not np.asarray(unlabelled.gaussians.floor_bool).any()


# ----------------------------------------------------------------------------- refinement: a close view


def _closeup_bench():
    """``benchmarks/closeup_refinement.py``, whose scripted views the test and the benchmark share."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "closeup_refinement.py"
    spec = importlib.util.spec_from_file_location("closeup_refinement", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _waypoint_w2(g, scene, k):
    """W2 at waypoint k and the sigma of its AV@R-closest obstacle Gaussian (truth N(d_hat, 1e-3^2))."""
    from raem_jax import metrics, risk
    from raem_jax.groundtruth import surface_distance

    _, index = risk.path_risk(scene.path, g, eps=0.1, obstacle_mask=risk.obstacle_mask(g, scene.floor_height))
    i = int(np.asarray(index)[k])
    mu = float(np.linalg.norm(np.asarray(g.means, np.float64)[i] - scene.path[k]))
    sigma = float(np.asarray(g.sigmas)[i])
    return float(metrics.w2_normal(mu, sigma, surface_distance(scene, scene.path)[k], 1e-3)), sigma


def _closeup_case(name):
    """A first view from 3.2 m of the obstacle nearest the critical waypoint, then one from 0.7 m,
    128 x 128, the Mapper's defaults: the waypoint's W2 falls by half or more and its AV@R-closest
    Gaussian is within 2 x the close view's pixel footprint."""
    from raem_jax.groundtruth import RGBDRenderer
    from raem_jax.scenes import procedural

    scene = procedural(name)
    k, q, far_cam, close_cam = _closeup_bench().closeup_cameras(scene, far=3.2, near=0.7, size=128)
    assert np.linalg.norm(np.asarray(far_cam.position) - q) >= 3.0 and np.linalg.norm(np.asarray(close_cam.position) - q) < 1.0
    with RGBDRenderer(scene) as gt:
        far, close = (Frame(*gt.render(c), c) for c in (far_cam, close_cam))
    mapper = Mapper(seed=0, floor_height=scene.floor_height)
    mapper.add_frame(far)
    w2_far, sigma_far = _waypoint_w2(mapper.gaussians, scene, k)
    step = mapper.add_frame(close)
    w2_close, sigma_close = _waypoint_w2(mapper.gaussians, scene, k)
    _, depth = close_cam.project(jnp.asarray(q))
    footprint = float(depth) / float(close_cam.fx)  # the close view's pixel footprint at the obstacle point
    assert step.superseded > 0
    assert w2_close <= 0.5 * w2_far, (w2_far, w2_close)
    assert sigma_close <= 2.0 * footprint < sigma_far, (sigma_far, sigma_close, footprint)


def test_a_close_view_refines_the_critical_waypoints_estimate():
    _closeup_case("kitchen")


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in importlib.import_module("raem_jax.scenes").suite() if n != "kitchen"])
def test_a_close_view_refines_the_critical_waypoints_estimate_in_every_room(name):
    _closeup_case(name)
