"""The vendored furniture catalog: real furniture models for the furnished scenes (docs/groundtruth.md).

``raem_jax/scenes/catalog/`` holds 22 models chosen from the Blend Swap CC-0 catalog that Debian's
``sweethome3d-furniture`` package ships (public domain, CC0 1.0: no attribution required; each
model's creator is recorded anyway) and ``manifest.json`` recording, per model, the catalog, name,
creator, license, role, scale, size and the file's SHA-256. The models are re-encoded as binary PLY
files in the OBJ's own frame and units (mostly centimeters, y up, front towards +z) with the texture and
material colors baked into per-face albedo colors; ``experiments/vendor_furniture.py`` made them
from the Debian package and can remake them.

:func:`load_model` reads a model through the user-mesh loader :func:`raem_jax.scenes.load_scene`
(the model's ``scale``, ``up="y"``), so a model arrives in meters, z up, with its front towards -y
(the loader maps file ``(x, y, z)`` to ``(x, -z, y)``), and is then moved so that its footprint is
centered on the origin and its lowest point is at z = 0. Every file is checked against its
recorded SHA-256, so the same model name gives the same triangles on every machine.

A missing or altered catalog raises :class:`FurnitureCatalogError`: one line naming the file and
how to get it back.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from pathlib import Path

import numpy as np

from .._checks import MissingFileError

__all__ = ["CATALOG_DIR", "FurnitureCatalogError", "FurnitureModel", "catalog", "load_model"]

#: Where the vendored models live (package data of ``raem_jax.scenes``).
CATALOG_DIR = Path(__file__).resolve().parent / "catalog"

_REMEDY = (
    "the furniture models ship with the raem_jax package (reinstall it: pip install -e .), or remake them with "
    "`apt-get install sweethome3d-furniture && python experiments/vendor_furniture.py`"
)


class FurnitureCatalogError(MissingFileError):
    """The furniture catalog or one of its model files is missing or does not match its manifest."""


@dataclasses.dataclass(frozen=True)
class FurnitureModel:
    """One vendored model as the manifest records it.

    ``scale`` takes the file's units to meters (0.01 times the catalog's height over the file's);
    ``size`` is (width along x, depth along y, height along z) in meters after :func:`load_model`;
    ``role`` is what the generator places it as (``sofa``, ``table``, ``chair``, ``shelf``,
    ``counter``, ...); ``against_wall`` whether it stands with its back to a wall.
    """

    id: str
    name: str
    catalog: str
    creator: str
    license: str
    role: str
    against_wall: bool
    scale: float
    size: tuple[float, float, float]
    faces: int
    file: str
    sha256: str


@functools.lru_cache(maxsize=8)
def _catalog(directory: Path) -> tuple[FurnitureModel, ...]:
    manifest = directory / "manifest.json"
    if not manifest.is_file():
        raise FurnitureCatalogError(f"furniture catalog not found: {manifest}; {_REMEDY}")
    try:
        rows = json.loads(manifest.read_text())["models"]
        return tuple(
            FurnitureModel(
                id=r["id"], name=r["name"], catalog=r["catalog"], creator=r["creator"], license=r["license"],
                role=r["role"], against_wall=bool(r["against_wall"]), scale=float(r["scale"]), size=tuple(float(s) for s in r["size_m"]),
                faces=int(r["faces"]), file=r["file"], sha256=r["sha256"],
            )
            for r in rows
        )
    except (ValueError, KeyError, TypeError) as e:
        raise FurnitureCatalogError(f"furniture catalog {manifest} is unreadable ({type(e).__name__}: {e}); {_REMEDY}") from None


def catalog(directory: str | Path | None = None) -> tuple[FurnitureModel, ...]:
    """The models of the furniture catalog, in manifest order.

    **Arguments:**

    - ``directory``: the catalog folder (default :data:`CATALOG_DIR`, the vendored one).

    **Returns:** a tuple of :class:`FurnitureModel`. Raises :class:`FurnitureCatalogError` (one
    line) when the manifest is missing or unreadable.
    """
    return _catalog(Path(directory or CATALOG_DIR).resolve())


@functools.lru_cache(maxsize=64)
def _load(directory: Path, model_id: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from ._load import load_scene

    by_id = {m.id: m for m in _catalog(directory)}
    if model_id not in by_id:
        raise ValueError(f"load_model: unknown furniture model {model_id!r}; choose one of {sorted(by_id)}")
    model = by_id[model_id]
    f = directory / model.file
    if not f.is_file():
        raise FurnitureCatalogError(f"furniture model file not found: {f}; {_REMEDY}")
    if hashlib.sha256(f.read_bytes()).hexdigest() != model.sha256:
        raise FurnitureCatalogError(f"furniture model file {f} does not match its manifest (SHA-256 differs); {_REMEDY}")
    mesh = load_scene(f, scale=model.scale, up="y", floor_height=0.0, name=model_id).mesh
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    lo, hi = verts.min(0), verts.max(0)
    offset = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    verts = verts - offset + 0.0  # (+ 0.0 turns any -0.0 into +0.0: the same bits everywhere)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    colors = np.asarray(mesh.visual.face_colors, dtype=np.uint8)[:, :3]
    for a in (verts, faces, colors):
        a.setflags(write=False)
    return verts, faces, colors


def load_model(model: str | FurnitureModel, directory: str | Path | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One furniture model in its own frame: meters, z up, front towards -y, footprint centered, base at z = 0.

    **Arguments:**

    - ``model``: a model id (``"sofa2"``) or a :class:`FurnitureModel` of the catalog.
    - ``directory``: the catalog folder (default :data:`CATALOG_DIR`).

    **Returns:** ``(vertices (V, 3) float64, faces (F, 3) int64, albedo (F, 3) uint8)``, read-only
    and cached. Raises :class:`FurnitureCatalogError` (one line) for a missing or altered file.
    """
    model_id = model.id if isinstance(model, FurnitureModel) else model
    return _load(Path(directory or CATALOG_DIR).resolve(), model_id)
