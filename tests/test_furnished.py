"""Furnished scenes: the vendored furniture catalog, the apartment rules, the path contract, ground truth on them.

The default tests look at apartment_0 (2 rooms; apartment_2, 4 rooms, for the layout rules); the
same checks over all six named apartments are marked slow. Every rule is re-checked here from the mesh itself
(the faces of each piece, the rooms' interiors, the doors' openings), not from the generator's
own bookkeeping.
"""

import hashlib
import shutil
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from raem_jax import look_at, scenes
from raem_jax.groundtruth import RGBDRenderer, free_space, supported, surface_distance
from raem_jax.scenes import _furniture as furniture
from raem_jax.scenes import _geometry as geometry
from raem_jax.scenes._furnished import DOOR_HEIGHT, DOOR_KEEP, DOOR_WIDTH, FAR, GAP, MIN_CLEARANCE, NEAR, WALL_GAP, WALL_THICKNESS

FAST = ("apartment_0", "apartment_2")
ALL = tuple(scenes.furnished_suite())


@pytest.fixture(scope="module")
def apartments():
    return {}


def get(apartments, name):
    if name not in apartments:
        apartments[name] = scenes.furnished_layout(name)
    return apartments[name]


def scene_hash(scene) -> str:
    h = hashlib.sha256()
    for a in (scene.mesh.vertices, scene.mesh.faces, scene.mesh.visual.face_colors, scene.path):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def piece_vertices(scene, piece) -> np.ndarray:
    faces = np.asarray(scene.mesh.faces)[piece.faces[0]:piece.faces[1]]
    return np.asarray(scene.mesh.vertices)[np.unique(faces)]


def piece_obstacle(scene, pieces) -> trimesh.Trimesh:
    """The faces of the given pieces that are obstacles (not floor faces)."""
    idx = np.concatenate([np.arange(*p.faces) for p in pieces])
    idx = idx[~scene.floor_faces()[idx]]
    return trimesh.Trimesh(scene.mesh.vertices, np.asarray(scene.mesh.faces)[idx], process=False)


# --------------------------------------------------------------------------- the catalog
def test_catalog_models_load_through_the_mesh_loader():
    models = furniture.catalog()
    assert len(models) >= 10
    total = sum((furniture.CATALOG_DIR / m.file).stat().st_size for m in models)
    assert total < 4e6, total  # a few MB in the package
    roles = {m.role for m in models}
    assert {"sofa", "table", "chair", "shelf", "counter", "desk", "bed"} <= roles
    for m in models:
        assert m.license == "CC0-1.0" and "Blend Swap CC-0" in m.catalog and m.name and m.creator, m
        v, f, albedo = furniture.load_model(m)
        assert v.dtype == np.float64 and f.shape[1] == 3 and albedo.shape == (len(f), 3)
        np.testing.assert_allclose(v.max(0) - v.min(0), m.size, atol=2e-4, err_msg=m.id)
        assert v[:, 2].min() == 0.0 and abs(v[:, 0].min() + v[:, 0].max()) < 1e-9 and abs(v[:, 1].min() + v[:, 1].max()) < 1e-9, m.id
        assert 0.3 < m.size[2] < 2.5, m.id  # meters, upright (the file's y became z)
    # the texture survives as face colors: a textured model has many distinct albedos
    assert len(np.unique(furniture.load_model("oakTable")[2], axis=0)) > 100
    # the front is -y: a chair's backrest (the top 20 %) is on its +y side
    v = furniture.load_model("chair2")[0]
    top = v[v[:, 2] > 0.8 * v[:, 2].max()]
    assert top[:, 1].mean() > 0.1


def test_missing_catalog_is_one_clear_line(tmp_path, monkeypatch):
    with pytest.raises(furniture.FurnitureCatalogError) as e:
        furniture.catalog(tmp_path)
    msg = str(e.value)
    assert "\n" not in msg and "furniture catalog not found" in msg and "apt-get install sweethome3d-furniture" in msg
    assert isinstance(e.value, FileNotFoundError) and isinstance(e.value, ValueError)
    # a manifest without its model files, then an altered file
    shutil.copy(furniture.CATALOG_DIR / "manifest.json", tmp_path / "manifest.json")
    with pytest.raises(furniture.FurnitureCatalogError, match=r"furniture model file not found: .*sofa2\.ply") as e:
        furniture.load_model("sofa2", tmp_path)
    assert "\n" not in str(e.value)
    (tmp_path / "sofa2.ply").write_bytes((furniture.CATALOG_DIR / "sofa2.ply").read_bytes()[:-7] + b"\x00" * 7)
    with pytest.raises(furniture.FurnitureCatalogError, match="does not match its manifest"):
        furniture.load_model("sofa2", tmp_path)
    with pytest.raises(ValueError, match="unknown furniture model 'throne'"):
        furniture.load_model("throne")
    # a furnished scene without the catalog says the same one line
    monkeypatch.setattr(furniture, "CATALOG_DIR", tmp_path / "nowhere")
    with pytest.raises(furniture.FurnitureCatalogError, match="furniture catalog not found") as e:
        scenes.by_name("apartment_0")
    assert "\n" not in str(e.value)


