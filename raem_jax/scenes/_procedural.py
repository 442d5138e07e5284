"""Procedural indoor scenes: rooms, corridors and furniture-like obstacles with a robot path (docs/method.md#scenes).

Every scene is built from axis-aligned (or z-rotated) boxes, tables, shelves, chairs and pillars
on a floor, inside walls of 2.5-3 m (no ceiling, so overview renders can look in from above).
Surfaces are gridded into cells of ``cell`` meters (0.15-0.25 m) that carry per-face colors:
a base color per object, a pattern (floor tiles, planks, bricks, noise) and seeded per-face
jitter, multiplied by a fixed, view-independent Lambertian shading baked into the colors. The
baked shading lets :class:`raem_jax.groundtruth.RGBDRenderer` render unlit (flat), so a surface has
the same color from every view, as the Gaussian map's view-independent colors assume.

The layouts are hand-placed (so the path's clearance profile is a design property); the seed
(derived from the name) drives colors, texture and small clutter. The same name gives the same
vertices, faces and colors on every call and machine. Each path has 10 waypoints at 0.3 m above
the floor whose clearance to the obstacle surface (the mesh without its floor, docs/method.md#risk) goes from
under 0.15 m (where the paper's default RaEM mask is non-empty, docs/method.md#raem-mask) to over 1.5 m; this is
checked when the scene is built.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable

import numpy as np
import trimesh

from . import _geometry as geometry
from ._scene import ROBOT_HEIGHT, Scene

__all__ = ["procedural", "suite", "DEFAULT_SCENE"]

#: Name of the small scene for demos and tests.
DEFAULT_SCENE = "default"

# Fixed lights baked into the colors: (direction towards the light, weight) plus ambient.
_AMBIENT = 0.5
_LIGHTS = (
    (np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76]), 0.38),
    (np.array([-0.6, -0.3, 0.5]) / np.linalg.norm([-0.6, -0.3, 0.5]), 0.14),
)


def baked_shading(normals: np.ndarray) -> np.ndarray:
    """View-independent Lambertian shading factor (F,) in [0.5, 1] for unit face normals (F, 3)."""
    shade = np.full(len(normals), _AMBIENT)
    for direction, weight in _LIGHTS:
        shade = shade + weight * np.clip(normals @ direction, 0.0, None)
    return np.clip(shade, 0.0, 1.0)


# --------------------------------------------------------------------------- surface meshing
def _grid_rect(origin, a, b, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangulated rectangle ``origin + s a + t b`` (s, t in [0, 1]) with cells of about ``cell``; normal a x b."""
    origin, a, b = (np.asarray(v, dtype=np.float64) for v in (origin, a, b))
    na = max(1, int(np.ceil(np.linalg.norm(a) / cell - 1e-9)))
    nb = max(1, int(np.ceil(np.linalg.norm(b) / cell - 1e-9)))
    s, t = np.meshgrid(np.linspace(0.0, 1.0, na + 1), np.linspace(0.0, 1.0, nb + 1), indexing="ij")
    verts = origin + s.reshape(-1, 1) * a + t.reshape(-1, 1) * b
    i, j = np.meshgrid(np.arange(na), np.arange(nb), indexing="ij")
    v00 = (i * (nb + 1) + j).ravel()
    v10 = v00 + (nb + 1)
    v01 = v00 + 1
    v11 = v10 + 1
    faces = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    return verts, faces


