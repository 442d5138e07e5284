"""Each backend-specific fast path of ``raem_jax._backend`` agrees with the plain version beside it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from raem_jax import _backend, fisher, risk
from raem_jax.camera import look_at


def test_sort_keys_equals_the_plain_sort():
    keys = jnp.asarray(np.random.default_rng(0).integers(0, 2**32 - 1, 5000, dtype=np.uint32))
    np.testing.assert_array_equal(jax.jit(_backend.sort_keys_host)(keys), _backend.sort_keys_plain(keys))


@pytest.mark.parametrize("host", [True, False])
def test_sort_keys_takes_the_path_that_host_sort_names(monkeypatch, host):
    """``HOST_SORT`` (``RAEM_HOST_SORT``) picks the host sort on the CPU or the plain sort everywhere."""
    monkeypatch.setattr(_backend, "HOST_SORT", host)
    keys = np.random.default_rng(8).integers(0, 2**32 - 1, (2, 911), dtype=np.uint32)
    lowered = jax.jit(lambda k: _backend.sort_keys(k)).lower(keys)  # a fresh function: traced now
    assert ("python_cpu_callback" in lowered.as_text()) == (host and jax.default_backend() == "cpu")
    np.testing.assert_array_equal(lowered.compile()(keys), np.sort(keys, axis=-1))


@pytest.mark.parametrize("host", [True, False])
def test_use_host_sort_sets_the_path_of_what_is_traced_next(monkeypatch, host):
    """``use_host_sort``: a sweep worker's sort, set at run time before it traces anything."""
    monkeypatch.setattr(_backend, "HOST_SORT", not host)  # restored afterwards
    _backend.use_host_sort(host)
    assert _backend.HOST_SORT is host
    keys = np.random.default_rng(3).integers(0, 2**32 - 1, (2, 77), dtype=np.uint32)
    lowered = jax.jit(lambda k: _backend.sort_keys(k)).lower(keys)
    assert ("python_cpu_callback" in lowered.as_text()) == (host and jax.default_backend() == "cpu")


@pytest.mark.parametrize("value, want", [("1", True), ("0", False), ("yes", None), ("", None)])
def test_host_sort_setting_is_1_or_0(value, want):
    if want is None:
        with pytest.raises(ValueError, match="RAEM_HOST_SORT must be 1 .* or 0 .*got"):
            _backend._host_sort_setting(value)
    else:
        assert _backend._host_sort_setting(value) is want


def test_a_render_is_the_same_with_either_sort(monkeypatch):
    """The whole renderer (its tile binning and depth order) gives bitwise the same images with either sort."""
    from raem_jax import Gaussians, render

    rng = np.random.default_rng(9)
    g = Gaussians.create(np.c_[rng.uniform(-1, 1, (300, 2)), rng.uniform(3, 5, 300)], 0.15, 0.6, rng.uniform(size=(300, 3)))
    cam = look_at([0, 0, 0], [0, 0, 1], [0, -1, 0], width=40, height=32)
    out = {}
    for host in (not _backend.HOST_SORT, _backend.HOST_SORT):  # the process's own setting traced last
        monkeypatch.setattr(_backend, "HOST_SORT", host)
        jax.clear_caches()  # the choice is made when a function is traced
        out[host] = render(g, cam)
    assert float(out[True].silhouette.mean()) > 0.1  # the Gaussians cover part of the view
    for a, b in zip(jax.tree.leaves(out[True]), jax.tree.leaves(out[False])):
        np.testing.assert_array_equal(a, b)


def test_spatial_argsort_equals_the_plain_argsort():
    codes = jnp.asarray(np.random.default_rng(1).permutation(3000).astype(np.uint32))  # distinct: one order
    np.testing.assert_array_equal(_backend.spatial_argsort(codes), _backend.spatial_argsort_plain(codes))
    np.testing.assert_array_equal(jax.jit(_backend.spatial_argsort)(codes), _backend.spatial_argsort_plain(codes))


