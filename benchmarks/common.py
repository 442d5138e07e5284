"""Shared scenes and measurement helpers for the benchmark scripts."""

from __future__ import annotations

import os
import platform
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

from raem_jax import Camera, Gaussians
from raem_jax.camera import unstack_cameras
from raem_jax.candidates import sample_candidate_cameras
from raem_jax.groundtruth import RGBDRenderer
from raem_jax.mapping import unproject
from raem_jax.scenes import procedural


def machine() -> str:
    """One line describing the machine and the JAX backend."""
    dev = jax.devices()[0]
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, JAX {jax.__version__} on {dev.platform} ({dev.device_kind})"


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def best_time(fn, *args, repeats: int = 5) -> float:
    """Minimum wall time (s) of ``fn(*args)`` over ``repeats`` runs, results blocked on."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return min(times)


def timed_first_call(fn, *args) -> tuple[float, object]:
    """Wall time of the first call (compilation included) and its result."""
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return time.perf_counter() - t, out


def synthetic_volume(n: int, *, seed: int = 0, dtype=jnp.float32) -> Gaussians:
    """The renderer's worst case: x, y in [-1.5, 1.5], z in [2, 5] m, sigma in [0.01, 0.05] m."""
    rng = np.random.default_rng(seed)
    means = np.c_[rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n), rng.uniform(2.0, 5.0, n)]
    return Gaussians(
        jnp.asarray(means, dtype),
        jnp.asarray(np.log(rng.uniform(0.01, 0.05, n)), dtype),
        jnp.asarray(rng.normal(0.0, 1.5, n), dtype),
        jnp.asarray(rng.uniform(0.0, 1.0, (n, 3)), dtype),
    )


def benchmark_camera() -> Camera:
    """256 x 256, fx = fy = cx = cy = 128, identity pose."""
    return Camera(128.0, 128.0, 128.0, 128.0, 256, 256, np.eye(4))


def surface_map(n: int = 400_000, *, scene: str = "default", views: int = 10, seed: int = 0, dtype=jnp.float32):
    """A realistic surface map: Gaussians unprojected from RGB-D views of a procedural room.

    ``views`` ground-truth views (pyrender) from candidate poses along the path are unprojected with
    the first view's rule of docs/method.md#mapping (sigma = z / f, about 1 cm at 1-2 m) and ``n`` of the points are kept at random.
    Returns the map and a camera inside the room (one of the candidate poses, not a mapping view).
    """
    sc = procedural(scene)
    cams = unstack_cameras(sample_candidate_cameras(sc, views + 1, seed=seed, aim="anchor"))
    parts = []
    with RGBDRenderer(sc) as gt:
        for cam in cams[:views]:
            rgb, depth = gt.render(cam)
            parts.append(unproject(rgb, depth, cam))
    means = np.concatenate([np.asarray(p.means) for p in parts])
    sig = np.concatenate([np.asarray(p.sigmas) for p in parts])
    rgb = np.concatenate([np.asarray(p.rgb) for p in parts])
    rng = np.random.default_rng(seed)
    keep = rng.choice(len(means), size=min(n, len(means)), replace=False)
    g = Gaussians.create(means[keep], sig[keep], 0.5, rgb[keep], dtype=dtype)
    return g, cams[views]
