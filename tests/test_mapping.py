"""Mapping initialization: unprojected Gaussians land on the observed surface."""

import numpy as np
import pytest

from raem_jax import look_at, render
from raem_jax.mapping import unproject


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
    np.testing.assert_allclose(np.asarray(g.sigmas), depth[vv, uu][ok] / float(cam.fx), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g.rgb), rgb[vv, uu][ok] / 255.0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(g.opacities), 0.5)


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


def test_bad_input():
    cam = look_at([0, 0, 1], [0, 1, 1], width=8, height=8)
    with pytest.raises(ValueError, match="do not match"):
        unproject(np.zeros((8, 8, 3)), np.ones((4, 8)), cam)
    with pytest.raises(ValueError, match="stride"):
        unproject(np.zeros((8, 8, 3)), np.ones((8, 8)), cam, stride=0)