def _box(extents, transform: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Box centered at the origin of ``transform`` with outward-facing gridded faces."""
    ex, ey, ez = (float(e) for e in extents)
    hx, hy, hz = ex / 2, ey / 2, ez / 2
    rects = [  # (origin, a, b) with a x b pointing outwards
        ((-hx, -hy, hz), (ex, 0, 0), (0, ey, 0)),  # top +z
        ((-hx, -hy, -hz), (0, ey, 0), (ex, 0, 0)),  # bottom -z
        ((hx, -hy, -hz), (0, ey, 0), (0, 0, ez)),  # +x
        ((-hx, -hy, -hz), (0, 0, ez), (0, ey, 0)),  # -x
        ((-hx, hy, -hz), (0, 0, ez), (ex, 0, 0)),  # +y
        ((-hx, -hy, -hz), (ex, 0, 0), (0, 0, ez)),  # -y
    ]
    return _merge([_grid_rect(o, a, b, cell) for o, a, b in rects], transform)


def _cylinder(radius: float, height: float, transform: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder along z from 0 to ``height`` (outward faces), side gridded in rings."""
    n_theta = max(12, int(np.ceil(2 * np.pi * radius / cell)))
    n_z = max(1, int(np.ceil(height / cell - 1e-9)))
    theta = np.linspace(0.0, 2 * np.pi, n_theta, endpoint=False)
    z = np.linspace(0.0, height, n_z + 1)
    ring = np.stack([radius * np.cos(theta), radius * np.sin(theta)], 1)
    side = np.concatenate([np.column_stack([ring, np.full(n_theta, zz)]) for zz in z])
    i, k = np.meshgrid(np.arange(n_theta), np.arange(n_z), indexing="ij")
    a = (k * n_theta + i).ravel()
    b = (k * n_theta + (i + 1) % n_theta).ravel()
    c, d = a + n_theta, b + n_theta
    faces = [np.stack([a, b, d], 1), np.stack([a, d, c], 1)]
    verts = [side]
    base = len(side)
    for zz, up in ((height, True), (0.0, False)):  # caps as fans around a center vertex
        center = base
        rim = base + 1 + np.arange(n_theta)
        verts.append(np.vstack([[0.0, 0.0, zz], np.column_stack([ring, np.full(n_theta, zz)])]))
        nxt = base + 1 + (np.arange(n_theta) + 1) % n_theta
        tri = np.stack([np.full(n_theta, center), rim, nxt], 1)
        faces.append(tri if up else tri[:, ::-1])
        base += n_theta + 1
    return _merge([(np.concatenate(verts), np.concatenate(faces))], transform)


def _merge(parts, transform: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    verts, faces, offset = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    v = np.concatenate(verts)
    if transform is not None:
        v = v @ transform[:3, :3].T + transform[:3, 3]
    return v, np.concatenate(faces)


def _pose(x: float, y: float, z: float, yaw_deg: float | int = 0.0) -> np.ndarray:
    t = trimesh.transformations.rotation_matrix(np.deg2rad(yaw_deg), (0, 0, 1))
    t[:3, 3] = (x, y, z)
    return t


# --------------------------------------------------------------------------- painting
def _paint(verts, faces, base_rgb, pattern: str, rng: np.random.Generator) -> np.ndarray:
    """Per-face RGBA colors: base color x pattern x seeded jitter x baked shading."""
    tri = verts[faces]
    centroid = tri.mean(1)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    x, y, z = centroid.T
    n = len(faces)
    if pattern == "tiles":  # 0.5 m floor tiles in two tones
        f = np.where((np.floor(x / 0.5) + np.floor(y / 0.5)) % 2 == 0, 1.0, 0.72)
    elif pattern == "planks":  # wood planks along x with per-plank tone
        plank = np.floor(y / 0.2)
        f = 0.8 + 0.2 * np.sin(plank * 12.9898 + 78.233 * np.floor(x / 1.2 + 0.37 * plank)) ** 2
    elif pattern == "bricks":  # staggered bricks on walls (by height and along-wall coordinate)
        row = np.floor(z / 0.3)
        along = np.where(np.abs(normals[:, 0]) > np.abs(normals[:, 1]), y, x)
        f = np.where((np.floor(along / 0.6 + 0.5 * (row % 2)) + row) % 2 == 0, 1.0, 0.8)
    elif pattern == "stripes":  # horizontal bands (shelves, cabinets)
        f = np.where(np.floor(z / 0.25) % 2 == 0, 1.0, 0.75)
    else:  # "noise": blotches at two scales
        f = 0.85 + 0.15 * np.sin(2.1 * x + 1.3 * y + 0.7) * np.cos(1.7 * y - 2.3 * z + 0.2)
    jitter = 1.0 + 0.08 * rng.uniform(-1.0, 1.0, n)
    tint = 1.0 + 0.04 * rng.uniform(-1.0, 1.0, (n, 3))
    rgb = np.asarray(base_rgb, dtype=np.float64)[None] * (f * jitter * baked_shading(normals))[:, None] * tint
    rgba = np.empty((n, 4), dtype=np.uint8)
    rgba[:, :3] = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    rgba[:, 3] = 255
    return rgba


class _Builder:
    """Accumulates painted parts of one scene (interior coordinates, floor at ``z0``)."""

    def __init__(self, name: str, *, cell: float = 0.15, z0: float = 0.0, wall_height: float = 2.5):
        self.name = name
        self.rng = np.random.default_rng(zlib.crc32(name.encode()))
        self.cell = cell
        self.z0 = z0
        self.wall_height = wall_height
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def _color(self, base=None) -> np.ndarray:
        if base is None:
            base = self.rng.uniform(0.3, 0.85, 3)
        return np.asarray(base, dtype=np.float64)

    def _add(self, vf, color, pattern):
        verts, faces = vf
        self.parts.append((verts, faces, _paint(verts, faces, self._color(color), pattern, self.rng)))

    # -- structure
    def floor(self, x0, y0, x1, y1, color=(0.62, 0.58, 0.52), pattern="tiles"):
        """Floor plane ``[x0, x1] x [y0, y1]`` at ``z0`` facing up."""
        self._add(_grid_rect((x0, y0, self.z0), (x1 - x0, 0, 0), (0, y1 - y0, 0), self.cell), color, pattern)

    def wall(self, p0, p1, *, thickness=0.1, color=(0.85, 0.82, 0.74), pattern="bricks", height=None):
        """Wall from ``p0`` to ``p1`` (xy), centered on that line."""
        h = self.wall_height if height is None else height
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        d = p1 - p0
        length = float(np.linalg.norm(d))
        yaw = np.rad2deg(np.arctan2(d[1], d[0]))
        c = (p0 + p1) / 2
        self._add(_box((length, thickness, h), _pose(c[0], c[1], self.z0 + h / 2, yaw), self.cell), color, pattern)

    def room(self, x0, y0, x1, y1, *, thickness=0.1, **kw):
        """Floor plus four walls whose inner faces are at the given interior bounds."""
        self.floor(x0 - thickness, y0 - thickness, x1 + thickness, y1 + thickness)
        h = thickness / 2
        self.wall((x0 - 2 * h, y0 - h), (x1 + 2 * h, y0 - h), thickness=thickness, **kw)
        self.wall((x0 - 2 * h, y1 + h), (x1 + 2 * h, y1 + h), thickness=thickness, **kw)
        self.wall((x0 - h, y0), (x0 - h, y1), thickness=thickness, **kw)
        self.wall((x1 + h, y0), (x1 + h, y1), thickness=thickness, **kw)

    # -- furniture (xy center, sizes in meters, yaw in degrees)
    def box(self, x, y, sx, sy, sz, *, yaw=0.0, z=0.0, color=None, pattern="noise"):
        """Box (crate, cabinet, sofa block) standing at height ``z`` above the floor."""
        self._add(_box((sx, sy, sz), _pose(x, y, self.z0 + z + sz / 2, yaw), self.cell), color, pattern)

    def pillar(self, x, y, radius, *, height=None, square=False, color=(0.75, 0.74, 0.7)):
        """Round (or square) pillar from the floor to the wall height."""
        h = self.wall_height if height is None else height
        if square:
            self.box(x, y, 2 * radius, 2 * radius, h, color=color, pattern="stripes")
        else:
            self._add(_cylinder(radius, h, _pose(x, y, self.z0), self.cell), color, "stripes")

    def table(self, x, y, sx, sy, *, height=0.75, yaw=0.0, leg=0.06, top=0.04, color=None):
        """Table: a top slab on four square legs inset 0.05 m from the corners."""
        color = self._color(color)
        c, s = np.cos(np.deg2rad(yaw)), np.sin(np.deg2rad(yaw))
        self.box(x, y, sx, sy, top, yaw=yaw, z=height - top, color=color, pattern="planks")
        for dx in (-1, 1):
            for dy in (-1, 1):
                lx, ly = dx * (sx / 2 - 0.05 - leg / 2), dy * (sy / 2 - 0.05 - leg / 2)
                self.box(x + c * lx - s * ly, y + s * lx + c * ly, leg, leg, height - top, yaw=yaw, color=color * 0.8)

    def chair(self, x, y, *, yaw=0.0, color=None):
        """Chair 0.45 x 0.45 m: seat at 0.45 m, four legs, a backrest on the local -y side."""
        color = self._color(color)
        self.table(x, y, 0.45, 0.45, height=0.45, yaw=yaw, leg=0.04, top=0.04, color=color)
        c, s = np.cos(np.deg2rad(yaw)), np.sin(np.deg2rad(yaw))
        by = -0.205
        self.box(x - s * by, y + c * by, 0.45, 0.04, 0.45, yaw=yaw, z=0.45, color=color, pattern="noise")

    def shelf(self, x, y, width, depth, height, *, boards=4, yaw=0.0, color=None, books=True):
        """Open shelf: two side panels, a back panel, ``boards`` boards (the lowest at 0.05 m), optional books."""
        color = self._color(color)
        c, s = np.cos(np.deg2rad(yaw)), np.sin(np.deg2rad(yaw))

        def at(lx, ly):
            return x + c * lx - s * ly, y + s * lx + c * ly

        t = 0.03
        for sx in (-1, 1):
            self.box(*at(sx * (width / 2 - t / 2), 0), t, depth, height, yaw=yaw, color=color, pattern="stripes")
        self.box(*at(0, depth / 2 - t / 2), width - 2 * t, t, height, yaw=yaw, color=color * 0.85, pattern="stripes")
        levels = np.linspace(0.05, height - t, boards)
        for zb in levels:
            self.box(*at(0, 0), width - 2 * t, depth - t, t, yaw=yaw, z=zb, color=color, pattern="planks")
        if books:
            gap = levels[1] - levels[0] if boards > 1 else 0.3
            for zb in levels[:-1]:
                lx = -width / 2 + t + 0.02
                while True:
                    bw = float(self.rng.uniform(0.05, 0.18))
                    if lx + bw > width / 2 - t - 0.02:
                        break
                    bh = float(self.rng.uniform(0.5, 0.85)) * gap
                    bd = float(self.rng.uniform(0.6, 0.9)) * (depth - t)
                    self.box(*at(lx + bw / 2, (depth - t) / 2 - bd / 2), bw, bd, bh, yaw=yaw, z=zb + t,
                             color=None, pattern="noise")
                    lx += bw + float(self.rng.uniform(0.0, 0.04))

    def build(self, path_xy, *, source: str = "procedural") -> Scene:
        """One painted mesh and the path at robot height; checks the clearance profile."""
        verts, faces = _merge([(v, f) for v, f, _ in self.parts])
        colors = np.concatenate([c for _, _, c in self.parts])
        mesh = trimesh.Trimesh(verts, faces, face_colors=colors, process=False)
        path_xy = np.asarray(path_xy, dtype=np.float64)
        path = np.column_stack([path_xy, np.full(len(path_xy), self.z0 + ROBOT_HEIGHT)])
        scene = Scene(self.name, mesh, path, self.z0, floor_source="known", source=source)
        _check_path(scene)
        return scene


def _check_path(scene: Scene) -> None:
    """The design contract of a procedural path: 10 free waypoints, clearance < 0.15 m and > 1.5 m."""
    if scene.path.shape != (10, 3):
        raise AssertionError(f"procedural scene {scene.name!r}: path has shape {scene.path.shape}, expected (10, 3)")
    obstacles = scene.obstacle_mesh()
    d = geometry.closest_distance(obstacles, scene.path)
    if np.any(d < 0.02):  # (the tests also check that no waypoint is inside an obstacle)
        raise AssertionError(f"procedural scene {scene.name!r}: waypoints not in free space: clearance {np.round(d, 3)}")
    if not (d.min() < 0.15 and d.max() > 1.5):
        raise AssertionError(f"procedural scene {scene.name!r}: clearance profile {np.round(d, 3)} misses <0.15 / >1.5")


# --------------------------------------------------------------------------- the suite
def _default() -> Scene:
    b = _Builder("default", cell=0.15)
    b.room(0, 0, 4, 4)
    b.box(3.5, 0.5, 0.6, 0.6, 0.8, color=(0.75, 0.45, 0.3))
    b.table(0.55, 3.45, 0.7, 0.7, color=(0.55, 0.38, 0.25))
    b.pillar(3.45, 3.45, 0.2)
    b.shelf(0.2, 1.0, 0.9, 0.3, 1.6, yaw=90, boards=4, color=(0.35, 0.45, 0.6))
    path = [(0.6, 0.45), (1.2, 0.6), (1.8, 1.3), (2.0, 2.0), (2.5, 2.6), (3.05, 1.05), (3.1, 0.5),
            (2.6, 0.3), (2.0, 0.6), (1.3, 1.0)]
    return b.build(path)


def _office() -> Scene:
    b = _Builder("office", cell=0.15)
    b.room(0, 0, 8, 6)
    for i, x in enumerate((1.0, 2.6, 4.2)):
        b.table(x, 5.4, 1.4, 0.7, color=(0.6, 0.5, 0.4))
        b.chair(x, 4.75, yaw=180)
    b.shelf(7.8, 3.5, 1.8, 0.35, 2.0, yaw=90, boards=5)
    b.shelf(7.8, 1.4, 1.8, 0.35, 2.0, yaw=90, boards=5)
    b.box(0.5, 0.5, 0.8, 0.6, 1.1, color=(0.4, 0.42, 0.45), pattern="stripes")  # filing cabinet
    b.table(2.5, 0.9, 1.6, 0.8, color=(0.7, 0.6, 0.45))
    b.chair(3.6, 0.9, yaw=90)
    b.pillar(5.2, 2.2, 0.25, square=True)
    path = [(0.6, 1.4), (1.2, 2.3), (2.2, 2.6), (3.2, 2.9), (4.5, 2.3), (4.85, 2.2), (5.6, 3.1),
            (6.3, 2.5), (7.3, 2.4), (7.5, 0.6)]
    return b.build(path)


def _corridor() -> Scene:
    b = _Builder("corridor", cell=0.2)
    # corridor x in [0, 9], y in [0, 2]; lobby x in [9, 14], y in [-1.5, 3.5]
    b.floor(-0.1, -1.6, 14.1, 3.6)
    b.wall((-0.15, -0.05), (9.05, -0.05))
    b.wall((-0.15, 2.05), (9.05, 2.05))
    b.wall((-0.05, 0.0), (-0.05, 2.0))
    b.wall((9.05, -1.55), (9.05, 0.0))
    b.wall((9.05, 2.0), (9.05, 3.55))
    b.wall((8.95, -1.55), (14.15, -1.55))
    b.wall((8.95, 3.55), (14.15, 3.55))
    b.wall((14.1, -1.55), (14.1, 3.55))
    for x in (2.0, 4.5, 7.0):  # pilasters and radiators along the corridor
        b.box(x, 0.12, 0.3, 0.24, 2.5, color=(0.7, 0.7, 0.72), pattern="stripes")
        b.box(x + 1.0, 1.9, 0.8, 0.2, 0.6, color=(0.8, 0.8, 0.82), pattern="stripes")
    b.box(13.5, 3.0, 0.8, 0.8, 0.9, color=(0.5, 0.3, 0.25))
    b.table(12.8, -0.8, 1.2, 0.8)
    b.pillar(13.4, 1.0, 0.2)
    path = [(0.5, 1.0), (1.6, 1.0), (2.0, 0.34), (3.2, 0.9), (4.8, 1.1), (6.4, 1.0), (8.0, 1.2),
            (9.5, 1.0), (11.5, 1.0), (12.8, 0.3)]
    return b.build(path)


def _living_room() -> Scene:
    b = _Builder("living_room", cell=0.15)
    b.room(0, 0, 6, 5)
    b.box(3.0, 4.45, 2.2, 0.9, 0.45, color=(0.35, 0.4, 0.55))  # sofa seat
    b.box(3.0, 4.85, 2.2, 0.2, 0.85, color=(0.32, 0.37, 0.5))  # sofa back
    b.table(3.6, 3.35, 1.0, 0.6, height=0.42, color=(0.5, 0.35, 0.2))  # coffee table
    b.shelf(3.0, 0.2, 2.0, 0.4, 0.6, boards=2, color=(0.25, 0.25, 0.28))  # TV bench
    b.box(3.0, 0.15, 1.2, 0.06, 0.7, z=0.8, color=(0.08, 0.08, 0.1))  # TV
    b.chair(5.2, 2.2, yaw=90)
    b.pillar(0.4, 4.6, 0.18)  # floor lamp
    b.box(5.6, 0.4, 0.6, 0.6, 0.9, color=(0.45, 0.6, 0.4), pattern="noise")  # plant box
    path = [(0.6, 0.6), (1.5, 1.2), (1.6, 2.0), (3.6, 2.96), (4.2, 3.6), (5.0, 3.0), (5.2, 1.5),
            (5.2, 0.8), (4.4, 0.9), (1.8, 3.7)]
    return b.build(path)


def _kitchen() -> Scene:
    b = _Builder("kitchen", cell=0.15)
    b.room(0, 0, 6, 5)
    b.box(3.0, 4.7, 5.8, 0.6, 0.9, color=(0.9, 0.88, 0.82), pattern="stripes")  # counter run
    b.box(3.0, 4.8, 5.8, 0.35, 0.7, z=1.5, color=(0.7, 0.55, 0.4), pattern="stripes")  # wall cabinets
    b.box(0.3, 2.5, 0.6, 1.0, 1.9, color=(0.85, 0.85, 0.88), pattern="stripes")  # fridge
    b.box(3.0, 0.8, 1.8, 0.7, 0.9, color=(0.55, 0.4, 0.3), pattern="planks")  # island
    b.table(5.2, 1.0, 0.9, 0.9, color=(0.6, 0.5, 0.35))
    b.chair(5.2, 1.75, yaw=180)
    path = [(0.8, 0.6), (1.6, 0.5), (2.0, 1.1), (2.4, 2.3), (3.0, 2.8), (4.0, 3.4), (4.5, 4.0),
            (3.0, 4.28), (1.2, 3.8), (0.72, 2.4)]
    return b.build(path)


def _warehouse() -> Scene:
    b = _Builder("warehouse", cell=0.25, wall_height=3.0)
    b.room(0, 0, 20, 12)
    for row_y in (2.0, 4.5):
        for x in (2.5, 6.8, 11.1):
            b.shelf(x, row_y, 4.0, 0.8, 2.2, boards=4, color=(0.25, 0.35, 0.6), books=False)
            for k in range(3):  # crates on the racks
                b.box(x - 1.2 + 1.2 * k, row_y, 0.8, 0.6, 0.45, z=0.08, color=(0.6, 0.45, 0.3))
    for x in (5.0, 10.0, 15.0):
        b.pillar(x, 8.0, 0.3, square=True, height=3.0)
    for k in range(3):  # pallets along the far wall
        b.box(16.0 + 1.3 * k, 11.2, 1.0, 1.0, float(b.rng.uniform(0.6, 1.4)), color=(0.55, 0.45, 0.3))
    b.box(18.5, 3.0, 1.2, 2.4, 1.2, color=(0.7, 0.3, 0.2))
    path = [(0.8, 6.5), (2.5, 6.2), (4.5, 7.0), (4.85, 7.5), (7.5, 8.5), (10.0, 9.8), (12.5, 6.5),
            (15.0, 5.5), (17.5, 7.0), (18.5, 4.3)]
    return b.build(path)


def _library() -> Scene:
    b = _Builder("library", cell=0.2)
    b.room(0, 0, 10, 8)
    for x in (1.5, 3.5, 5.5):
        b.shelf(x, 1.8, 2.4, 0.4, 2.0, boards=5, yaw=90)
        b.shelf(x + 0.4, 1.8, 2.4, 0.4, 2.0, boards=5, yaw=270)
    b.table(7.8, 6.0, 2.0, 1.0, color=(0.5, 0.33, 0.2))
    for dx in (-0.6, 0.6):
        b.chair(7.8 + dx, 5.25)
        b.chair(7.8 + dx, 6.75, yaw=180)
    b.shelf(5.0, 7.8, 3.0, 0.35, 2.2, boards=6, yaw=180)
    b.pillar(9.4, 0.6, 0.25)
    path = [(0.6, 4.5), (2.5, 2.6), (2.5, 3.8), (4.5, 4.4), (5.0, 5.0), (6.5, 4.5), (8.2, 3.5),
            (9.0, 1.0), (9.04, 0.6), (8.2, 2.3)]
    return b.build(path)


def _hall() -> Scene:
    b = _Builder("hall", cell=0.2, wall_height=3.0)
    b.room(0, 0, 14, 10)
    for x in (2.0, 5.0, 8.0, 11.0):
        for y in (2.5, 7.5):
            b.pillar(x, y, 0.3, height=3.0)
    for x in (3.5, 9.5):
        b.box(x, 5.0, 1.8, 0.45, 0.45, color=(0.45, 0.3, 0.2), pattern="planks")  # benches
    b.shelf(7.0, 9.8, 3.0, 0.35, 1.8, yaw=180, boards=4)
    path = [(0.7, 5.0), (1.55, 3.2), (2.0, 2.1), (3.5, 1.2), (5.0, 1.3), (6.5, 3.0), (6.5, 5.0),
            (8.0, 6.5), (11.0, 7.95), (12.8, 5.0)]
    return b.build(path)


def _classroom() -> Scene:
    b = _Builder("classroom", cell=0.2)
    b.room(0, 0, 9, 7)
    for i, x in enumerate((1.5, 3.2, 4.9)):
        for j, y in enumerate((1.2, 2.8)):
            b.table(x, y, 1.2, 0.6, color=(0.65, 0.55, 0.4))
            b.chair(x, y - 0.55)
    b.table(7.6, 1.5, 1.6, 0.8, color=(0.45, 0.3, 0.2))  # teacher
    b.box(8.85, 3.5, 0.1, 3.0, 1.2, z=0.9, color=(0.12, 0.25, 0.15))  # blackboard
    b.shelf(1.5, 6.8, 2.5, 0.35, 1.2, boards=3, yaw=180)
    b.shelf(4.5, 6.8, 2.5, 0.35, 1.2, boards=3, yaw=180)
    path = [(0.6, 0.5), (0.8, 2.0), (2.35, 2.0), (3.2, 2.1), (4.0, 3.8), (5.5, 4.8), (6.8, 4.2),
            (7.6, 2.3), (6.5, 0.5), (6.0, 2.7)]
    return b.build(path)


def _storage() -> Scene:
    b = _Builder("storage", cell=0.15)
    b.room(0, 0, 7, 7)
    # clutter along the walls, sizes from the seed
    for k, (x, y) in enumerate([(0.5, 0.5), (1.5, 0.45), (2.6, 0.5), (4.4, 0.5), (5.5, 0.45), (6.5, 0.5),
                                (0.5, 6.5), (1.6, 6.5), (5.4, 6.5), (6.5, 6.5), (0.45, 2.2), (0.45, 4.8),
                                (6.55, 2.0), (6.55, 4.4)]):
        s = float(b.rng.uniform(0.6, 0.85))
        b.box(x, y, s, s, float(b.rng.uniform(0.5, 1.4)), yaw=float(b.rng.uniform(-10, 10)), color=None)
    b.box(3.5, 6.6, 1.6, 0.7, 0.7, color=(0.6, 0.45, 0.3))
    b.shelf(3.5, 0.25, 1.2, 0.4, 1.8, boards=4)
    path = [(1.0, 1.5), (2.0, 1.6), (3.5, 2.0), (3.5, 3.5), (4.6, 4.6), (5.5, 5.0), (4.5, 5.8),
            (3.5, 6.13), (2.5, 5.0), (1.5, 3.5)]
    return b.build(path)


def _two_rooms() -> Scene:
    b = _Builder("two_rooms", cell=0.15, z0=0.5)  # a raised floor: z0 = 0.5 m
    b.room(0, 0, 10, 5)
    b.wall((5.0, -0.0), (5.0, 2.0))  # dividing wall with a 1 m door at y in [2, 3]
    b.wall((5.0, 3.0), (5.0, 5.0))
    b.table(1.2, 4.3, 1.2, 0.7)
    b.shelf(0.2, 1.5, 1.8, 0.35, 1.8, yaw=90, boards=5)
    b.box(8.5, 4.4, 1.6, 0.8, 0.8, color=(0.3, 0.5, 0.45))
    b.chair(7.0, 1.0, yaw=45)
    b.pillar(9.5, 0.5, 0.2)
    path = [(1.0, 0.6), (2.0, 1.5), (2.8, 2.3), (5.0, 2.1), (5.6, 2.5), (7.5, 2.6), (8.5, 3.3),
            (9.1, 2.0), (9.2, 0.8), (8.0, 0.5)]
    return b.build(path)


def _lab() -> Scene:
    b = _Builder("lab", cell=0.2)
    b.room(0, 0, 8, 8)
    for y in (1.5, 6.5):
        b.box(2.5, y, 3.0, 0.8, 0.9, color=(0.85, 0.85, 0.85), pattern="stripes")  # benches
        b.shelf(2.5, y, 3.0, 0.3, 0.6, boards=2, books=False, color=(0.4, 0.5, 0.55))
    b.pillar(6.0, 2.0, 0.25, square=True)
    b.pillar(6.0, 6.0, 0.25, square=True)
    b.box(7.6, 4.0, 0.8, 1.5, 1.8, color=(0.3, 0.35, 0.5), pattern="stripes")  # fume hood
    b.table(0.6, 4.0, 0.8, 1.6)
    path = [(0.6, 0.6), (1.5, 2.2), (2.5, 2.0), (4.0, 4.0), (5.0, 3.5), (6.0, 2.4), (6.5, 3.5),
            (6.8, 5.0), (5.0, 5.5), (3.0, 5.0)]
    return b.build(path)


_SCENES: dict[str, Callable[[], Scene]] = {
    "default": _default,
    "office": _office,
    "corridor": _corridor,
    "living_room": _living_room,
    "kitchen": _kitchen,
    "warehouse": _warehouse,
    "library": _library,
    "hall": _hall,
    "classroom": _classroom,
    "storage": _storage,
    "two_rooms": _two_rooms,
    "lab": _lab,
}


def suite() -> list[str]:
    """Names of the procedural suite, ``"default"`` first."""
    return list(_SCENES)


def procedural(name: str = DEFAULT_SCENE) -> Scene:
    """The procedural scene ``name`` (see :func:`suite`); the same name gives identical geometry."""
    try:
        builder = _SCENES[name]
    except KeyError:
        raise ValueError(f"procedural: unknown scene {name!r}; choose one of {suite()}") from None
    return builder()
