"""The ground-truth scene: one world-frame mesh (z up), a robot path and the floor height (docs/method.md#scenes)."""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh
from jaxtyping import ArrayLike, Real

from .._checks import NestedList
from . import _geometry as geometry

__all__ = ["Scene", "ROBOT_HEIGHT", "FLOOR_MARGIN"]

#: Default height of the payload robot's waypoints above the floor (meters, docs/method.md#conventions).
ROBOT_HEIGHT = 0.3
#: Faces whose vertices all lie at or below ``floor_height + FLOOR_MARGIN`` are floor (docs/method.md#risk).
FLOOR_MARGIN = geometry.FLOOR_MARGIN


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A ground-truth environment: mesh in world frame (meters, z up), path ``p_1..p_N``, floor height.

    ``path`` is (N, 3) in meters (N = 10 for the procedural suite; N = 0 for a loaded mesh without
    a path file).
    ``floor_source`` says where the floor height came from: ``"known"`` (generated scenes),
    ``"given"`` (passed to :func:`load_scene`) or ``"estimated"`` (lowest large horizontal surface).
    The mesh is treated as read-only; geometry queries cache derived structures on the scene.
    """

    name: str
    mesh: trimesh.Trimesh
    path: Real[ArrayLike, "n 3"] | NestedList  # (N, 3) meters, world frame; stored as a read-only float64 array
    floor_height: float
    floor_source: str = "known"
    source: str = "procedural"

    def __post_init__(self):
        if not isinstance(self.mesh, trimesh.Trimesh):
            raise ValueError(f"Scene {self.name!r}: mesh must be a trimesh.Trimesh, got {type(self.mesh).__name__}")
        if len(self.mesh.faces) == 0:
            raise ValueError(f"Scene {self.name!r}: mesh has no faces")
        if not np.all(np.isfinite(self.mesh.vertices)):
            raise ValueError(f"Scene {self.name!r}: mesh vertices contain NaN or inf")
        path = np.array(self.path, dtype=np.float64)
        if path.size == 0:
            path = path.reshape(0, 3)
        if path.ndim != 2 or path.shape[1] != 3:
            raise ValueError(f"Scene {self.name!r}: path must have shape (N, 3), got {path.shape}")
        if not np.all(np.isfinite(path)):
            raise ValueError(f"Scene {self.name!r}: path contains NaN or inf")
        path.setflags(write=False)
        object.__setattr__(self, "path", path)
        fh = float(self.floor_height)
        if not np.isfinite(fh):
            raise ValueError(f"Scene {self.name!r}: floor_height must be finite, got {self.floor_height}")
        object.__setattr__(self, "floor_height", fh)

    @property
    def bounds(self) -> np.ndarray:
        """Axis-aligned bounds of the mesh, shape (2, 3): ``[min, max]``."""
        return np.asarray(self.mesh.bounds, dtype=np.float64)

    @property
    def extent(self) -> float:
        """Largest horizontal side of the bounding box (meters): the scene's size."""
        b = self.bounds
        return float(np.max(b[1, :2] - b[0, :2]))

    def floor_faces(self, margin: float = FLOOR_MARGIN) -> np.ndarray:
        """Boolean mask (F,) of floor faces: all three vertices at or below ``floor_height + margin``."""
        return geometry.floor_face_mask(self.mesh, self.floor_height, margin)

    def obstacle_mesh(self, margin: float = FLOOR_MARGIN) -> trimesh.Trimesh:
        """The mesh without its floor faces (docs/method.md#risk), cached per margin."""
        key = ("obstacle_mesh", float(margin))
        if key not in self._cache:
            keep = ~self.floor_faces(margin)
            self._cache[key] = trimesh.Trimesh(self.mesh.vertices, self.mesh.faces[keep], process=False)
        return self._cache[key]

    @property
    def _cache(self) -> dict:
        # Derived structures (obstacle mesh, ray and proximity trees) keyed by what they depend on.
        return self.__dict__.setdefault("_derived", {})

    def __repr__(self) -> str:
        return (
            f"Scene(name={self.name!r}, faces={len(self.mesh.faces)}, path={self.path.shape}, "
            f"floor_height={self.floor_height:.3f} ({self.floor_source}), extent={self.extent:.1f} m)"
        )
