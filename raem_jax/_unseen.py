"""Kernels of the unseen-space coverage (:mod:`raem_jax.unseen`): the observed test, the grid, the march.

A point ``x`` is *observed* by a captured view when it lies in front of the view's captured
surface: its camera depth ``z > near``, it projects into the image (pixel ``floor(u), floor(v)``,
centers at +0.5) and ``z <= D + margin`` with ``D`` the captured z-depth there (``D = 0``, no hit:
observed up to ``far``). It is *unseen* when no captured view observes it. The coverage of a
candidate view marches its rays from the camera to its first rendered surface and counts the rays
that cross unseen space within ``radius`` of the path.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

__all__ = ["grid_lookup", "march", "near_path", "observed_points", "surface_depth"]


def observed_points(points, w2c, intr, depths, near, far, margin):
    """Whether any view observes each point (M,): ``w2c`` (V, 4, 4), ``intr`` (V, 4) = fx, fy, cx, cy, ``depths`` (V, H, W)."""
    h, w = depths.shape[1:]

    def one(seen, view):
        m, k, d = view
        pc = points @ m[:3, :3].T + m[:3, 3]
        z = pc[:, 2]
        front = z > near
        zs = jnp.where(front, z, 1.0)
        u = jnp.floor(k[0] * pc[:, 0] / zs + k[2])
        v = jnp.floor(k[1] * pc[:, 1] / zs + k[3])
        inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        ui = jnp.clip(u, 0, w - 1).astype(jnp.int32)
        vi = jnp.clip(v, 0, h - 1).astype(jnp.int32)
        dd = d[vi, ui]
        ok = inside & jnp.where(dd > 0, z <= dd + margin, z < far)
        return seen | ok, None

    return lax.scan(one, jnp.zeros(points.shape[0], bool), (w2c, intr, depths))[0]


def near_path(points, path, radius):
    """Whether each point (M,) lies within ``radius`` of the path's polyline (one waypoint: its ball)."""
    a = path[:-1] if path.shape[0] > 1 else path
    b = path[1:] if path.shape[0] > 1 else path
    ab = b - a
    ap = points[:, None] - a[None]
    den = jnp.sum(ab * ab, -1)
    t = jnp.clip(jnp.sum(ap * ab[None], -1) / jnp.where(den > 0, den, 1.0), 0.0, 1.0)
    d = ap - t[..., None] * ab[None]
    return jnp.any(jnp.sum(d * d, -1) <= radius * radius, 1)


def surface_depth(depth, silhouette):
    """The first rendered surface's z-depth per pixel: ``depth / silhouette`` where the silhouette is >= 0.5, else inf."""
    hit = silhouette >= 0.5
    return jnp.where(hit, depth / jnp.where(hit, silhouette, 1.0), jnp.inf)


def march(camera, z_surface, lo, hi, step, n_samples: int, rays: int, lookup):
    """The share of ``rays`` x ``rays`` rays of ``camera`` that meet ``lookup(points) == True`` before the surface.

    Rays pass through the centers of the pixels ``floor((i + 0.5) size / rays)``; each is sampled at
    ``t_j = t_in + (j + 1/2) step``, ``j < n_samples``, inside the box ``[lo, hi]`` (the grid) and
    in front of ``z_surface`` (the rendered surface's z-depth at its pixel) and the near plane.
    """
    dtype = z_surface.dtype
    h, w = z_surface.shape
    iy = jnp.floor((jnp.arange(rays, dtype=dtype) + 0.5) * (h / rays)).astype(jnp.int32)
    ix = jnp.floor((jnp.arange(rays, dtype=dtype) + 0.5) * (w / rays)).astype(jnp.int32)
    yy, xx = jnp.meshgrid(iy, ix, indexing="ij")
    d_cam = jnp.stack([(xx + 0.5 - camera.cx) / camera.fx, (yy + 0.5 - camera.cy) / camera.fy, jnp.ones(xx.shape, dtype)], -1)
    d_cam = d_cam / jnp.linalg.norm(d_cam, axis=-1, keepdims=True)
    d = (d_cam @ camera.rotation).reshape(-1, 3)  # R^T d, unit length
    o = camera.position
    t_end_surface = (z_surface[yy, xx] / d_cam[..., 2]).reshape(-1)  # z-depth -> ray length
    safe = jnp.where(jnp.abs(d) > 0, d, 1.0)
    ta, tb = (lo - o) / safe, (hi - o) / safe
    inside_slab = (o >= lo) & (o <= hi)
    t_lo = jnp.where(jnp.abs(d) > 0, jnp.minimum(ta, tb), jnp.where(inside_slab, -jnp.inf, jnp.inf))
    t_hi = jnp.where(jnp.abs(d) > 0, jnp.maximum(ta, tb), jnp.where(inside_slab, jnp.inf, -jnp.inf))
    t_in = jnp.maximum(jnp.max(t_lo, -1), camera.near / d_cam[..., 2].reshape(-1))
    t_out = jnp.minimum(jnp.min(t_hi, -1), t_end_surface)
    t = t_in[:, None] + (jnp.arange(n_samples, dtype=dtype) + 0.5) * step
    valid = t < t_out[:, None]
    pts = o + t[..., None] * d[:, None]
    hit = lookup(pts.reshape(-1, 3)).reshape(t.shape) & valid
    return jnp.mean(jnp.any(hit, -1).astype(dtype))


def grid_lookup(values, lo, voxel):
    """``lookup(points)`` of a boolean voxel grid (nx, ny, nz) with corner ``lo``: the value of the voxel holding each point (False outside)."""
    dims = jnp.asarray(values.shape)

    def lookup(points):
        idx = jnp.floor((points - lo) / voxel).astype(jnp.int32)
        inside = jnp.all((idx >= 0) & (idx < dims), -1)
        idx = jnp.clip(idx, 0, dims - 1)
        return inside & values[idx[:, 0], idx[:, 1], idx[:, 2]]

    return lookup

