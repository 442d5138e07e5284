"""Ground-truth scenes (docs/groundtruth.md): the procedural suite, furnished apartments and user meshes, each with a path and a floor height.

The furnished apartments (:func:`furnished`, :func:`apartment`) place real furniture models
(:class:`FurnitureModel`) from the vendored catalog; :func:`scene_names` lists the procedural and
furnished scenes and :func:`by_name` builds either by name. The names of ``__all__`` are the public
ones; the modules behind them are private.
"""

from ._furnished import Apartment, apartment, furnished, furnished_layout, furnished_suite
from ._furniture import FurnitureCatalogError, FurnitureModel
from ._load import MissingFileError, SceneFileError, estimate_floor_height, load_path, load_scene, up_rotation
from ._procedural import DEFAULT_SCENE, baked_shading, procedural, suite
from ._scene import FLOOR_MARGIN, ROBOT_HEIGHT, Scene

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

    - ``name``: a name of :func:`suite` or :func:`furnished_suite`.

    **Returns:** the :class:`Scene`. Raises ``ValueError`` (one line, listing the names) for an
    unknown name and :class:`FurnitureCatalogError` (one line) for a furnished scene without its
    furniture catalog.
    """
    if name in furnished_suite():
        return furnished(name)
    if name in suite():
        return procedural(name)
    raise ValueError(f"unknown scene {name!r}; choose one of {', '.join(scene_names())}")
