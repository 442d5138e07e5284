"""Furnished apartments: 2-4 rooms with doors, real furniture models and a robot path (docs/groundtruth.md).

A seed gives one apartment; the named set ``apartment_0`` .. ``apartment_5`` (:func:`furnished_suite`)
fixes six of them. The rules:

**Layout.** The apartment is a rectangle cut into 1-3 columns (widths 3.2-4.8 m) and each column
into one or two rooms (a two-room column is cut at 42-58 % of the depth); the depth is 3.8-5.2 m,
or 6.2-7.6 m where a column holds two rooms. Sizes are rounded to 5 cm. Walls are boxes of
``WALL_THICKNESS`` on the wall center lines, ``WALL_HEIGHT`` high; a door is an opening of
``DOOR_WIDTH`` x ``DOOR_HEIGHT`` with a lintel box above it, its edges at least 0.3 m from the
room corners. Doors join rooms that share at least 1.6 m of wall, along a seeded spanning tree of
the rooms (every room is reachable, no loops). The largest room is the living room; the others are a
kitchen, an office and a bedroom in seeded order. Each room has its own tiled floor. No ceiling.

**Furniture** (models from :mod:`raem_jax.scenes._furniture`, chosen by role per room type):
a living room gets a sofa, 1-2 shelves, a dining table with 2-4 chairs and maybe an armchair; a
kitchen a run of 2-4 counter modules (at most one sink) with 1-4 upper cabinets hanging above them at
1.45 m, a fridge and a table with 2-3 chairs or stools; an office 1-2 desks each with a chair in front
and 1-2 shelves; a bedroom a bed with 1-2 nightstands beside it, a wardrobe and maybe a shelf.
Every piece is turned by a multiple of 90 degrees (exact rotations: coordinates are swapped and
negated, never multiplied by a cosine), so its axis-aligned bounding box is the box of its model.
Interpenetration is ruled out on that proxy: the boxes of two pieces are at least ``GAP`` apart
along some axis (disjoint boxes hold disjoint meshes). Every box lies inside its room; pieces that
stand against a wall (sofa, shelves, counters, upper cabinets, fridge, desks, bed, nightstands,
wardrobe) have their back ``WALL_GAP`` from the wall's inner face and face into the room; chairs
face their table or desk from 5-20 cm away; no box enters a door's keep-out (the door's width plus
0.1 m each side, ``DOOR_KEEP`` deep on both sides). A placement that breaks a rule is redrawn (up to 60 times).

**Path.** Ten waypoints at ``ROBOT_HEIGHT`` above the floor through 2 or 3 rooms joined by doors,
the door centers among them. Waypoints come from a 10 cm grid whose lower bound of the clearance
(the distance to the nearest wall or piece box) is at least ``MIN_CLEARANCE``; at least 3 of them
are under ``NEAR`` from a piece of furniture (exact distance to its mesh: table legs, chair backs, a
sofa's side) and at least 2 are over ``FAR`` from anything (box lower bound); the waypoints of a
room, its doors included, are at least 0.5 m apart. Consecutive waypoints are joined by straight
segments that keep at least 5 cm from every box, so a ground robot can drive the path. The build
re-checks the contract with exact mesh distances (floor faces excluded as everywhere else) and
draws a new apartment from the same generator if it fails.

**Colors.** Furniture faces carry the models' baked albedo (texture or material color) times 8 %
seeded jitter and 4 % tint times the fixed Lambertian shading of the procedural suite
(:func:`raem_jax.scenes.baked_shading`, applied after the piece's rotation); floors and walls are
painted by the procedural suite's builder. So a furnished scene renders unlit (``lighting="flat"``)
like the suite.

Determinism: the seed drives one :class:`numpy.random.Generator` (PCG64); geometry is built from
sums and exact quarter turns of the vendored float32 vertices, so the same name gives the same
vertices, faces, colors and path on every call and machine.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools

import numpy as np
import trimesh

from . import _geometry as geometry
from ._furniture import catalog, load_model
from ._procedural import _Builder, baked_shading
from ._scene import FLOOR_MARGIN, ROBOT_HEIGHT, Scene

__all__ = [
    "Apartment",
    "Door",
    "Piece",
    "Room",
    "apartment",
    "furnished",
    "furnished_layout",
    "furnished_suite",
    "DOOR_HEIGHT",
    "DOOR_KEEP",
    "DOOR_WIDTH",
    "FAR",
    "GAP",
    "MIN_CLEARANCE",
    "NEAR",
    "WALL_GAP",
    "WALL_HEIGHT",
    "WALL_THICKNESS",
]

WALL_THICKNESS = 0.1  #: meters
WALL_HEIGHT = 2.5  #: meters
DOOR_WIDTH = 0.9  #: meters
DOOR_HEIGHT = 2.05  #: meters (the lintel fills the opening above)
DOOR_KEEP = 0.9  #: depth of a door's furniture keep-out on each side (meters)
WALL_GAP = 0.01  #: a wall-standing piece's back to the wall's inner face (meters)
GAP = 0.02  #: least distance between the bounding boxes of two pieces along a separating axis (meters)
MIN_CLEARANCE = 0.1  #: least distance from a waypoint to any surface, floor included (meters)
NEAR = 0.3  #: a waypoint this close to a piece of furniture is near it (meters)
FAR = 1.0  #: a waypoint this far from every obstacle is far (meters)

_GRID = 0.1  # waypoint grid (meters)
_SEGMENT_CLEARANCE = 0.05  # least box distance along the path's segments (meters)
_SPREAD = 0.5  # least distance between two waypoints of one room, its doors included (meters)
_DOOR_MARGIN = 0.3  # door edge to the room corner (meters)
_TRIES = 60  # placements drawn per piece
_ATTEMPTS = 40  # apartments drawn per seed before giving up
_UPPER_ELEVATION = 1.45  # bottom of the kitchen's upper cabinets (meters)
_FLOOR_COLORS = {"living": (0.62, 0.5, 0.38), "kitchen": (0.74, 0.73, 0.68), "office": (0.52, 0.53, 0.56), "bedroom": (0.64, 0.52, 0.44)}

#: The named apartments: name -> (seed, number of rooms).
APARTMENTS = {f"apartment_{k}": (k, 2 + k % 3) for k in range(6)}


# --------------------------------------------------------------------------- records
@dataclasses.dataclass(frozen=True)
class Room:
    """A room: its type (``living``, ``kitchen``, ``office``, ``bedroom``) and interior ``(x0, y0, x1, y1)`` (inner wall faces)."""

    kind: str
    interior: tuple[float, float, float, float]

    def contains(self, xy, margin: float = 0.0) -> np.ndarray:
        """Whether points (..., 2+) lie inside the interior shrunk by ``margin``: a boolean array of shape (...)."""
        p = np.asarray(xy, dtype=np.float64)
        x0, y0, x1, y1 = self.interior
        return np.asarray((p[..., 0] >= x0 + margin) & (p[..., 0] <= x1 - margin) & (p[..., 1] >= y0 + margin) & (p[..., 1] <= y1 - margin))


@dataclasses.dataclass(frozen=True)
class Door:
    """A door between ``rooms``: its opening, a box ``(lo, hi)`` cut out of the wall (z from the floor to ``DOOR_HEIGHT``)."""

    rooms: tuple[int, int]
    opening: tuple[tuple[float, float, float], tuple[float, float, float]]

    @property
    def center(self) -> np.ndarray:
        """The opening's center on the floor, (x, y)."""
        lo, hi = np.asarray(self.opening[0]), np.asarray(self.opening[1])
        return (lo[:2] + hi[:2]) / 2


