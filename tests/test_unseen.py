"""Unseen space near the path and the candidates' coverage of it, against NumPy ray marching (brute force).

The reference marches every ray in float64 NumPy, one sample at a time: the first surface from the
dense reference renderer of ``tests/helpers.py`` (not the code under test), the box and the samples
by the documented rule, and the observed test against every captured depth map written out again.
"""

import numpy as np
import pytest

from helpers import dense_numpy
from raem_jax import unseen
from test_fisher import _scene, _shifted


def _observed_np(x, cams, depths, margin):
    for c, d in zip(cams, depths):
        w2c = np.asarray(c.w2c, np.float64)
        pc = w2c[:3, :3] @ x + w2c[:3, 3]
        if pc[2] <= c.near:
            continue
        u = np.floor(float(c.fx) * pc[0] / pc[2] + float(c.cx))
        v = np.floor(float(c.fy) * pc[1] / pc[2] + float(c.cy))
        if not (0 <= u < c.width and 0 <= v < c.height):
            continue
        dd = d[int(v), int(u)]
        if (dd > 0 and pc[2] <= dd + margin) or (dd == 0 and pc[2] < c.far):
            return True
    return False


def _near_np(x, path, radius):
    segs = zip(path[:-1], path[1:]) if len(path) > 1 else [(path[0], path[0])]
    for a, b in segs:
        ab = b - a
        t = 0.0 if ab @ ab == 0 else np.clip((x - a) @ ab / (ab @ ab), 0, 1)
        if np.linalg.norm(x - (a + t * ab)) <= radius:
            return True
    return False


def _coverage_np(g, cand, path, cams, depths, radius, voxel, margin, rays, method):
    lo = path.min(0) - radius
    dims = np.ceil((path.max(0) + radius - lo) / voxel - 1e-9).astype(int)
    hi = lo + voxel * dims
    step = voxel / 2
    n_samples = int(np.ceil(np.linalg.norm(hi - lo) / step))
    img = dense_numpy(g, cand)
    w2c = np.asarray(cand.w2c, np.float64)
    rot, pos = w2c[:3, :3], -w2c[:3, :3].T @ w2c[:3, 3]
    h, w = cand.height, cand.width
    counted = 0
    for iy in np.floor((np.arange(rays) + 0.5) * h / rays).astype(int):
        for ix in np.floor((np.arange(rays) + 0.5) * w / rays).astype(int):
            sil = img[iy, ix, 4]
            z_surf = img[iy, ix, 3] / sil if sil >= 0.5 else np.inf
            dc = np.array([(ix + 0.5 - float(cand.cx)) / float(cand.fx), (iy + 0.5 - float(cand.cy)) / float(cand.fy), 1.0])
            dc /= np.linalg.norm(dc)
            d = rot.T @ dc
            t_in, t_out = cand.near / dc[2], z_surf / dc[2]
            for a in range(3):
                if d[a] != 0:
                    ta, tb = (lo[a] - pos[a]) / d[a], (hi[a] - pos[a]) / d[a]
                    t_in, t_out = max(t_in, min(ta, tb)), min(t_out, max(ta, tb))
                elif not lo[a] <= pos[a] <= hi[a]:
                    t_out = -np.inf
            for j in range(n_samples):
                t = t_in + (j + 0.5) * step
                if t >= t_out:
                    break
                x = pos + t * d
                if method == "grid":
                    idx = np.floor((x - lo) / voxel).astype(int)
                    if np.any(idx < 0) or np.any(idx >= dims):
                        continue
                    x = lo + voxel * (idx + 0.5)
                if _near_np(x, path, radius) and not _observed_np(x, cams, depths, margin):
                    counted += 1
                    break
    return counted / rays**2


@pytest.fixture(scope="module")
def setup():
    g = _scene(seed=11)
    cams = [_shifted(0.0), _shifted(0.4, 0.2)]
    rng = np.random.default_rng(0)
    depths = rng.uniform(1.8, 3.5, (2, 32, 32))
    depths[0, :10] = 0.0  # no hit: seen through up to far
    depths[1, :, :6] = 1.0  # a near surface hides what lies behind it
    cands = [_shifted(-0.6), _shifted(0.2, -0.3), _shifted(0.7, 0.4)]
    path = np.array([[-0.3, 0.1, 2.2], [0.2, -0.2, 2.8], [0.6, 0.3, 3.3]])
    return g, cams, depths, cands, path


@pytest.mark.parametrize("method", ["grid", "direct"])
@pytest.mark.parametrize("radius,voxel", [(0.6, 0.1), (0.3, 0.07)])
def test_coverage_equals_numpy_ray_marching(setup, method, radius, voxel):
    g, cams, depths, cands, path = setup
    got = unseen.coverage_scores(g, cands, path, cams, depths, radius=radius, voxel=voxel, rays=12, method=method, chunk=2)
    want = [_coverage_np(g, c, path, cams, depths, radius, voxel, unseen.MARGIN, 12, method) for c in cands]
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert 0 < min(want) and max(want) < 1


def test_grid_and_observed_test_by_hand(setup):
    g, cams, depths, _, path = setup
    grid = unseen.unseen_grid(path, cams, depths, radius=0.5, voxel=0.1)
    centers = np.asarray(grid.centers).reshape(-1, 3)
    near = np.array([_near_np(x, path, 0.5) for x in centers])
    seen = np.array([_observed_np(x, cams, depths, unseen.MARGIN) for x in centers])
    np.testing.assert_array_equal(np.asarray(grid.near).reshape(-1), near)
    np.testing.assert_array_equal(np.asarray(grid.unseen).reshape(-1), near & ~seen)
    np.testing.assert_array_equal(unseen.observed(centers, cams, depths), seen)
    assert 0 < grid.unseen.sum() < grid.near.sum()
    # every view that sees nothing observes nothing; one that hits nothing sees through up to far
    np.testing.assert_array_equal(unseen.observed(centers, cams[:1], np.full((1, 32, 32), 1e-3), margin=0.0), False)
    inside = unseen.observed(centers, cams[:1], np.zeros((1, 32, 32)))
    assert np.all(np.asarray(inside) == np.array([_observed_np(x, cams[:1], np.zeros((1, 32, 32)), 0.05) for x in centers]))


@pytest.mark.own_checks
def test_argument_errors(setup):
    g, cams, depths, cands, path = setup
    with pytest.raises(ValueError, match="depths must have shape"):
        unseen.coverage_scores(g, cands, path, cams, depths[:1])
    with pytest.raises(ValueError, match="depths must be finite"):
        unseen.unseen_grid(path, cams, -depths)
    with pytest.raises(ValueError, match="radius"):
        unseen.unseen_grid(path, cams, depths, radius=0.0)
    with pytest.raises(ValueError, match="method"):
        unseen.coverage_scores(g, cands, path, cams, depths, method="voxels")
    with pytest.raises(ValueError, match="rays"):
        unseen.coverage_scores(g, cands, path, cams, depths, rays=64)
    with pytest.raises(ValueError, match="path"):
        unseen.unseen_grid(np.zeros((0, 3)), cams, depths)