# --------------------------------------------------------------------------- names and determinism
def test_names_and_lookup(apartments):
    names = scenes.furnished_suite()
    assert names == [f"apartment_{k}" for k in range(6)]
    assert scenes.scene_names() == scenes.suite() + names
    assert scenes.by_name("apartment_0").name == "apartment_0" and scenes.by_name("default").source == "procedural"
    with pytest.raises(ValueError, match="unknown scene 'attic'; choose one of default, .*apartment_5"):
        scenes.by_name("attic")
    with pytest.raises(ValueError, match="seed must be"):
        scenes.apartment(-1)
    with pytest.raises(ValueError, match="rooms must be"):
        scenes.apartment(0, rooms=5)
    assert [len(get(apartments, n).rooms) for n in FAST] == [2, 4]


def test_same_name_same_bits_in_two_processes(apartments):
    a = get(apartments, "apartment_0").scene
    b = scenes.furnished("apartment_0")
    for x, y in ((a.mesh.vertices, b.mesh.vertices), (a.mesh.faces, b.mesh.faces),
                 (a.mesh.visual.face_colors, b.mesh.visual.face_colors), (a.path, b.path)):
        assert x.dtype == y.dtype and np.array_equal(x, y)
    code = (
        "import hashlib, numpy as np\nfrom raem_jax.scenes import furnished\ns = furnished('apartment_0')\nh = hashlib.sha256()\n"
        "for a in (s.mesh.vertices, s.mesh.faces, s.mesh.visual.face_colors, s.path):\n    h.update(np.ascontiguousarray(a).tobytes())\n"
        "print(h.hexdigest())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()[-1]
    assert out == scene_hash(a)
    assert scene_hash(get(apartments, "apartment_2").scene) != scene_hash(a)
    assert not np.array_equal(scenes.apartment(7, rooms=2).scene.path, a.path)  # another seed, another apartment


# --------------------------------------------------------------------------- the rules
def check_layout(apt):
    s = apt.scene
    assert 2 <= len(apt.rooms) <= 4 and len(apt.doors) == len(apt.rooms) - 1
    for room in apt.rooms:
        x0, y0, x1, y1 = room.interior
        assert 3.0 <= x1 - x0 <= 4.8 and 2.5 <= y1 - y0 <= 7.5 and (x1 - x0) * (y1 - y0) <= 36.0, room  # plausible room sizes
    # every door is an opening: nothing of the mesh inside it below the lintel, wall material just outside it
    for door in apt.doors:
        lo, hi = np.asarray(door.opening[0]), np.asarray(door.opening[1])
        assert hi[2] == DOOR_HEIGHT and sorted(hi[:2] - lo[:2]) == pytest.approx([WALL_THICKNESS, DOOR_WIDTH])
        c = np.r_[door.center, 1.0]
        assert surface_distance(s, c[None])[0] >= DOOR_WIDTH / 2 - 1e-6
    boxes = []
    for piece in apt.pieces:
        v = piece_vertices(s, piece)
        lo, hi = v.min(0), v.max(0)
        np.testing.assert_array_equal(np.array(piece.box), np.stack([lo, hi]))  # the recorded box is the mesh's
        x0, y0, x1, y1 = apt.rooms[piece.room].interior
        assert lo[0] >= x0 + WALL_GAP - 1e-9 and lo[1] >= y0 + WALL_GAP - 1e-9, piece
        assert hi[0] <= x1 - WALL_GAP + 1e-9 and hi[1] <= y1 - WALL_GAP + 1e-9, piece
        if {m.id: m for m in furniture.catalog()}[piece.model].against_wall:  # its back at WALL_GAP from a wall
            gaps = np.array([lo[0] - x0, lo[1] - y0, x1 - hi[0], y1 - hi[1]])
            assert np.min(np.abs(gaps - WALL_GAP)) < 1e-9, piece
        for door in apt.doors:  # out of the door's keep-out
            dlo, dhi = np.asarray(door.opening[0]), np.asarray(door.opening[1])
            across = int(np.argmin(dhi[:2] - dlo[:2]))
            klo, khi = dlo[:2] - 0.1, dhi[:2] + 0.1
            klo[across], khi[across] = dlo[across] - DOOR_KEEP, dhi[across] + DOOR_KEEP
            assert np.any(lo[:2] >= khi) or np.any(hi[:2] <= klo), (piece, door)
        boxes.append((v, lo, hi))
    # no interpenetration, on the documented proxy: the pieces' boxes (from their mesh vertices) are
    # GAP apart along some axis; and directly, no vertex of one piece lies within GAP / 2 of another's box
    for i, (vi, lo_i, hi_i) in enumerate(boxes):
        for j, (_, lo, hi) in enumerate(boxes):
            if i != j:
                assert np.any((lo >= hi_i + GAP - 1e-9) | (lo_i >= hi + GAP - 1e-9)), (apt.pieces[i], apt.pieces[j])
                assert not np.any(np.all((vi >= lo - GAP / 2) & (vi <= hi + GAP / 2), axis=1)), (apt.pieces[i], apt.pieces[j])
    # room programs
    for r, room in enumerate(apt.rooms):
        roles = [p.role for p in apt.pieces if p.room == r]
        need = {"living": {"sofa", "table", "chair", "shelf"}, "kitchen": {"counter", "fridge", "table"},
                "office": {"desk", "chair"}, "bedroom": {"bed", "nightstand", "wardrobe"}}[room.kind]
        assert need <= set(roles), (room, roles)
        if room.kind == "kitchen":
            assert roles.count("counter") >= 2 and "upper_cabinet" in roles
    assert {room.kind for room in apt.rooms} >= {"living"}
    # photometric detail: many distinct colors on the furniture
    furn = np.concatenate([np.arange(*p.faces) for p in apt.pieces])
    assert len(np.unique(np.asarray(s.mesh.visual.face_colors)[furn, :3], axis=0)) > 2000


def room_of(apt, xy) -> int:
    """The room whose interior holds ``xy``, -1 for a door opening, else an error."""
    for r, room in enumerate(apt.rooms):
        if room.contains(xy):
            return r
    for door in apt.doors:
        lo, hi = door.opening
        if lo[0] <= xy[0] <= hi[0] and lo[1] <= xy[1] <= hi[1]:
            return -1
    raise AssertionError(f"{xy} is neither in a room nor in a door")


def check_path(apt):
    s = apt.scene
    p = s.path
    assert p.shape == (10, 3)
    np.testing.assert_array_equal(p[:, 2], s.floor_height + scenes.ROBOT_HEIGHT)
    assert free_space(s, p, clearance=MIN_CLEARANCE).all()
    assert supported(s, p).all()
    assert not geometry.inside_mask(s.mesh, p).any()
    clearance = surface_distance(s, p)
    to_furniture = geometry.closest_distance(piece_obstacle(s, apt.pieces), p)
    assert np.sum(to_furniture < NEAR) >= 3, np.round(to_furniture, 3)
    assert np.sum(clearance > FAR) >= 2, np.round(clearance, 3)
    # through >= 2 rooms and a door; straight segments stay in rooms and doors, clear of every surface
    rooms = [room_of(apt, w[:2]) for w in p]
    assert len({r for r in rooms if r >= 0}) >= 2 and -1 in rooms, rooms
    t = np.linspace(0.0, 1.0, 41)[:, None]
    seg = np.concatenate([p[k] + t * (p[k + 1] - p[k]) for k in range(9)])
    for q in seg:
        room_of(apt, q[:2])
    assert surface_distance(s, seg).min() >= 0.05 - 1e-9
    assert supported(s, seg).all()


@pytest.mark.parametrize("name", FAST)
def test_layout_rules(apartments, name):
    check_layout(get(apartments, name))


def test_path_contract(apartments):
    check_path(get(apartments, "apartment_0"))  # the others: test_all_furnished_scenes (slow)


@pytest.mark.slow
@pytest.mark.parametrize("name", ALL)
def test_all_furnished_scenes(apartments, name):
    apt = get(apartments, name)
    check_layout(apt)
    check_path(apt)
    assert apt.scene.floor_source == "known" and apt.scene.bounds[0, 2] == pytest.approx(0.0)


def test_experiment_and_sweep_take_furnished_names(tmp_path):
    from raem_jax.experiment import load_experiment_config
    from raem_jax.experiment.protocol import build_scene
    from raem_jax.sweep import SweepError, load_sweep

    config = load_experiment_config("experiments/configs/quick.toml", ["scene.name=apartment_3"])
    scene = build_scene(config)
    assert scene.name == "apartment_3" and scene.source == "furnished" and scene.path.shape == (10, 3)
    (tmp_path / "base.toml").write_text('[scene]\nname = "default"\n')
    (tmp_path / "s.toml").write_text('base = "base.toml"\n[grid]\n"scene.name" = ["apartment_0", "office"]\n')
    assert [r.config.scene.name for r in load_sweep(tmp_path / "s.toml").runs] == ["apartment_0", "office"]
    (tmp_path / "t.toml").write_text('base = "base.toml"\n[grid]\n"scene.name" = ["apartment_9"]\n')
    with pytest.raises(SweepError, match="apartment_9.*choose one of .*apartment_5"):
        load_sweep(tmp_path / "t.toml")


# --------------------------------------------------------------------------- ground truth on a furnished scene
def raycast_depth(mesh: trimesh.Trimesh, cam, block: int = 4096) -> np.ndarray:
    """z-depth (H, W) of the nearest hit along Camera.pixel_rays (0 = miss), every ray against every face.

    Moller-Trumbore with the camera center as the common origin, so that each term is one matrix
    product of the rays (R, 3) with a per-face vector (3, K): ``det = d . (e2 x e1)``,
    ``u = d . (e2 x s) / det``, ``v = d . (s x e1) / det``, ``t = e2 . (s x e1) / det`` with
    ``s = o - v0``; faces are taken in blocks of ``block``.
    """
    o, d = cam.pixel_rays(normalize=False)  # unit camera-z directions: the ray parameter is the z-depth
    origin, d = np.asarray(o)[0, 0].astype(np.float64), np.asarray(d).reshape(-1, 3).astype(np.float64)
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    # keep the faces that can meet the image: a vertex behind the camera, or their projection's box meets it
    pc = tri @ np.asarray(cam.rotation, dtype=np.float64).T + np.asarray(cam.translation, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        pu, pv = float(cam.fx) * pc[..., 0] / pc[..., 2] + float(cam.cx), float(cam.fy) * pc[..., 1] / pc[..., 2] + float(cam.cy)
    behind = np.any(pc[..., 2] <= 1e-9, axis=1)
    seen = (pu.max(1) >= 0) & (pu.min(1) <= cam.width) & (pv.max(1) >= 0) & (pv.min(1) <= cam.height)
    tri = tri[(behind & np.any(pc[..., 2] > 0, axis=1)) | (~behind & seen)]
    best = np.full(len(d), np.inf)
    for k in range(0, len(tri), block):
        v0, e1, e2 = tri[k:k + block, 0], tri[k:k + block, 1] - tri[k:k + block, 0], tri[k:k + block, 2] - tri[k:k + block, 0]
        s = origin - v0
        q = np.cross(s, e1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / (d @ np.cross(e2, e1).T)
            u = (d @ np.cross(e2, s).T) * inv
            v = (d @ q.T) * inv
            t = np.einsum("ij,ij->i", e2, q)[None] * inv
        ok = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & np.isfinite(t)
        best = np.minimum(best, np.where(ok, t, np.inf).min(1))
    best = np.where((best >= cam.near) & (best <= cam.far), best, 0.0)
    return best.reshape(cam.height, cam.width)


def test_depth_matches_raycasting(apartments):
    apt = get(apartments, "apartment_0")
    s = apt.scene
    p = s.path
    cams = [look_at(p[4] + [0, 0, 0.2], p[7], width=32, height=32, fov_deg=80.0),  # low, across the door
            look_at(p[9] + [0, 0, 1.6], p[6] - [0, 0, 0.3], width=32, height=32, fov_deg=80.0)]
    with RGBDRenderer(s) as r:
        for i, cam in enumerate(cams):
            rgb, depth = r.render(cam)
            ref = raycast_depth(s.mesh, cam)
            hit, ref_hit = depth > 0, ref > 0
            assert np.mean(hit == ref_hit) > 0.99, i
            both = hit & ref_hit
            assert both.mean() > 0.5, i
            rel = np.abs(depth[both].astype(np.float64) - ref[both]) / ref[both]
            assert np.median(rel) < 1e-4, (i, np.median(rel))
            assert len(np.unique(rgb[hit].reshape(-1, 3), axis=0)) > 200, i  # textured, not flat
