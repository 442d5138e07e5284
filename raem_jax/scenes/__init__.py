"""Ground-truth scenes (SPEC 10): the procedural suite and user meshes, each with a path and a floor height."""

from .load import MissingFileError, SceneFileError, estimate_floor_height, load_path, load_scene, up_rotation
from .procedural import DEFAULT_SCENE, baked_shading, procedural, suite
from .scene import FLOOR_MARGIN, ROBOT_HEIGHT, Scene

__all__ = [
    "DEFAULT_SCENE",
    "FLOOR_MARGIN",
    "MissingFileError",
    "ROBOT_HEIGHT",
    "Scene",
    "SceneFileError",
    "baked_shading",
    "estimate_floor_height",
    "load_path",
    "load_scene",
    "procedural",
    "suite",
    "up_rotation",
]
