"""Ground truth: pyrender RGB-D against trimesh ray casting, exact distances, free space."""

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from raem_jax import scenes
from raem_jax.camera import Camera, look_at, unstack_cameras
from raem_jax.candidates import sample_candidate_cameras
from raem_jax.groundtruth import RGBDRenderer, free_space, supported, surface_distance
from raem_jax.scenes import _geometry as geometry

#: Three small real meshes vendored from pybullet_data (zlib license: tests/data/meshes/LICENSE).
MESHES = Path(__file__).resolve().parent / "data" / "meshes"


@pytest.fixture(scope="module")
def scene():
    return scenes.procedural("default")


@pytest.fixture(scope="module")
def renderer(scene):
    with RGBDRenderer(scene) as r:
        yield r


def frustum_faces(mesh: trimesh.Trimesh, cam: Camera, u0=0, u1=None, v0=0, v1=None) -> np.ndarray:
    """Faces not entirely outside one side of the view frustum of pixel columns u0:u1, rows v0:v1."""
    u1 = cam.width if u1 is None else u1
    v1 = cam.height if v1 is None else v1
    pc = np.asarray(mesh.vertices) @ np.asarray(cam.rotation).T + np.asarray(cam.translation)
    x, y, z = (pc[:, i][np.asarray(mesh.faces)] for i in range(3))
    fx, fy, cx, cy = (float(v) for v in (cam.fx, cam.fy, cam.cx, cam.cy))
    outside = (
        np.all(z <= 0, 1)
        | np.all(x < (u0 - cx) / fx * z, 1)
        | np.all(x > (u1 - cx) / fx * z, 1)
        | np.all(y < (v0 - cy) / fy * z, 1)
        | np.all(y > (v1 - cy) / fy * z, 1)
    )
    return np.nonzero(~outside)[0]


def raycast_depth(mesh: trimesh.Trimesh, cam: Camera, tile: int = 16):
    """z-depth (H, W) along Camera.pixel_rays by trimesh ray casting (0 = miss) and the hit faces.

    The image is cast in tiles, each against the faces inside its own sub-frustum (exact culling),
    which keeps trimesh's per-ray candidate lists short.
    """
    o, d = cam.pixel_rays(normalize=False)  # unit camera-z directions: ray parameter = z-depth
    o, d = np.asarray(o), np.asarray(d)
    t = np.full((cam.height, cam.width), np.inf)
    face = np.full((cam.height, cam.width), -1, dtype=np.int64)
    for v0 in range(0, cam.height, tile):
        for u0 in range(0, cam.width, tile):
            v1, u1 = min(v0 + tile, cam.height), min(u0 + tile, cam.width)
            keep = frustum_faces(mesh, cam, u0, u1, v0, v1)
            if len(keep) == 0:
                continue
            sub = trimesh.Trimesh(mesh.vertices, np.asarray(mesh.faces)[keep], process=False)
            tt, ff = geometry.first_hits(sub, o[v0:v1, u0:u1].reshape(-1, 3), d[v0:v1, u0:u1].reshape(-1, 3))
            t[v0:v1, u0:u1] = tt.reshape(v1 - v0, u1 - u0)
            face[v0:v1, u0:u1] = np.where(ff >= 0, keep[np.maximum(ff, 0)], -1).reshape(v1 - v0, u1 - u0)
    t = np.where((face >= 0) & (t >= cam.near) & (t <= cam.far), t, 0.0)
    return t, face


def assert_consistent(depth, ref, what=""):
    hit, ref_hit = depth > 0, ref > 0
    agree = np.mean(hit == ref_hit)
    assert agree > 0.99, f"{what}: hit/miss agree on only {agree:.4f} of pixels"
    both = hit & ref_hit
    assert both.sum() > 0.05 * depth.size, f"{what}: too few hits to compare"
    rel = np.abs(depth[both].astype(np.float64) - ref[both]) / ref[both]
    assert np.median(rel) < 1e-4, f"{what}: median relative depth error {np.median(rel):.2e}"
    return float(np.median(rel))


