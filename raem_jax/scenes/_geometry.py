"""Exact geometry queries on triangle meshes: floor faces, closest-point distance, first ray hits.

These are the numpy/trimesh primitives behind :mod:`raem_jax.groundtruth` and the path checks of
the scene loaders. Nothing here assumes a watertight mesh (real scans are not).
"""

from __future__ import annotations

import numpy as np
import trimesh

__all__ = ["FLOOR_MARGIN", "floor_face_mask", "closest_distance", "first_hits", "inside_mask"]

#: Floor margin of the risk's floor rule (meters, docs/method.md#risk).
FLOOR_MARGIN = 0.05

# Directions for the inside test: the 6 axes and the 8 cube diagonals.
_INSIDE_DIRS = np.concatenate(
    [np.eye(3), -np.eye(3), np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T / np.sqrt(3.0)]
)


def floor_face_mask(mesh: trimesh.Trimesh, floor_height: float, margin: float = FLOOR_MARGIN) -> np.ndarray:
    """Faces (F,) whose three vertices all lie at or below ``floor_height + margin`` (docs/method.md#risk)."""
    z = np.asarray(mesh.vertices)[:, 2][np.asarray(mesh.faces)]
    return np.all(z <= floor_height + margin, axis=1)


def closest_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance (N,) from each point to the closest point on the mesh's triangles.

    A mesh with no faces is infinitely far away.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros((0,), np.float64)
    if len(mesh.faces) == 0:
        return np.full((len(points),), np.inf)
    _, dist, _ = trimesh.proximity.closest_point(mesh, points)
    return np.asarray(dist, dtype=np.float64)


def first_hits(mesh: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameter ``t`` (N,) of the first hit along ``origins + t * directions`` and its face (N,).

    ``t`` is in units of the direction's length (inf and face -1 where the ray misses).
    """
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    n = len(origins)
    t = np.full((n,), np.inf)
    face = np.full((n,), -1, dtype=np.int64)
    if n == 0 or len(mesh.faces) == 0:
        return t, face
    tri, ray, loc = mesh.ray.intersects_id(origins, directions, multiple_hits=True, return_locations=True)
    if len(ray) == 0:
        return t, face
    lengths = np.linalg.norm(directions[ray], axis=1)
    # t along the (possibly unnormalized) direction; keep the nearest hit of each ray.
    tt = np.einsum("ij,ij->i", loc - origins[ray], directions[ray]) / lengths**2
    order = np.lexsort((tt, ray))
    ray, tri, tt = ray[order], tri[order], tt[order]
    first = np.ones(len(ray), dtype=bool)
    first[1:] = ray[1:] != ray[:-1]
    t[ray[first]] = tt[first]
    face[ray[first]] = tri[first]
    return t, face


def inside_mask(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Heuristic inside test for non-watertight meshes: most first hits of 14 rays see a back face.

    A ray leaving a closed object hits the inside of its surface first (the face normal points
    along the ray). Meshes with consistent outward (or room-facing) normals give the right
    answer; a point with no hit at all is outside.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0 or len(mesh.faces) == 0:
        return np.zeros((len(points),), dtype=bool)
    k = len(_INSIDE_DIRS)
    origins = np.repeat(points, k, axis=0)
    dirs = np.tile(_INSIDE_DIRS, (len(points), 1))
    _, face = first_hits(mesh, origins, dirs)
    hit = face >= 0
    normals = np.asarray(mesh.face_normals)
    back = np.zeros(len(face), dtype=bool)
    back[hit] = np.einsum("ij,ij->i", normals[face[hit]], dirs[hit]) > 0
    n_hit = hit.reshape(-1, k).sum(1)
    n_back = back.reshape(-1, k).sum(1)
    return (n_hit > 0) & (n_back * 2 > n_hit)
