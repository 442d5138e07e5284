"""Re-encode the chosen furniture models of Debian's ``sweethome3d-furniture`` into ``raem_jax/scenes/catalog/``.

This is how the vendored models were made; the package only reads its output. Run it on a machine
with the Debian package (``apt-get install sweethome3d-furniture``)::

    python experiments/vendor_furniture.py                       # rewrites raem_jax/scenes/catalog/
    python experiments/vendor_furniture.py --catalog X.sh3f --out /tmp/catalog

Every model comes from the Blend Swap CC-0 catalog (``BlendSwap-CC-0.sh3f``, a zip of OBJ + MTL +
JPEG folders, public domain: no attribution needed; the creators are recorded anyway). Each model
becomes one binary PLY in the OBJ's own frame and units (mostly centimeters, y up, front towards
+z), so that :func:`raem_jax.scenes._furniture.load_model` reads it through
:func:`raem_jax.scenes.load_scene` with ``up="y"`` and the model's recorded ``scale``: 0.01
(centimeters to meters) times the catalog's height over the OBJ's height, since a few OBJ files are
not in centimeters and Sweet Home 3D resizes every model to its catalog size (here uniformly, so
proportions are kept). The re-encoding keeps the geometry (vertices as float32) and bakes the photometric detail into per-face
albedo colors:

- the face color is the material's diffuse color ``Kd`` times, where the material has a texture,
  the texel at the face centroid's UV (nearest texel, UVs wrapped into [0, 1));
- textured faces larger than ``MAX_AREA_CM2`` are first split 1 -> 4 at their edge midpoints
  (at most 4 times), so that a texture shows at about 10 cm, like the procedural suite's cells;
  untextured faces keep their size (the scene adds per-face jitter and shading when it is built).

Degenerate faces (a repeated vertex, or collinear corners in float32) are dropped. No lighting is baked here: the scene generator multiplies the albedo by the suite's fixed
Lambertian shading after it has rotated the piece into place.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import re
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import trimesh

DEBIAN_CATALOG = Path("/usr/share/sweethome3d/furniture/BlendSwap-CC-0.sh3f")
OUT = Path(__file__).resolve().parents[1] / "raem_jax" / "scenes" / "catalog"
#: Textured faces are split until their area is at most this (cm^2): about a 10 cm x 10 cm half-cell.
MAX_AREA_CM2 = 60.0
CATALOG_NAME = "Blend Swap CC-0 (Debian sweethome3d-furniture 1.8)"
LICENSE = "CC0-1.0"

#: The chosen models: catalog id -> (role, stands against a wall).
SELECTION = {
    "sofa2": ("sofa", True),
    "armchair2": ("armchair", False),
    "oakTable": ("table", False),
    "table": ("table", False),
    "tableWithTablecloth": ("table", False),
    "chair2": ("chair", False),
    "osakaChair": ("chair", False),
    "stool2": ("stool", False),
    "bookcase": ("shelf", True),
    "shelves": ("shelf", True),
    "verticalShelves": ("shelf", True),
    "cupboard": ("shelf", True),
    "lowerCabinet": ("counter", True),
    "drawersCabinet": ("counter", True),
    "sinkCabinet": ("counter", True),
    "largeFridge": ("fridge", True),
    "upperCabinet": ("upper_cabinet", True),
    "lbDesk": ("desk", True),
    "technicalTable1": ("desk", True),
    "bed2": ("bed", True),
    "bedsideTable2": ("nightstand", True),
    "wardrobeWithSlidingDoors": ("wardrobe", True),
}


def _properties(zf: zipfile.ZipFile) -> dict[str, dict[str, str]]:
    """The catalog's ``PluginFurnitureCatalog.properties`` as {model id: {key: value}}."""
    text = zf.read("PluginFurnitureCatalog.properties").decode("latin-1")
    rows: dict[int, dict[str, str]] = {}
    for line in text.splitlines():
        m = re.match(r"(\w+)#(\d+)=(.*)", line.strip())
        if m:
            rows.setdefault(int(m[2]), {})[m[1]] = m[3]
    return {r["id"].split("#", 1)[1]: r for r in rows.values()}


def _split_large(verts: np.ndarray, faces: np.ndarray, max_area: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split faces larger than ``max_area`` 1 -> 4 (at most 4 rounds); returns vertices, faces and each face's source face."""
    src = np.arange(len(faces))
    for _ in range(4):
        area = 0.5 * np.linalg.norm(np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]]), axis=1)
        big = np.nonzero(area > max_area)[0]
        if len(big) == 0:
            break
        keep = np.ones(len(faces), bool)
        keep[big] = False
        verts, faces = trimesh.remesh.subdivide(verts, faces, face_index=big)
        src = np.concatenate([src[keep], np.repeat(src[big], 4)])  # subdivide puts the kept faces first
    return verts, faces, src


