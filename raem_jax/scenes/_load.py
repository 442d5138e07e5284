"""User meshes as scenes: .obj (+.mtl, textures), .glb/.gltf, .ply, .stl, with a path file (docs/method.md#scenes).

The mesh is scaled by ``scale`` (file units to meters) and rotated so that its ``up`` axis becomes
the world +z (a proper rotation, so handedness and texture are kept; for ``up="y"``, as in glTF,
Replica and most OBJ exports, ``(x, y, z) -> (x, -z, y)``). The path file is in the mesh's own
frame and units and gets the same transform.

Without ``floor_height`` the floor is estimated as the lowest large horizontal surface: faces
whose normal is within 18 degrees of vertical (either sign, since scans have flipped normals) are
binned by height in 5 cm bins weighted by area; the floor is the lowest bin holding at least a
quarter of the largest bin's area, at the area-weighted median height of its faces. A mesh with
almost no horizontal area (under 1 %) falls back to its lowest vertex. The estimate is logged and
recorded as ``Scene.floor_source == "estimated"``.

Meshes without any color get a neutral grey with the same baked Lambertian shading as the
procedural scenes, so that they show their shape when rendered unlit. So do meshes of one flat
color (no texture, the same material or face color everywhere, as many CAD and game exports
have): they keep their color, shaded, since unlit they would render as one uniform patch.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np
import trimesh

from .._checks import MissingFileError
from . import _geometry as geometry
from ._procedural import baked_shading
from ._scene import Scene

__all__ = ["load_scene", "load_path", "up_rotation", "estimate_floor_height", "MissingFileError", "SceneFileError"]

logger = logging.getLogger("raem_jax.scenes")

MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl")


class SceneFileError(ValueError):
    """A mesh or path file that exists but cannot be used (corrupt, empty, wrong content)."""


_UP = {  # rotation taking the named axis to +z (det +1)
    "z": np.eye(3),
    "-z": np.diag([1.0, -1.0, -1.0]),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "-y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
    "x": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
    "-x": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),
}


def up_rotation(up: str) -> np.ndarray:
    """The 3x3 rotation that takes the file's ``up`` axis (``"z"``, ``"y"``, ``"x"``, or negated) to world +z."""
    try:
        return _UP[up].copy()
    except (KeyError, TypeError):
        raise ValueError(f"up must be one of {sorted(_UP)}, got {up!r}") from None