@dataclasses.dataclass(frozen=True)
class Piece:
    """A placed piece of furniture: model id, role, room index, quarter turns, its box ``(lo, hi)`` and its faces ``[start, stop)`` in the mesh."""

    model: str
    role: str
    room: int
    turns: int
    box: tuple[tuple[float, float, float], tuple[float, float, float]]
    faces: tuple[int, int]


@dataclasses.dataclass(frozen=True, eq=False)
class Apartment:
    """A furnished apartment: the :class:`Scene` (mesh, path, floor at z = 0) and its rooms, doors and pieces."""

    scene: Scene
    rooms: tuple[Room, ...]
    doors: tuple[Door, ...]
    pieces: tuple[Piece, ...]
    seed: int


# --------------------------------------------------------------------------- geometry helpers
def _turn(xy: np.ndarray, k: int) -> np.ndarray:
    """Rotate (..., 2) points by ``k`` quarter turns counterclockwise, exactly (swaps and sign flips)."""
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([(x, -y, -x, y)[k % 4], (y, x, -y, -x)[k % 4]], axis=-1)


def _turns_to_face(direction) -> int:
    """Quarter turns that take a model's front (-y) to the unit axis ``direction`` (dx, dy)."""
    return {(0, -1): 0, (1, 0): 1, (0, 1): 2, (-1, 0): 3}[(int(direction[0]), int(direction[1]))]


