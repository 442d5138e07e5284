"""Ground-truth scenes (docs/groundtruth.md): the procedural suite, furnished apartments and user meshes, each with a path and a floor height.

The furnished apartments (:mod:`raem_jax.scenes.furnished`) place real furniture models from
:mod:`raem_jax.scenes.furniture`; :func:`scene_names` lists the procedural and furnished scenes and
:func:`by_name` builds either by name.
"""

from .furnished import Apartment, apartment, furnished, furnished_layout, furnished_suite
from .furniture import FurnitureCatalogError, FurnitureModel
from .load import MissingFileError, SceneFileError, estimate_floor_height, load_path, load_scene, up_rotation
from .procedural import DEFAULT_SCENE, baked_shading, procedural, suite
from .scene import FLOOR_MARGIN, ROBOT_HEIGHT, Scene

__all__ = [
    "Apartment",
    "DEFAULT_SCENE",
    "FLOOR_MARGIN",
    "FurnitureCatalogError",
    "FurnitureModel",
    "MissingFileError",
    "ROBOT_HEIGHT",
    "Scene",
    "SceneFileError",
    "apartment",
    "baked_shading",
    "by_name",
    "estimate_floor_height",
    "furnished",
    "furnished_layout",
    "furnished_suite",
    "load_path",
    "load_scene",
    "procedural",
    "scene_names",
    "suite",
    "up_rotation",
]


def scene_names() -> list[str]:
    """Every scene that :func:`by_name` builds: the procedural suite (``"default"`` first), then the furnished apartments."""
    return suite() + furnished_suite()


def by_name(name: str) -> Scene:
    """The procedural or furnished scene ``name`` (see :func:`scene_names`); the same name gives identical geometry.

    **Arguments:**
        name: a name of :func:`suite` or :func:`furnished_suite`.

    **Returns:**
        The :class:`Scene`. Raises ``ValueError`` (one line, listing the names) for an unknown name
        and :class:`FurnitureCatalogError` (one line) for a furnished scene without its furniture catalog.
    """
    if name in furnished_suite():
        return furnished(name)
    if name in suite():
        return procedural(name)
    raise ValueError(f"unknown scene {name!r}; choose one of {', '.join(scene_names())}")