def tilted_floor_views(scene, size=64):
    """Views of the bare floor at 30-60 degree pitch and odd yaws (the case the depth offset breaks)."""
    c = np.array([2.0, 2.0, scene.floor_height])
    cams = []
    for yaw, pitch, h in ((20.0, 35.0, 1.2), (137.0, 50.0, 1.6), (250.0, 60.0, 0.9)):
        fwd = np.array([np.cos(np.deg2rad(yaw)) * np.cos(np.deg2rad(pitch)),
                        np.sin(np.deg2rad(yaw)) * np.cos(np.deg2rad(pitch)), -np.sin(np.deg2rad(pitch))])
        eye = c + np.array([0, 0, h]) - fwd * 0.3
        cams.append(look_at(eye, eye + fwd, width=size, height=size, fov_deg=70.0))
    return cams


# --------------------------------------------------------------------------- renderer
def test_render_shapes_dtypes_and_reuse(renderer):
    for w, h in ((64, 64), (96, 48), (64, 64)):
        cam = look_at([1.0, 1.0, 1.5], [3.0, 3.0, 0.3], width=w, height=h)
        rgb, depth = renderer.render(cam)
        assert rgb.shape == (h, w, 3) and rgb.dtype == np.uint8
        assert depth.shape == (h, w) and depth.dtype == np.float32
        assert np.all(depth >= 0) and np.all(np.isfinite(depth))


def test_depth_offset_measured_is_a_subpixel_sample(renderer):
    du, dv = renderer.depth_offset
    assert abs(du) <= 0.5 and abs(dv) <= 0.5


def test_depth_matches_raycasting_random_poses(scene, renderer):
    cams = unstack_cameras(sample_candidate_cameras(scene, 4, seed=3, width=64, height=64, aim="anchor"))
    cams += tilted_floor_views(scene)
    for i, cam in enumerate(cams):
        _, depth = renderer.render(cam)
        ref, _ = raycast_depth(scene.mesh, cam)
        assert_consistent(depth, ref, f"view {i}")


def test_depth_offset_correction_is_needed_on_tilted_floor(scene, renderer):
    """Rendering without the measured shift is measurably wrong (so the consistency test can fail)."""
    if max(abs(o) for o in renderer.depth_offset) < 1e-3:
        pytest.skip("this driver samples depth at the pixel center: no shift to undo")
    cam = tilted_floor_views(scene)[0]
    ref, _ = raycast_depth(scene.mesh, cam)
    saved = renderer.depth_offset
    try:
        renderer.depth_offset = (0.0, 0.0)
        _, depth = renderer.render(cam)
    finally:
        renderer.depth_offset = saved
    both = (depth > 0) & (ref > 0)
    assert np.median(np.abs(depth[both] - ref[both]) / ref[both]) > 1e-3


def test_color_is_the_face_color_at_the_true_principal_point(scene, renderer):
    """Unlit colors equal the mesh's face colors where a pixel's 3x3 neighbourhood lies in one face."""
    cam = look_at([2.0, 3.2, 1.2], [2.1, 4.0, 1.0], width=48, height=48, fov_deg=30.0)
    rgb, _ = renderer.render(cam)
    _, face = raycast_depth(scene.mesh, cam)
    same = face >= 0
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= np.roll(face, (dy, dx), (0, 1)) == face
    same[[0, -1], :] = False
    same[:, [0, -1]] = False
    assert same.sum() > 300
    colors = np.asarray(scene.mesh.visual.face_colors)[:, :3].astype(int)
    err = np.abs(rgb[same].astype(int) - colors[face[same]])
    assert np.percentile(err, 99) <= 2, f"color differs from the face color by up to {err.max()}"