def _box_distance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance (N,) from points (N, 3) to the nearest of the boxes ``[lo, hi]`` (M, 3): a lower bound of the distance to what they hold."""
    if len(lo) == 0:
        return np.full(len(points), np.inf)
    d = np.maximum(np.maximum(lo[None] - points[:, None], points[:, None] - hi[None]), 0.0)
    return np.sqrt(np.min(np.sum(d * d, axis=-1), axis=1))


def _separated(lo, hi, others_lo, others_hi, gap: float) -> bool:
    """Whether box ``[lo, hi]`` is at least ``gap`` from each other box along some axis."""
    if len(others_lo) == 0:
        return True
    apart = (others_lo >= hi + gap) | (lo >= others_hi + gap)
    return bool(np.all(np.any(apart, axis=1)))


# --------------------------------------------------------------------------- layout
@dataclasses.dataclass
class _Layout:
    cells: list  # centerline rectangles (x0, y0, x1, y1) per room
    rooms: list  # Room
    doors: list  # Door
    walls: list  # (lo, hi) wall and lintel boxes
    keepouts: list  # (x0, y0, x1, y1) door keep-outs


def _round5(x: float) -> float:
    return round(float(x) * 20.0) / 20.0


def _layout(rng: np.random.Generator, n_rooms: int) -> _Layout:
    t = WALL_THICKNESS
    shapes = {2: [(1, 1)], 3: [(1, 2), (2, 1), (1, 1, 1)], 4: [(2, 2), (1, 1, 2), (2, 1, 1)]}[n_rooms]
    shape = shapes[int(rng.integers(len(shapes)))]
    widths = [_round5(rng.uniform(3.2, 4.8)) for _ in shape]
    depth = _round5(rng.uniform(6.2, 7.6) if max(shape) == 2 else rng.uniform(3.8, 5.2))
    xs = np.concatenate([[0.0], np.cumsum(widths)])
    cells, column_of = [], []
    for c, rows in enumerate(shape):
        ys = [0.0, depth] if rows == 1 else [0.0, _round5(depth * rng.uniform(0.42, 0.58)), depth]
        for r in range(rows):
            cells.append((float(xs[c]), ys[r], float(xs[c + 1]), ys[r + 1]))
            column_of.append(c)
    # adjacency: (a, b, axis of the wall line, its coordinate, lo, hi of the shared center-line segment)
    edges = []
    for a, b in itertools.combinations(range(len(cells)), 2):
        ca, cb = cells[a], cells[b]
        if column_of[a] == column_of[b] and ca[3] == cb[1]:
            edges.append((a, b, 0, ca[3], ca[0], ca[2]))
        elif column_of[b] == column_of[a] + 1 and ca[2] == cb[0]:
            lo, hi = max(ca[1], cb[1]), min(ca[3], cb[3])
            if hi - lo >= 1.6:
                edges.append((a, b, 1, ca[2], lo, hi))
    parent = list(range(len(cells)))

    def root(i):
        while parent[i] != i:
            i = parent[i]
        return i

    doors, openings = [], []  # openings: (axis, coord, s0, s1)
    for e in rng.permutation(len(edges)):
        a, b, axis, coord, lo, hi = edges[int(e)]
        if root(a) == root(b):
            continue
        parent[root(a)] = root(b)
        s_lo, s_hi = lo + t / 2 + _DOOR_MARGIN + DOOR_WIDTH / 2, hi - t / 2 - _DOOR_MARGIN - DOOR_WIDTH / 2
        s = _round5(rng.uniform(s_lo, s_hi))
        s = min(max(s, s_lo), s_hi)
        s0, s1 = s - DOOR_WIDTH / 2, s + DOOR_WIDTH / 2
        openings.append((axis, coord, s0, s1))
        if axis == 0:  # wall along x at y = coord
            opening = ((s0, coord - t / 2, 0.0), (s1, coord + t / 2, DOOR_HEIGHT))
        else:
            opening = ((coord - t / 2, s0, 0.0), (coord + t / 2, s1, DOOR_HEIGHT))
        doors.append(Door((int(a), int(b)), opening))
    width = float(xs[-1])
    lines = [(0, 0.0, -t / 2, width + t / 2), (0, depth, -t / 2, width + t / 2), (1, 0.0, t / 2, depth - t / 2), (1, width, t / 2, depth - t / 2)]
    lines += [(1, float(x), t / 2, depth - t / 2) for x in xs[1:-1]]
    for c, rows in enumerate(shape):
        if rows == 2:
            split = [cell for cell, col in zip(cells, column_of) if col == c][0][3]
            lines.append((0, split, float(xs[c]) + t / 2, float(xs[c + 1]) - t / 2))
    walls = []
    for axis, coord, lo, hi in lines:
        cuts = sorted((s0, s1) for ax, co, s0, s1 in openings if ax == axis and co == coord and lo < s0 < hi)
        solid, start = [], lo
        for s0, s1 in cuts:
            solid.append((start, s0, 0.0, WALL_HEIGHT))
            solid.append((s0, s1, DOOR_HEIGHT, WALL_HEIGHT))  # lintel
            start = s1
        solid.append((start, hi, 0.0, WALL_HEIGHT))
        for a0, a1, z0, z1 in solid:
            if axis == 0:
                walls.append(((a0, coord - t / 2, z0), (a1, coord + t / 2, z1)))
            else:
                walls.append(((coord - t / 2, a0, z0), (coord + t / 2, a1, z1)))
    keepouts = []
    for axis, coord, s0, s1 in openings:
        if axis == 0:
            keepouts.append((s0 - 0.1, coord - t / 2 - DOOR_KEEP, s1 + 0.1, coord + t / 2 + DOOR_KEEP))
        else:
            keepouts.append((coord - t / 2 - DOOR_KEEP, s0 - 0.1, coord + t / 2 + DOOR_KEEP, s1 + 0.1))
    areas = [(c[2] - c[0]) * (c[3] - c[1]) for c in cells]
    living = int(np.argmax(areas))
    others = [str(k) for k in rng.permutation(["kitchen", "office", "bedroom"])]
    kinds = []
    for i in range(len(cells)):
        kinds.append("living" if i == living else others.pop(0))
    rooms = [Room(k, (c[0] + t / 2, c[1] + t / 2, c[2] - t / 2, c[3] - t / 2)) for k, c in zip(kinds, cells)]
    return _Layout(cells, rooms, doors, walls, keepouts)


# --------------------------------------------------------------------------- furnishing
class _Furnisher:
    """Places pieces into the rooms of a layout under the rules of the module docstring."""

    def __init__(self, rng: np.random.Generator, layout: _Layout):
        self.rng = rng
        self.layout = layout
        self.models = {m.id: m for m in catalog()}
        self.placed: list[tuple[str, str, int, int, np.ndarray, np.ndarray, np.ndarray]] = []  # model, role, room, turns, pos, lo, hi

    def _bounds(self, model_id: str, turns: int) -> tuple[np.ndarray, np.ndarray]:
        v = load_model(model_id)[0]
        lo, hi = v.min(0), v.max(0)
        corners = _turn(np.array([[lo[0], lo[1]], [hi[0], hi[1]]]), turns)
        return np.r_[corners.min(0), lo[2]], np.r_[corners.max(0), hi[2]]

    def _fits(self, room: int, lo: np.ndarray, hi: np.ndarray) -> bool:
        x0, y0, x1, y1 = self.layout.rooms[room].interior
        eps = 1e-9
        if lo[0] < x0 + WALL_GAP - eps or lo[1] < y0 + WALL_GAP - eps or hi[0] > x1 - WALL_GAP + eps or hi[1] > y1 - WALL_GAP + eps:
            return False
        for k0, k1, k2, k3 in self.layout.keepouts:
            if lo[0] < k2 and hi[0] > k0 and lo[1] < k3 and hi[1] > k1:
                return False
        others_lo = np.array([p[5] for p in self.placed]).reshape(-1, 3)
        others_hi = np.array([p[6] for p in self.placed]).reshape(-1, 3)
        return _separated(lo, hi, others_lo, others_hi, GAP)

    def _try(self, model_id: str, role: str, room: int, turns: int, pos) -> bool:
        blo, bhi = self._bounds(model_id, turns)
        pos = np.asarray(pos, dtype=np.float64)
        lo, hi = blo + pos, bhi + pos
        if not self._fits(room, lo, hi):
            return False
        self.placed.append((model_id, role, room, turns, pos, lo, hi))
        return True

    def _choose(self, role: str, exclude=()) -> str:
        ids = [m.id for m in self.models.values() if m.role == role and m.id not in exclude]
        return ids[int(self.rng.integers(len(ids)))]

    # -- placement modes
    def against_wall(self, model_id: str, role: str, room: int, *, side: str | None = None, along=None, z: float = 0.0) -> bool:
        """Back to a wall (``side`` in S, N, W, E; seeded if None), at a seeded position along it (or ``along``, the box's low edge)."""
        x0, y0, x1, y1 = self.layout.rooms[room].interior
        for _ in range(_TRIES if along is None else 1):
            s = side or "SNWE"[int(self.rng.integers(4))]
            normal = {"S": (0, 1), "N": (0, -1), "W": (1, 0), "E": (-1, 0)}[s]
            turns = _turns_to_face(normal)
            blo, bhi = self._bounds(model_id, turns)
            a = 0 if s in "SN" else 1  # the axis along the wall
            b = 1 - a
            face = {"S": y0, "N": y1, "W": x0, "E": x1}[s]
            pos = np.zeros(3)
            pos[b] = face + WALL_GAP - blo[b] if s in "SW" else face - WALL_GAP - bhi[b]
            lo_a, hi_a = ((x0, x1) if a == 0 else (y0, y1))
            if along is None:
                span = (lo_a + WALL_GAP - blo[a], hi_a - WALL_GAP - bhi[a])
                if span[1] < span[0]:
                    continue
                pos[a] = self.rng.uniform(*span)
            else:
                pos[a] = along - blo[a]
            pos[2] = z
            if self._try(model_id, role, room, turns, pos):
                return True
        return False

    def free(self, model_id: str, role: str, room: int, *, margin: float, turns: int | None = None) -> bool:
        """Anywhere in the room at least ``margin`` from its walls, turned by ``turns`` (seeded if None)."""
        x0, y0, x1, y1 = self.layout.rooms[room].interior
        for _ in range(_TRIES):
            k = int(self.rng.integers(4)) if turns is None else turns
            blo, bhi = self._bounds(model_id, k)
            xs = (x0 + margin - blo[0], x1 - margin - bhi[0])
            ys = (y0 + margin - blo[1], y1 - margin - bhi[1])
            if xs[1] < xs[0] or ys[1] < ys[0]:
                return False
            if self._try(model_id, role, room, k, (self.rng.uniform(*xs), self.rng.uniform(*ys), 0.0)):
                return True
        return False

    def facing(self, model_id: str, role: str, room: int, target: int, side: str, offset: float, gap: float) -> bool:
        """A seat on ``side`` (S, N, W, E) of the placed piece ``target``, ``gap`` from its box, facing it, ``offset`` along the side."""
        tlo, thi = self.placed[target][5], self.placed[target][6]
        out = {"S": (0, -1), "N": (0, 1), "W": (-1, 0), "E": (1, 0)}[side]
        turns = _turns_to_face((-out[0], -out[1]))
        blo, bhi = self._bounds(model_id, turns)
        a = 0 if side in "SN" else 1
        b = 1 - a
        pos = np.zeros(3)
        pos[a] = (tlo[a] + thi[a]) / 2 + offset - (blo[a] + bhi[a]) / 2
        pos[b] = tlo[b] - gap - bhi[b] if side in "SW" else thi[b] + gap - blo[b]
        return self._try(model_id, role, room, turns, pos)

    def table_with_seats(self, table_id: str, seat_role: str, room: int, n_seats: int) -> bool:
        """A table at least 0.7 m from the walls and ``n_seats`` seats around it (at least 2 placed, else redrawn)."""
        for _ in range(8):
            mark = len(self.placed)
            if not self.free(table_id, "table", room, margin=0.7, turns=int(self.rng.integers(2))):
                return False
            lo, hi = self.placed[-1][5], self.placed[-1][6]
            seats = []
            for side in "SNWE":
                length = (hi[0] - lo[0]) if side in "SN" else (hi[1] - lo[1])
                seats += [(side, o) for o in ((-length / 4, length / 4) if length >= 1.6 else (0.0,))]
            order = self.rng.permutation(len(seats))
            seat_id = self._choose(seat_role)
            placed = 0
            for i in order[:n_seats]:
                side, off = seats[int(i)]
                if self.facing(seat_id, seat_role, room, mark, side, off + self.rng.uniform(-0.05, 0.05), self.rng.uniform(0.05, 0.15)):
                    placed += 1
            if placed >= 2:
                return True
            del self.placed[mark:]
        return False

    # -- room programs
    def living(self, room: int) -> bool:
        if not self.against_wall("sofa2", "sofa", room):
            return False
        for _ in range(int(self.rng.integers(1, 3))):
            self.against_wall(self._choose("shelf"), "shelf", room)
        table = ("table", "oakTable")[int(self.rng.integers(2))]
        if not self.table_with_seats(table, "chair", room, int(self.rng.integers(2, 5))):
            if table == "oakTable" or not self.table_with_seats("oakTable", "chair", room, int(self.rng.integers(2, 5))):
                return False
        if self.rng.uniform() < 0.7:
            self.free("armchair2", "armchair", room, margin=0.3)
        return True

    def kitchen(self, room: int) -> bool:
        n = int(self.rng.integers(2, 5))
        modules = [self._choose("counter", exclude=("sinkCabinet",)) for _ in range(n)]
        modules[int(self.rng.integers(n))] = "sinkCabinet"
        x0, y0, x1, y1 = self.layout.rooms[room].interior
        width = sum(np.ptp(load_model(m)[0][:, 0]) for m in modules) + GAP * (n - 1)
        for _ in range(_TRIES):
            side = "SNWE"[int(self.rng.integers(4))]
            lo_a, hi_a = (x0, x1) if side in "SN" else (y0, y1)
            if hi_a - lo_a - 2 * WALL_GAP < width:
                continue
            start = self.rng.uniform(lo_a + WALL_GAP, hi_a - WALL_GAP - width)
            mark, at, ok = len(self.placed), start, True
            for m in modules:
                if not self.against_wall(m, "counter", room, side=side, along=at):
                    ok = False
                    break
                a = 0 if side in "SN" else 1
                at = self.placed[-1][6][a] + GAP
            if ok:
                break
            del self.placed[mark:]
        else:
            return False
        run = self.placed[-n:]
        a = 0 if side in "SN" else 1
        for k in self.rng.permutation(n)[: int(self.rng.integers(1, n + 1))]:
            self.against_wall("upperCabinet", "upper_cabinet", room, side=side, along=run[int(k)][5][a], z=_UPPER_ELEVATION)
        if not self.against_wall("largeFridge", "fridge", room):
            return False
        table = ("tableWithTablecloth", "oakTable")[int(self.rng.integers(2))]
        seat = ("stool", "chair")[int(self.rng.integers(2))]
        return self.table_with_seats(table, seat, room, int(self.rng.integers(2, 4)))

    def office(self, room: int) -> bool:
        desks = 0
        for _ in range(int(self.rng.integers(1, 3))):
            mark = len(self.placed)
            if not self.against_wall(self._choose("desk"), "desk", room):
                continue
            turns = self.placed[mark][3]
            front = {0: "S", 1: "E", 2: "N", 3: "W"}[turns]  # the desk's front side (its model's -y)
            if self.facing(self._choose("chair"), "chair", room, mark, front, self.rng.uniform(-0.2, 0.2), self.rng.uniform(0.08, 0.2)):
                desks += 1
            else:
                del self.placed[mark:]
        for _ in range(int(self.rng.integers(1, 3))):
            self.against_wall(self._choose("shelf"), "shelf", room)
        return desks >= 1

    def bedroom(self, room: int) -> bool:
        mark = len(self.placed)
        if not self.against_wall("bed2", "bed", room):
            return False
        bed_lo, bed_hi, turns = self.placed[mark][5], self.placed[mark][6], self.placed[mark][3]
        side = {0: "N", 1: "W", 2: "S", 3: "E"}[turns]  # the wall behind the bed
        a = 0 if side in "SN" else 1
        stands = 0
        for end in self.rng.permutation(2)[: int(self.rng.integers(1, 3))]:
            w = np.ptp(load_model("bedsideTable2")[0][:, 0])
            g = self.rng.uniform(0.05, 0.1)
            at = bed_lo[a] - g - w if end == 0 else bed_hi[a] + g
            stands += self.against_wall("bedsideTable2", "nightstand", room, side=side, along=at)
        if stands == 0 or not self.against_wall("wardrobeWithSlidingDoors", "wardrobe", room):
            return False
        if self.rng.uniform() < 0.5:
            self.against_wall(self._choose("shelf"), "shelf", room)
        return True


# --------------------------------------------------------------------------- path
@functools.lru_cache(maxsize=128)
def _local_obstacle(model_id: str, on_floor: bool) -> trimesh.Trimesh:
    """A model's faces in its own frame without those that are floor when it stands on the floor (cached, with its search trees)."""
    v, f, _ = load_model(model_id)
    keep = ~np.all(v[:, 2][f] <= FLOOR_MARGIN, axis=1) if on_floor else np.ones(len(f), dtype=bool)
    return trimesh.Trimesh(v, f[keep], process=False)


def _to_local(points: np.ndarray, turns: int, pos: np.ndarray) -> np.ndarray:
    return np.column_stack([_turn(points[:, :2] - pos[:2], 4 - turns), points[:, 2] - pos[2]])


def _furniture_distance(points: np.ndarray, placed: list, within: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Exact distance (N,) from points to the nearest piece's obstacle faces and that piece (N,), for distances under ``within`` (else inf, -1).

    Each piece is queried in its model's frame (the inverse quarter turn), only for the points its box could hold nearer.
    """
    dist = np.full(len(points), np.inf)
    piece = np.full(len(points), -1)
    for k, (model_id, _, _, turns, pos, lo, hi) in enumerate(placed):
        sel = np.nonzero(_box_distance(points, lo[None], hi[None]) < np.minimum(dist, within))[0]
        if len(sel) == 0:
            continue
        _, d, _ = trimesh.proximity.closest_point(_local_obstacle(model_id, bool(pos[2] == 0.0)), _to_local(points[sel], turns, pos))
        better = d < np.minimum(dist[sel], within)
        dist[sel[better]] = d[better]
        piece[sel[better]] = k
    return dist, piece


def _segment_clear(p: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    n = max(2, int(np.ceil(np.linalg.norm(q - p) / 0.05)) + 1)
    pts = p[None] + np.linspace(0.0, 1.0, n)[:, None] * (q - p)[None]
    return bool(np.all(_box_distance(pts, lo, hi) >= _SEGMENT_CLEARANCE))


def _route(rng: np.random.Generator, layout: _Layout, placed: list):
    """Ten waypoints (10, 3) under the path rules of the module docstring, or None."""
    lo = np.array([w[0] for w in layout.walls] + [p[5] for p in placed])
    hi = np.array([w[1] for w in layout.walls] + [p[6] for p in placed])
    cand = []  # per room: (points (K, 3), lower bound (K,), near piece or -1 (K,))
    for room in layout.rooms:
        x0, y0, x1, y1 = room.interior
        gx = np.arange(np.ceil(x0 / _GRID), np.floor(x1 / _GRID) + 1) * _GRID
        gy = np.arange(np.ceil(y0 / _GRID), np.floor(y1 / _GRID) + 1) * _GRID
        pts = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
        pts = np.column_stack([pts, np.full(len(pts), ROBOT_HEIGHT)])
        lb = _box_distance(pts, lo, hi)
        keep = lb >= MIN_CLEARANCE + 0.01
        pts, lb = pts[keep], lb[keep]
        dist, piece = _furniture_distance(pts, placed, NEAR)
        near = np.where(dist < NEAR - 0.02, piece, -1)
        cand.append((pts, lb, near))
    adjacent = {}
    for d, door in enumerate(layout.doors):
        a, b = door.rooms
        adjacent.setdefault(a, []).append((b, d))
        adjacent.setdefault(b, []).append((a, d))
    n_rooms = len(layout.rooms)
    for _ in range(12):
        length = 3 if n_rooms >= 3 and rng.uniform() < 0.5 else 2
        chain, doors = [int(rng.integers(n_rooms))], []
        while len(chain) < length:
            options = [(r, d) for r, d in adjacent.get(chain[-1], []) if r not in chain]
            if not options:
                break
            r, d = options[int(rng.integers(len(options)))]
            chain.append(r)
            doors.append(d)
        if len(chain) < 2:
            continue
        quotas = [(5, 4), (4, 5)][int(rng.integers(2))] if len(chain) == 2 else tuple(int(q) for q in rng.permutation([3, 3, 2]))
        near_n = [2] * len(chain) if len(chain) == 2 else [int(v) for v in rng.permutation([2, 1, 1])]
        far_ok = [bool(np.any(cand[r][1] > FAR + 0.05)) for r in chain]
        far_n = [int(f) for f in far_ok]
        if sum(far_n) < 2:
            if not any(far_ok):
                continue
            far_n[far_ok.index(True)] = 2
        door_pts = [np.r_[layout.doors[d].center, ROBOT_HEIGHT] for d in doors]
        path = []
        for i, r in enumerate(chain):
            entry = door_pts[i - 1] if i > 0 else None
            exit_ = door_pts[i] if i < len(doors) else None
            seq = _room_route(rng, cand[r], entry, exit_, quotas[i], near_n[i], far_n[i], lo, hi)
            if seq is None:
                break
            path += seq
            if exit_ is not None:
                path.append(exit_)
        else:
            return np.array(path)
    return None


def _room_route(rng, cand, entry, exit_, quota: int, n_near: int, n_far: int, lo, hi):
    """``quota`` waypoints in one room (``n_near`` near distinct pieces, ``n_far`` far) joined by clear segments, or None."""
    pts, lb, near = cand
    n_open = quota - n_near - n_far
    near_idx = np.nonzero(near >= 0)[0]
    far_idx = np.nonzero(lb > FAR + 0.05)[0]
    open_idx = np.nonzero(lb >= 0.3)[0]
    if len(np.unique(near[near_idx])) < n_near or len(far_idx) < n_far or n_open < 0 or len(open_idx) < n_open:
        return None
    for _ in range(300):
        chosen, pieces = [], set()
        for i in rng.permutation(near_idx):
            if len(chosen) == n_near:
                break
            if int(near[i]) not in pieces:
                pieces.add(int(near[i]))
                chosen.append(int(i))
        chosen += [int(i) for i in rng.choice(far_idx, n_far, replace=False)] if n_far else []
        chosen += [int(i) for i in rng.choice(open_idx, n_open, replace=False)] if n_open else []
        seq = pts[chosen]
        if exit_ is not None:
            seq = seq[np.argsort(-np.linalg.norm(seq[:, :2] - exit_[:2], axis=1), kind="stable")]
        elif entry is not None:
            seq = seq[np.argsort(np.linalg.norm(seq[:, :2] - entry[:2], axis=1), kind="stable")]
        full = ([entry] if entry is not None else []) + list(seq) + ([exit_] if exit_ is not None else [])
        xy = np.array(full)[:, :2]
        apart = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy)) * 1e9
        if apart.min() < _SPREAD:
            continue
        if all(_segment_clear(full[k], full[k + 1], lo, hi) for k in range(len(full) - 1)):
            return list(seq)
    return None


# --------------------------------------------------------------------------- assembly
def _paint_piece(verts: np.ndarray, faces: np.ndarray, albedo: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """RGBA (F, 4): albedo x 8 % jitter x 4 % tint x the suite's baked shading of the placed faces."""
    tri = verts[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    n = len(faces)
    jitter = 1.0 + 0.08 * rng.uniform(-1.0, 1.0, n)
    tint = 1.0 + 0.04 * rng.uniform(-1.0, 1.0, (n, 3))
    rgb = albedo.astype(np.float64) * (jitter * baked_shading(normals))[:, None] * tint
    rgba = np.full((n, 4), 255, dtype=np.uint8)
    rgba[:, :3] = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
    return rgba


def _build(name: str, seed: int, n_rooms: int) -> Apartment:
    rng = np.random.default_rng(seed)
    for _ in range(_ATTEMPTS):
        layout = _layout(rng, n_rooms)
        f = _Furnisher(rng, layout)
        programs = {"living": f.living, "kitchen": f.kitchen, "office": f.office, "bedroom": f.bedroom}
        if not all(programs[room.kind](i) for i, room in enumerate(layout.rooms)):
            continue
        b = _Builder(name, cell=0.15, wall_height=WALL_HEIGHT)
        t = WALL_THICKNESS
        width, depth = max(c[2] for c in layout.cells), max(c[3] for c in layout.cells)
        for room, (x0, y0, x1, y1) in zip(layout.rooms, layout.cells):
            # each room's floor covers its center-line cell, reaching under the outer walls' far half too
            b.floor(x0 - t / 2 * (x0 == 0.0), y0 - t / 2 * (y0 == 0.0), x1 + t / 2 * (x1 == width), y1 + t / 2 * (y1 == depth),
                    color=_FLOOR_COLORS[room.kind], pattern="tiles")
        wall_color = rng.uniform(0.7, 0.9, 3)
        for wlo, whi in layout.walls:
            c = (np.asarray(wlo) + np.asarray(whi)) / 2
            e = np.asarray(whi) - np.asarray(wlo)
            b.box(c[0], c[1], e[0], e[1], e[2], z=wlo[2], color=wall_color, pattern="bricks")
        parts = [(v, fc, col) for v, fc, col in b.parts]
        n_faces = sum(len(fc) for _, fc, _ in parts)
        pieces = []
        for k, (model_id, role, room, turns, pos, lo, hi) in enumerate(f.placed):
            v, fc, albedo = load_model(model_id)
            placed = np.column_stack([_turn(v[:, :2], turns), v[:, 2]]) + pos
            parts.append((placed, fc, _paint_piece(placed, fc, albedo, rng)))
            pieces.append(Piece(model_id, role, room, turns, (tuple(lo.tolist()), tuple(hi.tolist())), (n_faces, n_faces + len(fc))))
            n_faces += len(fc)
        verts = np.concatenate([p[0] for p in parts])
        offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
        faces = np.concatenate([p[1] + o for p, o in zip(parts, offsets)])
        colors = np.concatenate([p[2] for p in parts])
        verts = verts + 0.0  # -0.0 -> +0.0
        mesh = trimesh.Trimesh(verts, faces, face_colors=colors, process=False)
        path = _route(rng, layout, f.placed)
        if path is None or not _contract_holds(path, layout, f.placed):
            continue
        scene = Scene(name, mesh, path, 0.0, floor_source="known", source="furnished")
        return Apartment(scene, tuple(layout.rooms), tuple(layout.doors), tuple(pieces), seed)
    raise RuntimeError(f"furnished scene {name!r}: no apartment met the rules in {_ATTEMPTS} attempts (seed {seed}, {n_rooms} rooms)")


def _contract_holds(path: np.ndarray, layout: _Layout, placed: list) -> bool:
    """The path contract with exact distances, surface by surface: walls are boxes, pieces their models, the floor z = 0.

    10 waypoints, each at least ``MIN_CLEARANCE`` from every surface and with nothing between it and
    the floor; at least 3 under ``NEAR`` from a piece; at least 2 over ``FAR`` from every obstacle.
    """
    if path.shape != (10, 3):
        return False
    walls = _box_distance(path, np.array([w[0] for w in layout.walls]), np.array([w[1] for w in layout.walls]))
    furniture, _ = _furniture_distance(path, placed)
    clearance = np.minimum(walls, furniture)
    free = np.minimum(clearance, path[:, 2]) >= MIN_CLEARANCE
    supported = np.ones(len(path), dtype=bool)
    down = np.array([[0.0, 0.0, -1.0]])
    for model_id, _, _, turns, pos, lo, hi in placed:
        over = np.nonzero((path[:, 0] >= lo[0]) & (path[:, 0] <= hi[0]) & (path[:, 1] >= lo[1]) & (path[:, 1] <= hi[1]) & (path[:, 2] > lo[2]))[0]
        for i in over:
            _, face = geometry.first_hits(_local_obstacle(model_id, bool(pos[2] == 0.0)), _to_local(path[i:i + 1], turns, pos), down)
            supported[i] &= face[0] < 0
    for wlo, whi in layout.walls:
        supported &= ~((path[:, 0] >= wlo[0]) & (path[:, 0] <= whi[0]) & (path[:, 1] >= wlo[1]) & (path[:, 1] <= whi[1]) & (path[:, 2] > wlo[2]))
    return bool(np.all(free) and np.all(supported) and np.sum(furniture < NEAR) >= 3 and np.sum(clearance > FAR) >= 2)


# --------------------------------------------------------------------------- public
def apartment(seed: int, *, rooms: int = 3, name: str | None = None) -> Apartment:
    """A furnished apartment drawn from ``seed`` under the module's rules.

    **Arguments:**

    - ``seed``: a non-negative integer: it draws the layout, the furniture and the path.
    - ``rooms``: the number of rooms, 2 to 4.
    - ``name``: the scene's name (default ``"apartment_seed<seed>_rooms<rooms>"``); it also seeds
      the jitter of the walls' and floors' colors, as in the procedural suite. The same seed, rooms
      and name give the same bits.

    **Returns:** an :class:`Apartment`: its :class:`Scene` (floor at z = 0, 10 waypoints) with the
    rooms, doors and pieces it was built from. Raises ``ValueError`` for bad arguments and
    :class:`raem_jax.scenes.FurnitureCatalogError` (one line) without the furniture catalog.
    """
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"apartment: seed must be a non-negative integer, got {seed!r}")
    if rooms not in (2, 3, 4):
        raise ValueError(f"apartment: rooms must be 2, 3 or 4, got {rooms!r}")
    return _build(name or f"apartment_seed{int(seed)}_rooms{rooms}", int(seed), int(rooms))


def furnished_suite() -> list[str]:
    """Names of the named furnished scenes: ``apartment_0`` .. ``apartment_5`` (2, 3, 4, 2, 3, 4 rooms)."""
    return list(APARTMENTS)


def furnished_layout(name: str) -> Apartment:
    """The named furnished apartment ``name`` (see :func:`furnished_suite`) with its rooms, doors and pieces."""
    try:
        seed, rooms = APARTMENTS[name]
    except KeyError:
        raise ValueError(f"furnished: unknown scene {name!r}; choose one of {furnished_suite()}") from None
    return apartment(seed, rooms=rooms, name=name)


def furnished(name: str) -> Scene:
    """The named furnished scene ``name`` (see :func:`furnished_suite`); the same name gives identical geometry."""
    return furnished_layout(name).scene
