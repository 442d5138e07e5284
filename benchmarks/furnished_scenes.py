"""Top-down pictures of the furnished scenes with their paths, and the time to build and to load one.

    python benchmarks/furnished_scenes.py                    # docs/furnished_scenes.png, timings
    python benchmarks/furnished_scenes.py --out /tmp/x.png --names apartment_0

"Build" is one :func:`raem_jax.scenes.furnished` call in a process whose furniture models are
already loaded (the models are cached per process); "load" is reading the 22 vendored models the
first time (the catalog's PLY files through :func:`raem_jax.scenes.load_scene`, hashes checked).
The picture draws every face seen from above (painter's order by height, the faces' own baked
colors), the room types, the doors and the 10 waypoints: red under 0.3 m from a piece of furniture,
blue over 1 m from every obstacle, white otherwise (exact distances, floor excluded).
"""

from __future__ import annotations

import argparse
import io
import platform
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[1] / "docs" / "furnished_scenes.png"


def _draw(ax, apt) -> None:
    from matplotlib.collections import PolyCollection

    from raem_jax.groundtruth import surface_distance
    from raem_jax.scenes import _geometry as geometry
    from raem_jax.scenes._furnished import FAR, NEAR

    s = apt.scene
    tri = np.asarray(s.mesh.vertices)[np.asarray(s.mesh.faces)]
    colors = np.asarray(s.mesh.visual.face_colors)[:, :3] / 255.0
    order = np.argsort(tri[:, :, 2].max(1), kind="stable")
    up = np.abs(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]) > 1e-12  # faces with a top-down footprint
    order = order[up[order]]
    ax.add_collection(PolyCollection(tri[order][:, :, :2], facecolors=colors[order], edgecolors="none", antialiased=False))
    for room in apt.rooms:
        x0, y0, x1, y1 = room.interior
        ax.text(x0 + 0.12, y1 - 0.12, room.kind, va="top", fontsize=7, color="k", bbox=dict(fc="w", ec="none", alpha=0.7, pad=1))
    for door in apt.doors:
        c = door.center
        ax.plot(*c, marker="s", ms=4, color="orange", mec="k", mew=0.5)
    p = s.path
    clearance = surface_distance(s, p)
    furniture = np.concatenate([np.arange(*pc.faces) for pc in apt.pieces])
    fmesh = s.mesh.submesh([furniture], append=True)
    keep = ~geometry.floor_face_mask(fmesh, s.floor_height)
    to_furniture = geometry.closest_distance(fmesh.submesh([np.nonzero(keep)[0]], append=True), p)
    ax.plot(p[:, 0], p[:, 1], "-", color="k", lw=1.2)
    for i, (x, y, _) in enumerate(p):
        col = "red" if to_furniture[i] < NEAR else ("royalblue" if clearance[i] > FAR else "white")
        ax.plot(x, y, "o", ms=6, color=col, mec="k", mew=0.6)
        ax.text(x + 0.1, y + 0.1, str(i), fontsize=6)
    b = s.bounds
    ax.set_xlim(b[0, 0] - 0.1, b[1, 0] + 0.1)
    ax.set_ylim(b[0, 1] - 0.1, b[1, 1] + 0.1)
    ax.set_aspect("equal")
    ax.set_title(f"{s.name}: {len(apt.rooms)} rooms, {len(apt.pieces)} pieces, {len(s.mesh.faces) // 1000}k faces", fontsize=8)
    ax.tick_params(labelsize=6)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--names", nargs="*", default=None)
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from raem_jax.scenes import _furniture as furniture
    from raem_jax.scenes import furnished_layout, furnished_suite

    t = time.perf_counter()
    for m in furniture.catalog():
        furniture.load_model(m)
    load_s = time.perf_counter() - t
    names = args.names or furnished_suite()
    apts, build_s = [], []
    for name in names:
        t = time.perf_counter()
        apts.append(furnished_layout(name))
        build_s.append(time.perf_counter() - t)
    print(f"machine: {platform.machine()}, {platform.processor() or platform.system()}, python {platform.python_version()}")
    print(f"load the {len(furniture.catalog())} furniture models: {load_s:.2f} s (once per process)")
    for name, apt, sec in zip(names, apts, build_s):
        s = apt.scene
        print(f"build {name}: {sec:.2f} s ({len(apt.rooms)} rooms, {len(apt.pieces)} pieces, {len(s.mesh.faces)} faces, {s.extent:.1f} m)")
    cols = min(3, len(apts))
    rows = (len(apts) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.9 * rows), squeeze=False)
    for ax, apt in zip(axes.ravel(), apts):
        _draw(ax, apt)
    for ax in axes.ravel()[len(apts):]:
        ax.axis("off")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, dpi=100)
    from PIL import Image

    # a 256-color PNG (small in the repository) whose palette keeps the markers' exact colors
    image = Image.open(buf).convert("RGB")
    marks = [(255, 0, 0), (65, 105, 225), (255, 255, 255), (255, 165, 0), (0, 0, 0), (255, 255, 255)]
    palette = image.quantize(colors=256 - len(marks)).getpalette()[: 3 * (256 - len(marks))] + [c for m in marks for c in m]
    pal = Image.new("P", (1, 1))
    pal.putpalette(palette)
    image.quantize(palette=pal, dither=Image.Dither.NONE).save(args.out, optimize=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
