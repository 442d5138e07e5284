"""Scenes: the procedural suite (reproducible, sized, textured, path clearance profile) and user meshes."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from raem_jax import scenes
from raem_jax.groundtruth import RGBDRenderer, supported, surface_distance
from raem_jax.scenes import MissingFileError, SceneFileError
from raem_jax.scenes import _geometry as geometry

#: Three small real meshes vendored from pybullet_data (zlib license: tests/data/meshes/LICENSE).
MESHES = Path(__file__).resolve().parent / "data" / "meshes"


@pytest.fixture(scope="module")
def suite_scenes():
    return {name: scenes.procedural(name) for name in scenes.suite()}


def test_suite_names():
    names = scenes.suite()
    assert names[0] == "default" and len(set(names)) == len(names)
    assert len([n for n in names if n != "default"]) >= 10
    with pytest.raises(ValueError, match="unknown scene"):
        scenes.procedural("moon_base")


def test_reproducible_geometry():
    for name in ("default", "storage", "library"):  # storage and library draw sizes from the seed
        a, b = scenes.procedural(name), scenes.procedural(name)
        np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
        np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
        np.testing.assert_array_equal(a.mesh.visual.face_colors, b.mesh.visual.face_colors)
        np.testing.assert_array_equal(a.path, b.path)
    assert not np.array_equal(scenes.procedural("office").mesh.vertices[:100], scenes.procedural("lab").mesh.vertices[:100])


def test_sizes_span_4_to_20_m(suite_scenes):
    ext = {n: s.extent for n, s in suite_scenes.items()}
    assert all(3.9 <= e <= 20.5 for e in ext.values()), ext
    assert min(ext.values()) <= 4.5 and max(ext.values()) >= 19.5


def test_path_clearance_profile(suite_scenes):
    for name, s in suite_scenes.items():
        assert s.path.shape == (10, 3), name
        np.testing.assert_allclose(s.path[:, 2], s.floor_height + scenes.ROBOT_HEIGHT)
        d = surface_distance(s, s.path)
        assert d.min() < 0.15 and d.max() > 1.5, (name, np.round(d, 3))
        assert d.min() > 0.02, (name, np.round(d, 3))
        assert not geometry.inside_mask(s.mesh, s.path).any(), name
        assert supported(s, s.path).all(), name  # above the floor, inside the scene


def test_known_floor_height(suite_scenes):
    for name, s in suite_scenes.items():
        assert s.floor_source == "known"
        assert s.bounds[0, 2] == pytest.approx(s.floor_height), name
        floor = s.floor_faces()
        # the floor is the largest horizontal surface and there are obstacles left without it
        assert s.mesh.area_faces[floor].sum() >= 0.9 * (s.extent**2) * 0.3, name
        assert len(s.obstacle_mesh().faces) > 1000, name
    assert suite_scenes["two_rooms"].floor_height == 0.5


def test_photometric_texture(suite_scenes):
    for name, s in suite_scenes.items():
        rgb = np.asarray(s.mesh.visual.face_colors)[:, :3].astype(float)
        assert len(np.unique(rgb, axis=0)) > 2000, name
        floor = s.floor_faces()
        assert rgb[floor].mean(-1).std() > 10.0, name  # the floor has texture too


def test_scene_rejects_bad_input():
    mesh = scenes.procedural().mesh
    with pytest.raises(ValueError, match="NaN"):
        scenes.Scene("x", mesh, [[0.0, np.nan, 0.3]], 0.0)
    with pytest.raises(ValueError, match="shape"):
        scenes.Scene("x", mesh, [[0.0, 0.3]], 0.0)
    with pytest.raises(ValueError, match="floor_height"):
        scenes.Scene("x", mesh, [[1.0, 1.0, 0.3]], np.nan)


# --------------------------------------------------------------------------- user meshes
def _export(tmp_path, fmt, scale=100.0):
    """The default scene in a y-up frame, in centimeters, as a file of format ``fmt`` plus its path CSV."""
    s = scenes.procedural("default")
    to_file = np.eye(4)
    to_file[:3, :3] = scale * scenes.up_rotation("y").T  # world z-up -> file y-up
    mesh = s.mesh.copy()
    mesh.apply_transform(to_file)
    f = tmp_path / f"room.{fmt}"
    mesh.export(f)
    path_file = tmp_path / "path.csv"
    rows = (s.path @ to_file[:3, :3].T).tolist()
    path_file.write_text("# x,y,z in file units\n" + "\n".join(",".join(f"{v:.9f}" for v in r) for r in rows) + "\n")
    return s, f, path_file


@pytest.mark.parametrize("fmt", ["ply", "stl", "glb", "obj"])
def test_load_scene_formats_scale_and_y_up(tmp_path, fmt):
    s, f, path_file = _export(tmp_path, fmt)
    loaded = scenes.load_scene(f, scale=0.01, up="y", path_file=path_file)
    np.testing.assert_allclose(loaded.bounds, s.bounds, atol=1e-4)
    np.testing.assert_allclose(loaded.path, s.path, atol=1e-6)
    assert loaded.floor_source == "estimated"
    assert loaded.floor_height == pytest.approx(0.0, abs=1e-4)
    d = surface_distance(loaded, loaded.path)
    np.testing.assert_allclose(d, surface_distance(s, s.path), atol=1e-4)


def test_load_scene_path_json_and_given_floor(tmp_path):
    s, f, _ = _export(tmp_path, "ply", scale=1.0)
    pj = tmp_path / "path.json"
    pj.write_text(json.dumps((s.path @ scenes.up_rotation("y")).tolist()))
    loaded = scenes.load_scene(f, up="y", path_file=pj, floor_height=0.0, name="room")
    assert loaded.name == "room" and loaded.floor_source == "given"
    np.testing.assert_allclose(loaded.path, s.path, atol=1e-6)


def test_y_up_keeps_mesh_upright(tmp_path):
    # an L-shaped "chair": seat low, back tall on one side; in a y-up file the back rises along +y
    seat = trimesh.creation.box((1.0, 0.2, 1.0), transform=trimesh.transformations.translation_matrix((0, 0.5, 0)))
    back = trimesh.creation.box((1.0, 1.5, 0.2), transform=trimesh.transformations.translation_matrix((0, 1.35, -0.4)))
    f = tmp_path / "chair.stl"
    trimesh.util.concatenate([seat, back]).export(f)
    s = scenes.load_scene(f, up="y")
    assert s.bounds[0, 2] == pytest.approx(0.4) and s.bounds[1, 2] == pytest.approx(2.1)  # height from file y
    top = s.mesh.vertices[s.mesh.vertices[:, 2] > 1.5]
    assert np.all(top[:, 1] > 0.25)  # file -z (the back) is world +y: x, -z, y
    assert np.linalg.det(scenes.up_rotation("y")) == pytest.approx(1.0)


def test_real_meshes_load_upright():
    pod = scenes.load_scene(MESHES / "kiva_shelf" / "pod_lowres.stl", up="y")
    ext = pod.bounds[1] - pod.bounds[0]
    assert ext[2] == pytest.approx(2.367, abs=0.01) and ext[0] < 1.0 and ext[1] < 1.0
    assert pod.bounds[0, 2] == pytest.approx(0.0, abs=1e-3)  # it stands on its base, not on its top
    duck = scenes.load_scene(MESHES / "duck" / "duck.obj", up="y")
    assert duck.bounds[0, 2] == pytest.approx(0.0991, abs=0.01) and duck.bounds[1, 2] == pytest.approx(1.64, abs=0.01)
    table = scenes.load_scene(MESHES / "table" / "table.obj")
    assert table.mesh.visual.kind == "texture"


def test_load_scene_errors(tmp_path):
    with pytest.raises(MissingFileError, match="not found"):
        scenes.load_scene(tmp_path / "nope.obj")
    with pytest.raises(ValueError, match="not found"):  # MissingFileError is also a ValueError
        scenes.load_scene(tmp_path / "nope.obj")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\nproperty float x\nend_header\n\x00")
    with pytest.raises(SceneFileError, match="bad.ply"):
        scenes.load_scene(bad)
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing here\n")
    with pytest.raises(SceneFileError, match="empty.obj"):
        scenes.load_scene(empty)
    odd = tmp_path / "mesh.xyz"
    odd.write_text("1 2 3\n")
    with pytest.raises(SceneFileError, match="unsupported"):
        scenes.load_scene(odd)
    s, f, _ = _export(tmp_path, "ply", scale=1.0)
    with pytest.raises(ValueError, match="up must be"):
        scenes.load_scene(f, up="w")
    with pytest.raises(ValueError, match="scale"):
        scenes.load_scene(f, scale=-1.0)


def test_bad_path_points(tmp_path):
    s, f, _ = _export(tmp_path, "ply", scale=1.0)
    to_file = scenes.up_rotation("y").T
    cases = {
        "under the floor": [2.0, 2.0, -0.2],
        "inside the geometry": [3.5, 0.5, 0.4],  # inside the box at (3.5, 0.5)
    }
    for msg, p in cases.items():
        pf = tmp_path / "p.csv"
        rows = [to_file @ np.array([2.0, 2.0, 0.3]), to_file @ np.array(p)]  # a good waypoint, then the bad one
        pf.write_text("".join(",".join(str(v) for v in r) + "\n" for r in rows))
        with pytest.raises(SceneFileError, match=f"waypoint 1 .* {msg}"):
            scenes.load_scene(f, up="y", path_file=pf, floor_height=0.0)
    for text, msg in (("1,2\n", "line 1"), ("a,b,c\n", "not a readable"), ("1,nan,2\n", "NaN"), ("# only\n", "non-empty")):
        pf = tmp_path / "q.csv"
        pf.write_text(text)
        with pytest.raises(SceneFileError, match=msg):
            scenes.load_path(pf)
    with pytest.raises(MissingFileError):
        scenes.load_path(tmp_path / "missing.csv")


def test_untextured_mesh_gets_shaded_grey(tmp_path):
    f = tmp_path / "box.stl"
    trimesh.creation.box((1, 1, 1)).export(f)
    s = scenes.load_scene(f)
    with RGBDRenderer(s) as r:
        from raem_jax import look_at

        rgb, depth = r.render(look_at([2.0, 1.5, 1.8], [0.0, 0.0, 0.0], width=48, height=48))
    vals = np.unique(rgb[depth > 0].reshape(-1, 3), axis=0)
    assert len(vals) >= 3  # three visible sides, three shades


@pytest.mark.parametrize("kind", ["material", "face_colors"])
def test_single_color_mesh_is_shaded_in_its_color(tmp_path, kind):
    """A mesh of one flat color (an OBJ material without texture, or equal face colors) keeps its color, shaded by face normal."""
    box = trimesh.creation.box((1, 1, 1))
    color = np.array([200, 100, 50])
    if kind == "material":
        f = tmp_path / "box.obj"
        (tmp_path / "box.mtl").write_text("newmtl red\nKd %.6f %.6f %.6f\n" % tuple(color / 255.0))
        lines = ["mtllib box.mtl", "usemtl red"] + ["v %.6f %.6f %.6f" % tuple(v) for v in box.vertices]
        lines += ["f %d %d %d" % tuple(t + 1) for t in box.faces]
        f.write_text("\n".join(lines) + "\n")
    else:
        f = tmp_path / "box.ply"
        box.visual = trimesh.visual.ColorVisuals(box, face_colors=np.tile(np.append(color, 255), (len(box.faces), 1)))
        box.export(f)
    s = scenes.load_scene(f)
    rgb = np.asarray(s.mesh.visual.face_colors)[:, :3].astype(float)
    normals = np.asarray(s.mesh.face_normals)
    shade = scenes.baked_shading(normals)  # the procedural scenes' factor, from the loaded face normals
    np.testing.assert_allclose(rgb, np.round(color[None] * shade[:, None]), atol=1.0)
    assert len(np.unique(rgb, axis=0)) >= 3  # the sides differ
    with RGBDRenderer(s) as r:
        from raem_jax import look_at

        img, depth = r.render(look_at([2.0, 1.5, 1.8], [0.0, 0.0, 0.0], width=48, height=48))
    assert len(np.unique(img[depth > 0].reshape(-1, 3), axis=0)) >= 3


def test_textured_mesh_keeps_its_texture():
    """The shading applies to single-color meshes only: a textured OBJ keeps its texture."""
    s = scenes.load_scene(MESHES / "table" / "table.obj", floor_height=0.0)
    assert s.mesh.visual.kind == "texture"