def bake(obj_path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (V, 3) in the OBJ's frame, faces (F, 3) and albedo colors (F, 3) uint8 of one OBJ model."""
    loaded = trimesh.load(str(obj_path), process=False)
    geoms = list(loaded.geometry.values()) if isinstance(loaded, trimesh.Scene) else [loaded]
    verts, faces, colors, offset = [], [], [], 0
    for g in geoms:
        v, f = np.asarray(g.vertices, np.float64), np.asarray(g.faces, np.int64)
        material = getattr(g.visual, "material", None)
        kd = np.asarray(material.main_color[:3], np.float64) / 255.0 if material is not None else np.full(3, 0.7)
        image = getattr(material, "image", None)
        uv = getattr(g.visual, "uv", None)
        if image is not None and uv is not None and len(uv) == len(v):
            nv, nf, src = _split_large(v, f, MAX_AREA_CM2)
            with np.errstate(divide="ignore", invalid="ignore"):
                bary = trimesh.triangles.points_to_barycentric(v[f[src]], nv[nf].mean(1))
            bary[~np.all(np.isfinite(bary), axis=1)] = 1.0 / 3.0  # degenerate source faces: their UV centroid
            uvc = np.mod(np.einsum("ij,ijk->ik", bary, np.asarray(uv, np.float64)[f[src]]), 1.0)
            texels = np.asarray(image.convert("RGB"), np.float64) / 255.0
            h, w = texels.shape[:2]
            col = texels[np.minimum((1.0 - uvc[:, 1]) * h, h - 1).astype(int), np.minimum(uvc[:, 0] * w, w - 1).astype(int)] * kd
        else:
            nv, nf, col = v, f, np.tile(kd, (len(f), 1))
        verts.append(nv)
        faces.append(nf + offset)
        colors.append(np.clip(np.round(col * 255.0), 0, 255).astype(np.uint8))
        offset += len(nv)
    verts, faces, colors = np.concatenate(verts), np.concatenate(faces), np.concatenate(colors)
    # drop degenerate faces (a repeated vertex, or collinear corners once stored as float32):
    # they hold no surface, and closest-point queries divide by their zero area
    v32 = verts.astype(np.float32).astype(np.float64)
    e1, e2 = v32[faces[:, 1]] - v32[faces[:, 0]], v32[faces[:, 2]] - v32[faces[:, 0]]
    gram = np.einsum("ij,ij->i", e1, e1) * np.einsum("ij,ij->i", e2, e2) - np.einsum("ij,ij->i", e1, e2) ** 2
    scale = np.maximum(np.einsum("ij,ij->i", e1, e1), np.einsum("ij,ij->i", e2, e2)) ** 2
    keep = (gram > 1e-10 * scale) & (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return verts, faces[keep], colors[keep]


def write_ply(path: Path, verts: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> None:
    """Binary little-endian PLY: float32 vertices, uint8-counted int32 faces with uint8 RGB."""
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment re-encoded by experiments/vendor_furniture.py\n"
        f"element vertex {len(verts)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    face_dtype = np.dtype([("n", "u1"), ("v", "<i4", (3,)), ("rgb", "u1", (3,))])
    rows = np.empty(len(faces), face_dtype)
    rows["n"], rows["v"], rows["rgb"] = 3, faces, colors
    buf = io.BytesIO()
    buf.write(header.encode("ascii"))
    buf.write(np.ascontiguousarray(verts, "<f4").tobytes())
    buf.write(rows.tobytes())
    path.write_bytes(buf.getvalue())


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--catalog", type=Path, default=DEBIAN_CATALOG, help="the BlendSwap-CC-0 .sh3f zip")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    if not args.catalog.is_file():
        raise SystemExit(f"vendor_furniture: {args.catalog} not found; install it with `apt-get install sweethome3d-furniture`")
    args.out.mkdir(parents=True, exist_ok=True)
    models = []
    with zipfile.ZipFile(args.catalog) as zf, tempfile.TemporaryDirectory() as tmp:
        props = _properties(zf)
        for model_id, (role, against_wall) in SELECTION.items():
            p = props[model_id]
            folder = p["model"].lstrip("/").rsplit("/", 1)[0] + "/"
            for member in zf.namelist():
                if member.startswith(folder):
                    zf.extract(member, tmp)
            verts, faces, colors = bake(Path(tmp) / p["model"].lstrip("/"))
            ply = args.out / f"{model_id}.ply"
            write_ply(ply, verts, faces, colors)
            ext = verts.max(0) - verts.min(0)  # OBJ x (width), y (height), z (depth) in centimeters
            scale = 0.01 * float(p["height"]) / float(ext[1])  # uniform: the catalog's height
            size = ext * scale
            models.append({
                "id": model_id,
                "name": p["name"],
                "catalog": CATALOG_NAME,
                "catalog_category": p.get("category", ""),
                "creator": p.get("creator", ""),
                "license": LICENSE,
                "role": role,
                "against_wall": against_wall,
                "scale": scale,
                "size_m": [round(float(size[0]), 4), round(float(size[2]), 4), round(float(size[1]), 4)],
                "faces": int(len(faces)),
                "file": ply.name,
                "sha256": hashlib.sha256(ply.read_bytes()).hexdigest(),
            })
            print(f"{model_id:26s} {role:14s} {len(faces):7d} faces {ply.stat().st_size / 1024:7.0f} KB")
    manifest = {
        "format": "raem_jax furniture catalog",
        "version": 1,
        "units": "the OBJ's (mostly centimeters), y up, front towards +z (load with each model's scale and up='y')",
        "source": "Debian sweethome3d-furniture 1.8, /usr/share/sweethome3d/furniture/BlendSwap-CC-0.sh3f",
        "license_note": "Blend Swap CC-0 models: public domain (CC0 1.0), no attribution required",
        "models": models,
    }
    (args.out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    total = sum((args.out / m["file"]).stat().st_size for m in models)
    print(f"{len(models)} models, {total / 1e6:.2f} MB in {args.out}")


if __name__ == "__main__":
    main()