def _transform(scale: float, up: str) -> np.ndarray:
    if not (isinstance(scale, (int, float, np.floating, np.integer)) and np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive finite number, got {scale!r}")
    t = np.eye(4)
    t[:3, :3] = float(scale) * up_rotation(up)
    return t


def load_path(path_file, *, scale: float = 1.0, up: str = "z") -> np.ndarray:
    """Waypoints (N, 3) from a CSV (``x,y,z`` per line, ``#`` comments) or JSON file (list of triples).

    Coordinates are in the mesh's frame and units; they get the same ``scale`` and ``up`` rotation
    as the mesh.
    """
    p = Path(path_file)
    if not p.is_file():
        raise MissingFileError(f"path file not found: {p}")
    text = p.read_text()
    try:
        if p.suffix.lower() == ".json":
            data = json.loads(text)
            if isinstance(data, dict):
                data = data.get("path", data.get("waypoints"))
            pts = np.array(data, dtype=np.float64)
        else:
            rows = []
            for k, line in enumerate(text.splitlines(), 1):
                line = line.strip()
                if not line or line.startswith("#"):
                    continue
                fields = [f for f in line.replace(";", ",").replace("\t", ",").split(",") if f.strip()]
                if len(fields) == 1:
                    fields = line.split()
                if len(fields) != 3:
                    raise SceneFileError(f"{p}: line {k} must hold x,y,z, got {line!r}")
                rows.append([float(f) for f in fields])
            pts = np.array(rows, dtype=np.float64).reshape(-1, 3)
    except SceneFileError:
        raise
    except (ValueError, TypeError) as e:
        raise SceneFileError(f"{p}: not a readable path file ({e})") from None
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise SceneFileError(f"{p}: path must be a non-empty list of (x, y, z) points, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise SceneFileError(f"{p}: path contains NaN or inf")
    t = _transform(scale, up)
    return pts @ t[:3, :3].T


def estimate_floor_height(mesh: trimesh.Trimesh, *, bin_size: float = 0.05) -> float:
    """The lowest large horizontal surface of a z-up mesh (see the module docstring)."""
    normals = np.asarray(mesh.face_normals)
    area = np.asarray(mesh.area_faces)
    z = np.asarray(mesh.triangles_center)[:, 2]
    flat = np.abs(normals[:, 2]) >= 0.95
    if area[flat].sum() < 0.01 * max(area.sum(), 1e-300):
        return float(np.min(mesh.vertices[:, 2]))
    zf, af = z[flat], area[flat]
    bins = np.floor((zf - zf.min()) / bin_size).astype(np.int64)
    totals = np.bincount(bins, weights=af)
    lowest = int(np.nonzero(totals >= 0.25 * totals.max())[0][0])
    sel = bins == lowest
    order = np.argsort(zf[sel])
    cum = np.cumsum(af[sel][order])
    return float(zf[sel][order][np.searchsorted(cum, 0.5 * cum[-1])])


def _read_mesh(p: Path) -> trimesh.Trimesh:
    try:
        loaded = trimesh.load(str(p), process=False)
    except Exception as e:  # trimesh raises many types for bad files
        raise SceneFileError(f"{p}: cannot read mesh ({type(e).__name__}: {e})") from None
    if isinstance(loaded, trimesh.Scene):
        if len(loaded.geometry) == 0:
            raise SceneFileError(f"{p}: the file holds no mesh geometry")
        try:
            loaded = loaded.to_mesh()  # applies the scene graph's transforms, merges materials
        except Exception as e:
            raise SceneFileError(f"{p}: cannot merge the scene's meshes ({type(e).__name__}: {e})") from None
    if not isinstance(loaded, trimesh.Trimesh):
        raise SceneFileError(f"{p}: holds {type(loaded).__name__}, not a triangle mesh")
    if len(loaded.faces) == 0 or len(loaded.vertices) == 0:
        raise SceneFileError(f"{p}: the mesh has no faces (empty or corrupt file)")
    if not np.all(np.isfinite(loaded.vertices)):
        raise SceneFileError(f"{p}: mesh vertices contain NaN or inf")
    if np.any(loaded.faces < 0) or np.any(loaded.faces >= len(loaded.vertices)):
        raise SceneFileError(f"{p}: faces index missing vertices (corrupt file)")
    return loaded


def load_scene(
    path,
    *,
    scale: float = 1.0,
    up: str = "z",
    path_file=None,
    floor_height: float | None = None,
    name: str | None = None,
) -> Scene:
    """A :class:`Scene` from a user mesh file (meters after ``scale``, z up after ``up``).

    **Arguments:**

    - ``path``: the mesh file (``.obj``, ``.glb``/``.gltf``, ``.ply``, ``.stl``).
    - ``scale``: factor from the file's units to meters.
    - ``up``: the file's up axis (``"z"``, ``"y"``, ``"-y"``, ...), rotated to +z.
    - ``path_file``: the robot's waypoints (CSV or JSON), in the same frame and units as the mesh.
    - ``floor_height``: in world meters (after the transform); ``None``: estimated from the lowest
      large horizontal surface.
    - ``name``: the scene's name (default: the file's stem).

    **Returns:** a :class:`Scene` (mesh in meters, z up; without ``path_file`` an empty path, shape
    (0, 3)).

    Raises :class:`MissingFileError` for a missing file and :class:`SceneFileError` (a
    ``ValueError``) for a corrupt mesh, a bad path file, or a waypoint under the floor or inside
    geometry.
    """
    p = Path(path)
    if not p.is_file():
        raise MissingFileError(f"mesh file not found: {p}")
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise SceneFileError(f"{p}: unsupported mesh format {p.suffix!r}; use one of {MESH_SUFFIXES}")
    transform = _transform(scale, up)
    mesh = _read_mesh(p)
    mesh.apply_transform(transform)
    flat = _single_color(mesh)
    if flat is not None:
        shade = baked_shading(np.asarray(mesh.face_normals))
        rgba = np.full((len(mesh.faces), 4), 255, dtype=np.uint8)
        rgba[:, :3] = np.clip(np.round(255 * flat[None] * shade[:, None]), 0, 255).astype(np.uint8)
        mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=rgba)
    if floor_height is None:
        fh = estimate_floor_height(mesh)
        source = "estimated"
        logger.info("load_scene %s: estimated floor height %.3f m (lowest large horizontal surface)", p, fh)
    else:
        fh = float(floor_height)
        if not np.isfinite(fh):
            raise ValueError(f"load_scene: floor_height must be finite, got {floor_height!r}")
        source = "given"
    waypoints = np.zeros((0, 3)) if path_file is None else load_path(path_file, scale=scale, up=up)
    scene = Scene(name or p.stem, mesh, waypoints, fh, floor_source=source, source=os.fspath(p))
    if len(waypoints):
        _check_waypoints(scene, Path(path_file))
    return scene


def _single_color(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """The mesh's one color (3,) in [0, 1] when it has no texture and one color everywhere; grey 0.7 when none; else None."""
    visual = mesh.visual
    if not visual.defined:
        return np.array([0.7, 0.7, 0.7])
    if visual.kind == "texture":
        material = visual.material
        texture = getattr(material, "image", None) or getattr(material, "baseColorTexture", None)
        if texture is not None:
            return None
        return np.asarray(material.main_color[:3], dtype=np.float64) / 255.0
    colors = np.asarray(visual.face_colors)[:, :3]
    if np.all(colors == colors[0]):
        return colors[0].astype(np.float64) / 255.0
    return None


def _check_waypoints(scene: Scene, path_file: Path) -> None:
    """Waypoints must lie above the floor and outside the geometry."""
    path = scene.path
    under = np.nonzero(path[:, 2] < scene.floor_height)[0]
    if len(under):
        k = int(under[0])
        raise SceneFileError(
            f"{path_file}: waypoint {k} {np.round(path[k], 3).tolist()} lies under the floor "
            f"(floor height {scene.floor_height:.3f} m, {scene.floor_source})"
        )
    d = geometry.closest_distance(scene.obstacle_mesh(), path)
    inside = geometry.inside_mask(scene.mesh, path) | (d < 1e-3)
    if np.any(inside):
        k = int(np.nonzero(inside)[0][0])
        raise SceneFileError(
            f"{path_file}: waypoint {k} {np.round(path[k], 3).tolist()} lies inside the geometry "
            f"(distance to the surface {d[k]:.3f} m)"
        )
