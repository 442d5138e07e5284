"""Batches of views for the Fisher and entropy scores: stacking, fixed-size chunks, strips.

:func:`map_chunks` splits a stacked Camera into chunks of ``chunk`` views (the last padded by
repeating its last view, whose results the caller drops) so that every compiled call has the same
shapes: one compilation per chunk size and pair capacity, whatever the number of views. Chunks run
:data:`CONCURRENT_CHUNKS` at a time from host threads (:func:`raem_jax._backend.run_chunks`, a
CPU speed path; ``workers=1`` is the plain version). :func:`strips` cuts one view into vertical
strips whose diagonals sum to the view's, the other CPU speed path of the Fisher diagonal (its
plain version is the whole view). The timings behind both are in ``docs/benchmarks.md``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._backend import run_chunks
from .._checks import check_positive_int, is_traced
from ..camera import Camera, stack_cameras
from ..gaussians import Gaussians
from ..rendering import resolve_pair_capacity
from ..rendering._binning import TILE

__all__ = ["CONCURRENT_CHUNKS", "DEFAULT_CHUNK", "as_stacked", "canonical_camera", "kept_gaussians", "map_chunks", "scoring_cameras", "strips"]

#: Default number of views per compiled chunk.
DEFAULT_CHUNK = 4
#: Chunks of views computed at once, each dispatched from its own host thread (a CPU speed path:
#: one traversal keeps the CPU backend's cores only partly busy; see docs/benchmarks.md). Results
#: do not depend on it.
CONCURRENT_CHUNKS = 2


def canonical_camera(camera: Camera, dtype) -> Camera:
    """The camera with every leaf a strongly typed ``dtype`` array (one compilation for all cameras)."""
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=dtype), camera)


def as_stacked(fn: str, cameras: Camera | Sequence[Camera], dtype=None) -> Camera:
    """A stacked Camera (leading axis C) from a list, a stacked Camera or a single Camera."""
    if isinstance(cameras, Camera):
        if len(cameras.batch_shape) > 1:
            raise ValueError(f"{fn}: cameras must be stacked along one axis, got batch shape {cameras.batch_shape}")
        cams = cameras if cameras.batch_shape else jax.tree.map(lambda x: x[None], cameras)
    else:
        cameras = list(cameras)
        if not cameras or not all(isinstance(c, Camera) for c in cameras):
            raise ValueError(f"{fn}: cameras must be a non-empty list of Camera or a stacked Camera")
        cams = stack_cameras(cameras)
    return cams if dtype is None else canonical_camera(cams, dtype)


def scoring_cameras(fn: str, gaussians: Gaussians, cameras: Camera | Sequence[Camera], scale: float, pair_capacity: int | None):
    """The candidates of a score as one stacked camera at ``scale`` of their resolution, in the map's
    dtype, and the static size of their tile lists (:func:`raem_jax.rendering.resolve_pair_capacity`)."""
    cams = as_stacked(fn, cameras)
    if scale != 1.0:
        cams = cams.scaled(scale)
    cams = canonical_camera(cams, gaussians.dtype)
    return cams, resolve_pair_capacity(fn, gaussians, cams, pair_capacity)


def map_chunks(fn: Callable, cameras: Camera, chunk: int, *args, workers: int | None = None, fn_name: str = "map_chunks") -> list:
    """``fn(cameras_chunk, weights, *args)`` for fixed-size chunks of a stacked Camera, in order.

    The last chunk is padded by repeating the last view; ``weights`` (chunk,) is 1 for real views and
    0 for padding. Every call has the same shapes, so ``fn`` compiles once per chunk size. Chunks
    run ``workers`` at a time (:data:`CONCURRENT_CHUNKS` by default) from host threads, each waiting
    for its own result. Results do not depend on ``workers``; traced arguments run one chunk after
    the other.
    """
    chunk = check_positive_int(fn_name, "chunk", chunk)
    workers = check_positive_int(fn_name, "workers", CONCURRENT_CHUNKS if workers is None else workers)
    n = cameras.batch_shape[0]
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n
    if pad:
        cameras = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]), cameras)
    weights = jnp.concatenate([jnp.ones(n), jnp.zeros(pad)])

    def call(k):
        sl = slice(k * chunk, (k + 1) * chunk)
        return fn(jax.tree.map(lambda x: x[sl], cameras), weights[sl], *args)

    return run_chunks(call, n_chunks, workers, traced=is_traced(cameras, args))


def kept_gaussians(gaussians: Gaussians, mask, *, fn: str = "eig") -> Float[Array, " n"]:
    """Float 0/1 weight of the Gaussians a score sums over: active and, if given, in ``mask`` (N,)."""
    keep = gaussians.mask
    if mask is not None:
        mask = jnp.asarray(mask)
        if mask.shape != (gaussians.capacity,):
            raise ValueError(f"{fn}: mask must have shape ({gaussians.capacity},), got {mask.shape}")
        keep = keep * mask.astype(gaussians.dtype)
    return keep


def strips(camera: Camera, k: int) -> Camera | None:
    """The view cut into ``k`` vertical strips of equal width (stacked), or None if it does not divide.

    The diagonal is a sum over pixels and a complete render does not depend on the tiling, so the
    strips' diagonals sum to the view's; they run concurrently (:func:`map_chunks`). The plain version is the whole view.
    """
    if k < 2 or camera.width % k or camera.width // k < TILE:
        return None
    w = camera.width // k
    strip = lambda i: Camera(camera.fx, camera.fy, camera.cx - i * w, camera.cy, w, camera.height, camera.w2c, camera.near, camera.far)  # noqa: E731
    return canonical_camera(stack_cameras([strip(i) for i in range(k)]), camera.fx.dtype)

