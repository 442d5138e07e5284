"""Candidate poses: positions in free space, random headings with the content rule, the anchored rule."""

from pathlib import Path

import jax
import numpy as np
import pytest
from scipy import stats

from raem_jax import scenes
from raem_jax.candidates import _closest_on_polyline, _first_hits_within, content_share, sample_candidate_cameras
from raem_jax.groundtruth import RGBDRenderer, supported, surface_distance
from raem_jax.scenes import FLOOR_MARGIN
from raem_jax.scenes import _geometry as geometry


@pytest.fixture(scope="module")
def scene():
    return scenes.procedural("default")


def _forward(cams) -> np.ndarray:
    return np.asarray(cams.rotation, np.float64)[:, 2]


def _yaw_pitch(cams) -> tuple[np.ndarray, np.ndarray]:
    f = _forward(cams)
    return np.arctan2(f[:, 1], f[:, 0]), np.degrees(np.arcsin(np.clip(f[:, 2], -1.0, 1.0)))


def _check_candidates(scene, cams, n, anchor_xy_dist, radius, aim):
    assert cams.batch_shape == (n,)
    pos = np.asarray(cams.position)
    assert np.all(anchor_xy_dist(pos[:, :2]) <= radius + 1e-9)
    h = pos[:, 2] - scene.floor_height
    assert np.all((h >= 0.5) & (h <= 2.0))
    assert np.all(surface_distance(scene, pos, include_floor=True) >= 0.2)
    assert np.all(supported(scene, pos))
    rot = np.asarray(cams.rotation)
    np.testing.assert_allclose(rot[:, 0, 2], 0.0, atol=1e-12)  # image x horizontal
    assert np.all(rot[:, 1, 2] < 0)  # image down points down: up as close to +z as possible
    if aim == "anchor":  # the optical axis hits the surface it was aimed at
        _, face = geometry.first_hits(scene.mesh, pos, _forward(cams))
        assert np.all(face >= 0)


# --------------------------------------------------------------------------- positions, seeding
@pytest.mark.parametrize("aim", ["random", "anchor"])
def test_candidates_near_path(scene, aim):
    cams = sample_candidate_cameras(scene, 25, seed=0, width=32, height=32, aim=aim)
    _check_candidates(scene, cams, 25, lambda xy: _closest_on_polyline(scene.path, xy)[0], 2.0, aim)
    again = sample_candidate_cameras(scene, 25, seed=np.random.default_rng(0), width=32, height=32, aim=aim)
    np.testing.assert_array_equal(np.asarray(cams.w2c), np.asarray(again.w2c))
    other = sample_candidate_cameras(scene, 25, seed=1, width=32, height=32, aim=aim)
    assert not np.allclose(np.asarray(cams.w2c), np.asarray(other.w2c))


@pytest.mark.parametrize("aim", ["random", "anchor"])
def test_candidates_near_point_with_jax_key(scene, aim):
    point = np.array([2.0, 2.0, 1.0])
    cams = sample_candidate_cameras(scene, 10, around=point, radius=1.0, seed=jax.random.key(7), width=32, height=32, aim=aim)
    _check_candidates(scene, cams, 10, lambda xy: np.linalg.norm(xy - point[:2], axis=1), 1.0, aim)
    raw = sample_candidate_cameras(scene, 10, around=point, radius=1.0, seed=jax.random.PRNGKey(7), width=32, height=32, aim=aim)
    np.testing.assert_array_equal(np.asarray(cams.w2c), np.asarray(raw.w2c))  # the same key, typed or raw
    with RGBDRenderer(scene) as r:
        _, depth = r.render_many(cams)
    assert (depth > 0).mean() > 0.5


# Cameras of the anchored rule as the code before the random headings gave them (commit eb34776; n = 20, 32 x 32,
# float64), saved by that commit's code. The anchored rule must keep reproducing them, to float64 rounding: the
# last bits of NumPy's vectorized trigonometry differ across CPUs (their SIMD paths), so a hash of the bytes did not
# hold from one machine to the next.
RECORDED = [("default", "path", 3), ("default", (2.0, 2.0, 1.0), 5), ("office", "path", 0), ("office", (4.0, 3.0, 1.0), 11)]
ANCHOR_CAMERAS = Path(__file__).parent / "data" / "anchor_cameras_eb34776.npz"


