"""The Gaussian scene pytree (docs/method.md#gaussian-scene): capacity buckets, active mask, gradients and optax updates."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax import monitoring

from raem_jax import Gaussians, bucket_capacity
from raem_jax.gaussians import INACTIVE_LOGIT, quat_to_rotmat


def scene(n, seed=0):
    rng = np.random.default_rng(seed)
    return Gaussians.create(rng.normal(size=(n, 3)), rng.uniform(0.01, 0.1, n), rng.uniform(0.1, 0.9, n), rng.uniform(0, 1, (n, 3)))


@pytest.mark.parametrize("n,cap", [(0, 1024), (1, 1024), (1024, 1024), (1025, 2048), (5000, 8192)])
def test_bucket_capacity(n, cap):
    assert bucket_capacity(n) == cap


def test_create_values_and_errors():
    g = Gaussians.create([[0, 0, 1.0]], 0.05, 0.8, [[0.2, 0.3, 0.4]])
    assert float(g.sigmas[0]) == pytest.approx(0.05) and float(g.opacities[0]) == pytest.approx(0.8)
    with pytest.raises(ValueError, match="sigmas"):
        Gaussians.create([[0, 0, 1.0]], -0.1)
    with pytest.raises(ValueError, match="opacities"):
        Gaussians.create([[0, 0, 1.0]], 0.1, 1.0)
    with pytest.raises(ValueError, match="NaN"):
        Gaussians(jnp.array([[np.nan, 0, 0]]), jnp.zeros(1), jnp.zeros(1), jnp.zeros((1, 3)))
    with pytest.raises(ValueError, match="shape"):
        Gaussians(jnp.zeros((2, 3)), jnp.zeros(3), jnp.zeros(2), jnp.zeros((2, 3)))


def test_append_prune_compact_keep_order_and_buckets():
    a, b = scene(700, 1), scene(500, 2)
    ab = a.with_capacity(1024).append(b)
    assert ab.capacity == 2048 and ab.num_active == 1200
    np.testing.assert_allclose(ab.means[:700], a.means)
    np.testing.assert_allclose(ab.means[700:1200], b.means)
    assert float(ab.logit_opacities[1500]) == INACTIVE_LOGIT
    keep = np.arange(2048) % 2 == 0
    pruned = ab.prune(keep)
    assert pruned.num_active == 600 and pruned.capacity == 2048
    compact = pruned.compact()
    assert compact.capacity == 1024 and compact.num_active == 600
    np.testing.assert_allclose(compact.means[:350], a.means[::2])
    small = scene(10).prune_transparent(0.5)
    np.testing.assert_array_equal(np.asarray(small.active_bool), np.asarray(scene(10).opacities >= 0.5))


@pytest.mark.parametrize("anisotropic", [False, True])
def test_with_capacity_on_the_host_equals_the_traced_padding(anisotropic):
    g = scene(37, 3).prune(np.arange(37) % 3 > 0)
    if anisotropic:
        rng = np.random.default_rng(4)
        g = dataclasses.replace(g, log_scales_xyz=jnp.asarray(rng.normal(size=(37, 3))), quats=jnp.asarray(rng.normal(size=(37, 4))))
    host = g.with_capacity(64)
    traced = jax.jit(lambda g: g.with_capacity(64))(g)
    for a, b in zip(jax.tree.leaves(host), jax.tree.leaves(traced), strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert scene(5).with_capacity(8).num_active == 5  # no mask given: all active, padding inactive


def test_append_and_compact_of_new_sizes_compile_nothing():
    # the mapper appends a new size every view: host copies, no XLA program per shape
    events = []

    def listener(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            events.append(duration)

    base = scene(300, 5).with_capacity(1024)
    keep = np.arange(1024) % 5 > 0
    base.prune(keep)  # pruning is elementwise on the fixed capacity: compiled once, here
    monitoring.register_event_duration_secs_listener(listener)
    try:
        for n in (101, 102, 257):
            merged = base.append(scene(n, n)).prune(keep).compact()
            assert merged.capacity == 1024 and merged.num_active == sum(i % 5 > 0 for i in range(300 + n))
    finally:
        monitoring.unregister_event_duration_listener(listener)
    assert events == []
    np.testing.assert_array_equal(np.asarray(merged.means[:4]), np.asarray(base.means[1:5]))


def test_grad_and_adam_leave_the_mask_alone():
    g = scene(8).with_capacity(16)

    def loss(g):
        return jnp.sum((g.means**2).sum(1) * g.mask) + jnp.sum(g.rgb * g.mask[:, None])

    grads = jax.grad(loss)(g)
    assert float(jnp.abs(grads.active).max()) == 0.0
    assert float(jnp.abs(grads.means[8:]).max()) == 0.0
    opt = optax.adam(1e-2)
    state = opt.init(g)
    updates, state = opt.update(grads, state, g)
    g2 = optax.apply_updates(g, updates)
    np.testing.assert_array_equal(np.asarray(g2.active), np.asarray(g.active))
    assert not np.allclose(np.asarray(g2.means[:8]), np.asarray(g.means[:8]))


def test_anisotropic_covariance_against_rotation_of_a_diagonal():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    ls = np.log(rng.uniform(0.01, 0.2, (5, 3)))
    g = Gaussians(jnp.zeros((5, 3)), jnp.asarray(ls.mean(1)), jnp.zeros(5), jnp.zeros((5, 3)), None, jnp.asarray(ls), jnp.asarray(q))
    cov = np.asarray(g.covariances())
    for i in range(5):
        R = np.asarray(quat_to_rotmat(jnp.asarray(q[i : i + 1])))[0]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(cov[i], R @ np.diag(np.exp(2 * ls[i])) @ R.T, atol=1e-14)
    with pytest.raises(ValueError, match="together"):
        Gaussians(jnp.zeros((5, 3)), jnp.zeros(5), jnp.zeros(5), jnp.zeros((5, 3)), None, jnp.asarray(ls), None)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_dtype_is_kept(dtype):
    g = Gaussians.create(np.zeros((3, 3)), 0.1, dtype=dtype).with_capacity(1024)
    assert g.dtype == dtype and g.mask.dtype == dtype
    assert g.astype(jnp.float32).dtype == jnp.float32


# ----------------------------------------------------------------------------- floor labels


def test_floor_labels_follow_their_gaussians():
    """Each Gaussian's label (here: center x > 0, a property of the Gaussian itself) stays with it
    through padding (host and traced), pruning, compaction, appends and dtype casts."""
    rng = np.random.default_rng(7)
    means = rng.normal(size=(40, 3))

    def labelled(g):  # the reference: a Gaussian's label is read off its own center
        return np.asarray(g.means)[:, 0] > 0

    g = Gaussians.create(means, 0.05, floor=means[:, 0] > 0)
    assert g.floor.dtype == g.dtype and np.array_equal(np.asarray(g.floor_bool), labelled(g))
    padded = g.with_capacity(64)
    assert not np.asarray(padded.floor_bool)[40:].any()
    traced = jax.jit(lambda g: g.with_capacity(64))(g)
    np.testing.assert_array_equal(np.asarray(traced.floor), np.asarray(padded.floor))
    kept = padded.prune(np.arange(64) % 3 > 0).compact()
    act = np.asarray(kept.active_bool)
    np.testing.assert_array_equal(np.asarray(kept.floor_bool)[act], labelled(kept)[act])
    # appending an unlabelled scene labels its Gaussians not floor, either way round
    other, n = scene(30, 8), kept.num_active
    after = kept.append(other)
    np.testing.assert_array_equal(np.asarray(after.floor_bool)[: n + 30], np.r_[labelled(after)[:n], np.zeros(30, bool)])
    before = other.append(kept)
    np.testing.assert_array_equal(np.asarray(before.floor_bool)[: n + 30], np.r_[np.zeros(30, bool), labelled(before)[30 : n + 30]])
    assert other.floor is None and not np.asarray(other.floor_bool).any()
    np.testing.assert_array_equal(np.asarray(kept.astype(jnp.float32).floor_bool), np.asarray(kept.floor_bool))
    with pytest.raises(ValueError, match="floor labels"):
        Gaussians.create(means, 0.05, floor=np.full(40, 0.5))
    with pytest.raises(ValueError, match="floor must have shape"):
        Gaussians(g.means, g.log_scales, g.logit_opacities, g.rgb, floor=jnp.zeros(3))


def test_grad_and_adam_leave_the_floor_labels_alone():
    g = Gaussians.create(np.random.default_rng(1).normal(size=(8, 3)), 0.05, floor=np.arange(8) % 2).with_capacity(16)

    def loss(g):  # a loss that reads the labels: their gradient is still stopped
        return jnp.sum((g.means**2).sum(1) * g.mask * (1.0 + g.floor_bool))

    grads = jax.grad(loss)(g)
    assert float(jnp.abs(grads.floor).max()) == 0.0
    opt = optax.adam(1e-2)
    updates, _ = opt.update(grads, opt.init(g), g)
    np.testing.assert_array_equal(np.asarray(optax.apply_updates(g, updates).floor), np.asarray(g.floor))
