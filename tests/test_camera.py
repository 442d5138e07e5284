"""Camera conventions (docs/method.md#conventions): look_at, projection, pixel rays, OpenGL conversion, stacking."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from raem_jax import Camera, look_at, stack_cameras, unstack_cameras
from raem_jax.camera import OPENGL_FROM_OPENCV


@pytest.mark.parametrize("seed", range(4))
def test_look_at_axes_and_intrinsics(seed):
    rng = np.random.default_rng(seed)
    eye, target = rng.normal(size=3), rng.normal(size=3) + [3.0, 0, 0]
    cam = look_at(eye, target, width=64, height=48, fov_deg=70.0)
    R = np.asarray(cam.rotation)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) > 0  # right-handed
    forward = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(R[2], forward, atol=1e-12)  # camera z looks at the target
    up_image = -R[1]  # image up is camera -y
    # image up is the unit vector closest to world up among those orthogonal to forward
    up_proj = np.array([0, 0, 1.0]) - forward[2] * forward
    np.testing.assert_allclose(up_image, up_proj / np.linalg.norm(up_proj), atol=1e-12)
    np.testing.assert_allclose(np.asarray(cam.position), eye, atol=1e-12)
    assert float(cam.fx) == pytest.approx(32.0 / np.tan(np.deg2rad(35.0)))
    assert float(cam.fy) == float(cam.fx) and float(cam.cx) == 32.0 and float(cam.cy) == 24.0
    uv, z = cam.project(jnp.asarray(target))
    np.testing.assert_allclose(np.asarray(uv), [32.0, 24.0], atol=1e-9)
    assert float(z) == pytest.approx(np.linalg.norm(target - eye))


def test_look_at_errors():
    with pytest.raises(ValueError, match="coincide"):
        look_at([1, 2, 3], [1, 2, 3])
    with pytest.raises(ValueError, match="parallel"):
        look_at([0, 0, 0], [0, 0, 5])
    with pytest.raises(ValueError, match="NaN"):
        look_at([0, np.nan, 0], [1, 0, 0])
    with pytest.raises(ValueError, match="fov"):
        look_at([0, 0, 0], [1, 0, 0], fov_deg=180.0)


def test_camera_validation():
    with pytest.raises(ValueError, match="NaN"):
        Camera(10.0, 10.0, 5.0, 5.0, 10, 10, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="positive"):
        Camera(-1.0, 10.0, 5.0, 5.0, 10, 10, np.eye(4))
    with pytest.raises(ValueError, match="near < far"):
        Camera(10.0, 10.0, 5.0, 5.0, 10, 10, np.eye(4), 2.0, 1.0)
    with pytest.raises(ValueError, match="shape"):
        Camera(10.0, 10.0, 5.0, 5.0, 10, 10, np.eye(3))


def test_pixel_rays_hit_their_pixel_centers():
    cam = look_at([0.5, -1.0, 1.0], [0.0, 2.0, 0.7], width=20, height=12, fov_deg=80.0)
    origins, dirs = cam.pixel_rays(normalize=False)
    points = origins + 2.5 * dirs  # unit camera-z: the ray parameter is the z-depth
    uv, z = cam.project(points)
    uu, vv = np.meshgrid(np.arange(20) + 0.5, np.arange(12) + 0.5)
    np.testing.assert_allclose(np.asarray(uv[..., 0]), uu, atol=1e-9)
    np.testing.assert_allclose(np.asarray(uv[..., 1]), vv, atol=1e-9)
    np.testing.assert_allclose(np.asarray(z), 2.5, atol=1e-12)
    _, unit = cam.pixel_rays()
    np.testing.assert_allclose(np.linalg.norm(np.asarray(unit), axis=-1), 1.0, atol=1e-12)


def test_opengl_round_trip():
    cam = look_at([1.0, 2.0, 1.5], [3.0, 0.0, 1.0])
    c2w_gl = np.asarray(cam.c2w_opengl())
    # OpenGL looks down -z and has y up: -z_gl is the forward axis, +y_gl the image up
    np.testing.assert_allclose(-c2w_gl[:3, 2], np.asarray(cam.rotation)[2], atol=1e-12)
    np.testing.assert_allclose(c2w_gl[:3, 1], -np.asarray(cam.rotation)[1], atol=1e-12)
    back = Camera.from_opengl(c2w_gl, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=256, height=256)
    np.testing.assert_allclose(np.asarray(back.w2c), np.asarray(cam.w2c), atol=1e-12)
    np.testing.assert_allclose(np.asarray(cam.c2w) @ OPENGL_FROM_OPENCV, c2w_gl, atol=1e-12)


def test_stack_unstack_vmap_and_scaled():
    cams = [look_at([0, 0, 1], [1, k, 1], width=32, height=24) for k in range(3)]
    stacked = stack_cameras(cams)
    assert stacked.batch_shape == (3,)
    for a, b in zip(unstack_cameras(stacked), cams):
        np.testing.assert_allclose(np.asarray(a.w2c), np.asarray(b.w2c))
    pos = jax.vmap(lambda c: c.position)(stacked)
    np.testing.assert_allclose(np.asarray(pos), [[0, 0, 1]] * 3, atol=1e-12)
    with pytest.raises(ValueError, match="differ"):
        stack_cameras([cams[0], look_at([0, 0, 1], [1, 0, 1], width=16, height=16)])
    half = cams[0].scaled(0.5)
    assert (half.width, half.height) == (16, 12)
    uv_full, _ = cams[0].project(jnp.array([2.0, 0.3, 1.2]))
    uv_half, _ = half.project(jnp.array([2.0, 0.3, 1.2]))
    np.testing.assert_allclose(np.asarray(uv_half), np.asarray(uv_full) / 2, atol=1e-9)


@pytest.mark.own_checks
@pytest.mark.parametrize("size", [{"width": 16.5}, {"height": 8.5}, {"width": 0}, {"height": True}])
def test_look_at_image_size_must_be_a_positive_integer(size):
    with pytest.raises(ValueError, match=f"look_at: {next(iter(size))} must be a positive integer"):
        look_at([0, 0, 0], [1, 0, 0], **size)
    cam = look_at([0, 0, 0], [1, 0, 0], width=np.int64(17), height=9)
    assert (cam.width, cam.height) == (17, 9) and float(cam.cx) == 8.5 and float(cam.cy) == 4.5