@pytest.mark.parametrize("name,around,seed", RECORDED)
def test_anchor_rule_reproduces_recorded_cameras(name, around, seed):
    cams = sample_candidate_cameras(scenes.procedural(name), 20, around=around, seed=seed, width=32, height=32, aim="anchor")
    w2c = np.asarray(cams.w2c)
    assert w2c.dtype == np.float64
    with np.load(ANCHOR_CAMERAS) as recorded:
        np.testing.assert_allclose(w2c, recorded[f"{name}-{seed}"], rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- random headings
@pytest.mark.parametrize("name", ["default", "office"])
def test_random_headings_are_uniform(name):
    """With the content rule off, yaw is uniform on the circle and pitch uniform in pitch_deg (KS tests)."""
    cams = sample_candidate_cameras(scenes.procedural(name), 500, seed=4, width=16, height=16, min_content=0.0)
    yaw, pitch = _yaw_pitch(cams)
    assert stats.kstest((yaw % (2 * np.pi)) / (2 * np.pi), "uniform").pvalue > 1e-3
    assert np.all((pitch >= -30.0 - 1e-9) & (pitch <= 10.0 + 1e-9))
    assert stats.kstest((pitch + 30.0) / 40.0, "uniform").pvalue > 1e-3


@pytest.mark.parametrize("pitch_deg", [(-20.0, -10.0), (5.0, 15.0), (-12.0, -12.0)])
def test_pitch_follows_pitch_deg(scene, pitch_deg):
    cams = sample_candidate_cameras(scene, 40, seed=2, width=16, height=16, pitch_deg=pitch_deg, min_content=0.0)
    _, pitch = _yaw_pitch(cams)
    lo, hi = pitch_deg
    assert np.all((pitch >= lo - 1e-9) & (pitch <= hi + 1e-9))
    if hi > lo:  # spread over the range, not one value
        assert pitch.max() - pitch.min() > 0.7 * (hi - lo)


def test_stage2_headings_spread_where_anchored_ones_converge(scene):
    """Around one point, aimed candidates look one way; random ones keep their yaw spread (with the content rule)."""
    center = np.asarray(scene.obstacle_mesh().vertices).mean(0)
    r = {aim: sample_candidate_cameras(scene, 200, around=center, seed=3, width=16, height=16, aim=aim)
         for aim in ("random", "anchor")}
    resultant = {aim: abs(np.mean(np.exp(1j * _yaw_pitch(c)[0]))) for aim, c in r.items()}
    assert resultant["random"] < 0.2 < 0.5 < resultant["anchor"]
    assert stats.chisquare(np.histogram(_yaw_pitch(r["random"])[0], 8, (-np.pi, np.pi))[0]).pvalue > 1e-3


# --------------------------------------------------------------------------- the content rule
def _pyrender_share(scene, cams, depth_max: float) -> np.ndarray:
    """Share of each view's pixels whose pyrender depth is valid, within depth_max, and on obstacle surface.

    A pixel's surface point above the floor band (floor height + margin) is on an obstacle; in the
    band it may be the floor or an obstacle's foot, told apart by its distance to the obstacle surface.
    """
    with RGBDRenderer(scene) as r:
        _, depth = r.render_many(cams)
    c = cams
    u = np.arange(c.width) + 0.5
    v = np.arange(c.height) + 0.5
    x = (u[None, :] - float(c.cx[0])) / float(c.fx[0]) * depth
    y = (v[:, None] - float(c.cy[0])) / float(c.fy[0]) * depth
    cam_pts = np.stack([x, y, depth], -1)  # (C, H, W, 3) camera frame
    rot, t = np.asarray(c.rotation, np.float64), np.asarray(c.translation, np.float64)
    world = np.einsum("cji,chwj->chwi", rot, cam_pts - t[:, None, None, :])  # R^T (p - t)
    valid = (depth > 0) & (depth >= c.near) & (depth <= depth_max)
    band = valid & (world[..., 2] <= scene.floor_height + FLOOR_MARGIN)
    ok = valid & ~band
    ok[band] = surface_distance(scene, world[band]) < 2e-3  # pyrender depth is good to 1e-4 relative
    return ok.reshape(len(depth), -1).mean(1)


def _around(sc, where):
    return np.asarray(sc.obstacle_mesh().vertices).mean(0) if where == "center" else where


# The corridor's ends and the hall's middle give views with little content within 5 m.
CONTENT_CASES = [("corridor", "path"), ("hall", "center")]


@pytest.mark.parametrize("name,where", CONTENT_CASES)
def test_content_share_matches_pyrender_depth(name, where):
    """An 8 x 8 camera's pixel centers are the ray grid: pyrender's depth of them gives the same share."""
    sc = scenes.procedural(name)
    cams = sample_candidate_cameras(sc, 120, around=_around(sc, where), seed=5, width=8, height=8, min_content=0.0)
    grid = content_share(sc, np.asarray(cams.position), _forward(cams), width=8, height=8, content_depth=5.0)
    ref = _pyrender_share(sc, cams, 5.0)
    diff = np.abs(grid - ref)
    assert np.mean(diff == 0) >= 0.95 and diff.max() <= 1 / 64 + 1e-12, f"up to {diff.max() * 64:.0f} of 64 rays differ"
    clear = np.abs(ref - 0.125) > 4 / 64
    assert np.sum(clear & (ref < 0.125)) >= 3 and np.sum(clear & (ref > 0.125)) >= 3  # both sides occur
    np.testing.assert_array_equal((grid >= 0.125)[clear], (ref >= 0.125)[clear])


@pytest.mark.parametrize("name,where", CONTENT_CASES)
def test_kept_views_see_content_in_pyrender(name, where):
    """Every kept random heading sees obstacle surface within content_depth on 1/8 of its image or more."""
    sc = scenes.procedural(name)
    around = _around(sc, where)
    cams = sample_candidate_cameras(sc, 60, around=around, seed=6, width=8, height=8)
    assert np.all(_pyrender_share(sc, cams, 5.0) >= 0.125 - 1 / 64)
    full = sample_candidate_cameras(sc, 20, around=around, seed=6, width=48, height=48)  # the rule at a finer image
    assert np.mean(_pyrender_share(sc, full, 5.0) >= 0.125 - 0.05) >= 0.9


@pytest.mark.parametrize("name", ["default", "two_rooms"])
def test_grid_ray_cast_matches_trimesh(name):
    """The grid walk finds the same first hits within t_max as trimesh's ray casting."""
    sc = scenes.procedural(name)
    rng = np.random.default_rng(8)
    lo, hi = sc.bounds
    origins = rng.uniform(lo + 0.3, hi - 0.3, (600, 3))
    origins[:100, 2] = hi[2] + rng.uniform(0.5, 2.0, 100)  # above the mesh: the walk starts where rays enter its box
    directions = rng.normal(size=(600, 3)) * rng.uniform(0.3, 2.0, (600, 1))
    directions[:100, 2] = -np.abs(directions[:100, 2]) - 0.5
    directions[100:106] = np.vstack([np.eye(3), -np.eye(3)])  # axis-aligned: a zero step on two axes
    t, face = _first_hits_within(sc, origins, directions, 2.5)
    t_ref, face_ref = geometry.first_hits(sc.mesh, origins, directions)
    hit = t_ref <= 2.5
    assert 100 < hit.sum() < 590 and 20 < hit[:100].sum()
    np.testing.assert_array_equal(np.isfinite(t), hit)
    np.testing.assert_allclose(t[hit], t_ref[hit], rtol=0, atol=1e-9)
    assert np.mean(face[hit] == face_ref[hit]) > 0.99  # others: a shared edge, either face is first


# --------------------------------------------------------------------------- errors
BAD = [
    (dict(aim="sideways"), "aim"),
    (dict(pitch_deg=(-100.0, 10.0)), "pitch_deg"),
    (dict(pitch_deg=(10.0, -10.0)), "pitch_deg"),
    (dict(pitch_deg=(0.0, 95.0)), "pitch_deg"),
    (dict(pitch_deg=(90.0, 90.0)), "pitch_deg"),
    (dict(min_content=1.5), "min_content"),
    (dict(min_content=-0.1), "min_content"),
    (dict(min_content=float("nan")), "min_content"),
    (dict(content_depth=0.0), "content_depth"),
    (dict(content_depth=-1.0), "content_depth"),
    (dict(radius=-1.0), "radius"),
    (dict(heights=(2.0, 1.0)), "heights"),
]


class _Untouchable:
    """A scene stand-in that fails on any use: the argument checks must come first."""

    def __getattr__(self, name):
        raise AssertionError(f"the scene was used ({name}) before the arguments were checked")


@pytest.mark.own_checks
@pytest.mark.parametrize("kwargs,match", BAD)
def test_bad_arguments_are_named_before_any_work(kwargs, match):
    with pytest.raises(ValueError, match=match) as err:
        sample_candidate_cameras(_Untouchable(), 3, **kwargs)
    assert "\n" not in str(err.value)


def test_candidates_bad_scene_or_anchor(scene):
    with pytest.raises(ValueError, match="around"):
        sample_candidate_cameras(scene, 3, around=[np.nan, 0, 0])
    no_path = scenes.Scene("no_path", scene.mesh, np.zeros((0, 3)), scene.floor_height)
    with pytest.raises(ValueError, match="no path"):
        sample_candidate_cameras(no_path, 3)
    for aim in ("random", "anchor"):
        with pytest.raises(ValueError, match="found only"):  # a point far outside the scene
            sample_candidate_cameras(scene, 3, around=[50.0, 50.0, 1.0], radius=1.0, max_rounds=1, aim=aim)