def test_texture_shows_in_color(renderer):
    cam = look_at([1.0, 1.0, 1.5], [3.0, 3.0, 0.0], width=64, height=64)
    rgb, depth = renderer.render(cam)
    lum = rgb[depth > 0].astype(float).mean(-1)
    assert lum.std() > 8.0, "surfaces look flat: no photometric texture"


def test_lit_mode_renders(scene):
    with RGBDRenderer(scene, lighting="lit") as r:
        cam = look_at([1.0, 1.0, 1.5], [3.0, 3.0, 0.3], width=48, height=48)
        rgb, depth = r.render(cam)
    assert rgb.mean() > 20 and (depth > 0).mean() > 0.5


def test_render_rejects_bad_cameras(renderer):
    cam = look_at([1.0, 1.0, 1.5], [3.0, 3.0, 0.3], width=32, height=32)
    bad = Camera(cam.fx, cam.fy, cam.cx, cam.cy, 32, 32, np.diag([2.0, 2.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="rigid"):
        renderer.render(bad)
    with pytest.raises(ValueError, match="NaN"):
        Camera(cam.fx, cam.fy, cam.cx, cam.cy, 32, 32, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="batch"):
        renderer.render(sample_candidate_cameras(scenes.procedural(), 2, width=32, height=32))
    with pytest.raises(ValueError, match="lighting"):
        RGBDRenderer(scenes.procedural(), lighting="sunny")


def test_render_many(scene, renderer):
    cams = sample_candidate_cameras(scene, 3, seed=1, width=32, height=32)
    rgb, depth = renderer.render_many(cams)
    assert rgb.shape == (3, 32, 32, 3) and depth.shape == (3, 32, 32)
    rgb0, depth0 = renderer.render(unstack_cameras(cams)[0])
    np.testing.assert_array_equal(depth[0], depth0)


@pytest.mark.parametrize(
    "file,up", [("table/table.obj", "z"), ("duck/duck.obj", "y"), ("kiva_shelf/pod_lowres.stl", "y")]
)
def test_real_meshes_depth_matches_raycasting(file, up):
    scene = scenes.load_scene(MESHES / file, up=up)
    center = scene.bounds.mean(0)
    size = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    rng = np.random.default_rng(0)
    with RGBDRenderer(scene) as r:
        for k in range(3):
            az, el = rng.uniform(0, 2 * np.pi), rng.uniform(-0.3, 1.0)
            eye = center + 0.9 * size * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
            cam = look_at(eye, center + rng.normal(0, 0.05 * size, 3), width=64, height=64, fov_deg=60.0)
            rgb, depth = r.render(cam)
            ref, _ = raycast_depth(scene.mesh, cam)
            assert_consistent(depth, ref, f"{file} view {k}")
            if file.endswith(".obj"):  # textured: the texture, not the flat grey of the .mtl
                assert rgb[depth > 0].std() > 5.0


def test_pyrender_quirk_back_faces_have_depth():
    """A single triangle pair facing away from the camera still has depth (DEPTH_ONLY would cull it)."""
    quad = trimesh.Trimesh([[-1, -1, 0], [-1, 1, 0], [1, 1, 0], [1, -1, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
    assert quad.face_normals[0, 2] < 0  # faces down, away from a camera above
    s = scenes.Scene("quad", quad, np.zeros((0, 3)), -1.0)
    with RGBDRenderer(s) as r:
        cam = look_at([0.1, -0.2, 2.0], [0.0, 0.0, 0.0], up=(0, 1, 0), width=32, height=32, fov_deg=40.0)
        _, depth = r.render(cam)
    ref, _ = raycast_depth(quad, cam)
    assert (depth > 0).mean() == 1.0
    assert_consistent(depth, ref, "back-facing quad")


def test_pyrender_quirk_closing_one_renderer_keeps_others(scene, renderer):
    cam = look_at([1.0, 1.0, 1.5], [3.0, 3.0, 0.3], width=32, height=32)
    _, before = renderer.render(cam)
    other = RGBDRenderer(scene)
    other.render(cam)
    other.close()
    other.close()  # idempotent
    with pytest.raises(ValueError, match="closed"):
        other.render(cam)
    _, after = renderer.render(cam)  # pyrender's own delete() would have terminated the EGL display
    np.testing.assert_array_equal(before, after)
    assert np.isfinite(renderer._scene.bounds).all()  # np.infty path avoided: bounds precomputed


# --------------------------------------------------------------------------- distances
def test_surface_distance_against_dense_samples(scene):
    obstacles = scene.obstacle_mesh()
    samples, _ = trimesh.sample.sample_surface_even(obstacles, 400_000, seed=1)
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(0.2, 3.8, 40), rng.uniform(0.2, 3.8, 40), rng.uniform(0.05, 2.4, 40)])
    pts = np.vstack([pts, scene.path])
    exact = surface_distance(scene, pts)
    brute, _ = cKDTree(samples).query(pts)  # the exact nearest sample
    # samples lie on the surface: never closer than the exact distance, and within their spacing of it
    assert np.all(exact <= brute + 1e-9)
    assert np.max(brute - exact) < 0.03


def test_surface_distance_exact_on_a_box():
    box = trimesh.creation.box((2.0, 2.0, 2.0))
    floor = trimesh.Trimesh([[-9, -9, -5], [9, -9, -5], [9, 9, -5], [-9, 9, -5]], [[0, 1, 2], [0, 2, 3]])
    s = scenes.Scene("box", trimesh.util.concatenate([box, floor]), np.zeros((0, 3)), -5.0)
    pts = np.array([[3.0, 0.0, 0.0], [2.0, 2.0, 0.0], [0.0, 0.0, 0.5], [2.0, 3.0, 3.0], [0.0, 0.0, -4.0]])
    expected = np.array([2.0, np.sqrt(2.0), 0.5, np.sqrt(1 + 4 + 4), 3.0])
    np.testing.assert_allclose(surface_distance(s, pts), expected, atol=1e-12)
    with_floor = surface_distance(s, pts, include_floor=True)
    assert with_floor[-1] == pytest.approx(1.0)
    assert surface_distance(s, pts.reshape(5, 1, 3)).shape == (5, 1)


def test_floor_faces_left_out(scene):
    p = np.array([[2.0, 2.0, 0.3]])
    assert surface_distance(scene, p, include_floor=True)[0] == pytest.approx(0.3, abs=1e-9)
    assert surface_distance(scene, p)[0] > 1.0
    # a slab of 4 cm on the floor is all floor faces (the floor margin of 0.05 m, docs/method.md#risk)
    slab = trimesh.creation.box((1, 1, 0.04), transform=trimesh.transformations.translation_matrix((0, 0, 0.02)))
    wall = trimesh.creation.box((0.1, 1, 1), transform=trimesh.transformations.translation_matrix((3, 0, 0.5)))
    s = scenes.Scene("slab", trimesh.util.concatenate([slab, wall]), np.zeros((0, 3)), 0.0)
    assert surface_distance(s, [[0.0, 0.0, 0.3]])[0] == pytest.approx(np.hypot(2.95, 0.0), abs=1e-9)


def test_surface_distance_rejects_nan(scene):
    with pytest.raises(ValueError, match="NaN"):
        surface_distance(scene, [[np.nan, 0.0, 0.0]])
    with pytest.raises(ValueError, match="shape"):
        surface_distance(scene, [[1.0, 2.0]])


def test_free_space_and_support(scene):
    pts = np.array([[2.0, 2.0, 1.0], [0.1, 2.0, 1.0], [-1.0, 2.0, 1.0], [0.55, 3.45, 1.2], [2.0, 2.0, 0.1]])
    np.testing.assert_array_equal(free_space(scene, pts, 0.2), [True, False, True, True, False])
    # outside the room and above the table there is no floor right below
    np.testing.assert_array_equal(supported(scene, pts), [True, True, False, False, True])
    with pytest.raises(ValueError, match="clearance"):
        free_space(scene, pts, -1.0)