def test_spatial_argsort_breaks_ties_by_index_as_the_plain_argsort():
    codes = jnp.asarray(np.random.default_rng(6).integers(0, 40, 5000).astype(np.uint32))  # many ties
    np.testing.assert_array_equal(_backend.spatial_argsort(codes), _backend.spatial_argsort_plain(codes))
    np.testing.assert_array_equal(_backend.spatial_argsort(codes), np.argsort(np.asarray(codes), kind="stable"))


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_run_chunks_equals_one_after_the_other(workers):
    call = lambda k: jnp.arange(4.0) * k  # noqa: E731
    got = _backend.run_chunks(call, 5, workers)
    for k, x in enumerate(got):
        np.testing.assert_array_equal(x, call(k))


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the host sort is the CPU lowering")
def test_host_sort_callback_sorts_numpy_buffers(monkeypatch):
    """The CPU callback gets XLA's buffers as NumPy arrays and calls nothing in JAX (no device_put)."""
    seen = []

    def spy(keys):
        seen.append(type(keys))
        return (np.sort(keys, axis=-1),)

    monkeypatch.setattr(_backend, "_numpy_sort", spy)
    keys = np.random.default_rng(4).integers(0, 2**32 - 1, (3, 1237), dtype=np.uint32)  # a shape lowered only here
    lowered = jax.jit(_backend.sort_keys_host).lower(keys)
    assert "python_cpu_callback" in lowered.as_text()
    np.testing.assert_array_equal(lowered.compile()(keys), np.sort(keys, axis=-1))
    assert seen == [np.ndarray]


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_host_sort_batches_along_any_axis(axis):
    keys = np.random.default_rng(5).integers(0, 2**32 - 1, (4, 5, 6), dtype=np.uint32)
    got = jax.jit(jax.vmap(_backend.sort_keys_host, axis, axis))(keys)
    np.testing.assert_array_equal(got, np.sort(keys, axis=1 if axis == 2 else 2))  # each example's last axis


@pytest.mark.parametrize("workers", [2, 4])
def test_chunks_with_host_sorts_in_flight_finish(workers):
    """As many computations in flight as the CPU pool has threads (2 cores), or more, each with host sorts: all finish, in order."""
    import threading

    sort_rows = jax.jit(lambda k: jax.lax.map(_backend.sort_keys_host, k) + jnp.uint32(1))
    keys = [np.random.default_rng(k).integers(0, 2**31, (3, 50_000), dtype=np.uint32) for k in range(6)]
    done = {}
    thread = threading.Thread(target=lambda: done.setdefault("got", _backend.run_chunks(lambda k: sort_rows(keys[k]), 6, workers)), daemon=True)
    thread.start()
    thread.join(timeout=300)
    assert "got" in done, "chunks in flight did not finish (a host callback waiting on XLA's pool?)"
    for got, k in zip(done["got"], keys):
        np.testing.assert_array_equal(got, np.sort(k, axis=-1) + 1)


def test_rounding_pins_agree_with_the_plain_zero():
    rng = np.random.default_rng(2)
    wp = rng.uniform(-1, 1, (7, 3))
    means, sigmas = rng.uniform(-2, 2, (300, 3)), rng.uniform(0.01, 0.2, 300)
    p = jnp.asarray(wp)
    assert float(_backend.rounding_zero(p)) == 0.0 and float(_backend.rounding_zero(p, pin=False)) == 0.0
    pinned = risk.path_risk(wp, means, sigmas, method="brute")
    old = _backend.PIN_ROUNDING
    try:
        _backend.PIN_ROUNDING = False
        jax.clear_caches()
        plain = risk.path_risk(wp, means, sigmas, method="brute")
    finally:
        _backend.PIN_ROUNDING = old
        jax.clear_caches()
    np.testing.assert_allclose(pinned[0], plain[0], rtol=1e-12)
    np.testing.assert_array_equal(pinned[1], plain[1])


def test_fisher_strips_equal_the_whole_view():
    # the strips path (two concurrent strips) against the plain whole-view diagonal
    rng = np.random.default_rng(3)
    from raem_jax import Gaussians

    g = Gaussians.create(np.c_[rng.uniform(-1, 1, (40, 2)), rng.uniform(2.5, 3.5, 40)], 0.1, 0.6, rng.uniform(size=(40, 3)))
    cam = fisher.canonical_camera(look_at([0, 0, 0], [0, 0, 1], [0, -1, 0], width=32, height=32), g.dtype)
    assert fisher._views.strips(cam, 2) is not None
    split = fisher.view_fisher_diagonal(g, cam)
    whole = fisher._view_diagonal_jit(g, cam, 0.0, fisher.resolve_pair_capacity("t", g, cam, None), False)
    np.testing.assert_allclose(fisher.pack_parameters(split), whole, rtol=1e-10, atol=1e-12 * float(jnp.max(whole)))
