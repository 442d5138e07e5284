"""3DGS PLY interchange: round trips, the reference layout (via plyfile), other trainers' files, errors."""

import os

import jax.numpy as jnp
import numpy as np
import numpy.lib.recfunctions as rfn
import pytest
from plyfile import PlyData, PlyElement

from raem_jax.gaussians import Gaussians
from raem_jax.ply import FLOOR_PROPERTY, PLY_PROPERTIES, SH_C0, load_ply, save_ply

F32 = lambda x: np.asarray(x, np.float64).astype(np.float32).astype(np.float64)  # noqa: E731


def _random_scene(rng, n, *, anisotropic=False, capacity=None):
    means = rng.normal(size=(n, 3))
    log_scales_xyz = rng.uniform(-5, -1, size=(n, 3))
    quats = rng.normal(size=(n, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    g = Gaussians(
        jnp.asarray(means),
        jnp.asarray(log_scales_xyz.mean(1) if anisotropic else log_scales_xyz[:, 0]),
        jnp.asarray(rng.normal(0, 2, size=n)),
        jnp.asarray(rng.uniform(-0.1, 1.1, size=(n, 3))),
        None,
        jnp.asarray(log_scales_xyz) if anisotropic else None,
        jnp.asarray(quats) if anisotropic else None,
    )
    return g if capacity is None else g.with_capacity(capacity)


def _reference_vertices(rng, n, *, sh_degree=3, iso=False, order=None, normals=True):
    """A vertex table as the reference INRIA trainer writes it (f_rest channel-major)."""
    n_rest = 3 * ((sh_degree + 1) ** 2 - 1)
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals else [])
    names += ["f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(n_rest)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    if order is not None:
        names = [names[i] for i in order(len(names))]
    table = np.zeros(n, dtype=[(k, "f4") for k in names])
    for k in names:
        table[k] = rng.normal(size=n)
    if iso:
        table["scale_1"] = table["scale_0"]
        table["scale_2"] = table["scale_0"]
        table["rot_0"] = rng.uniform(0.5, 3, size=n) * rng.choice([-1, 1], size=n)
        for k in ("rot_1", "rot_2", "rot_3"):
            table[k] = 0.0
    # channel-major f_rest: coefficient j of channel c at f_rest_{c * n_rest/3 + j}; distinct values
    # per channel make a wrongly used f_rest visible in the colour.
    for c in range(3):
        for j in range(n_rest // 3):
            table[f"f_rest_{c * (n_rest // 3) + j}"] = 10.0 * (c + 1) + j
    return table


def _expect_from_table(g, table, *, anisotropic):
    col = lambda *ks: np.stack([table[k].astype(np.float64) for k in ks], 1)  # noqa: E731
    np.testing.assert_array_equal(np.asarray(g.means), col("x", "y", "z"))
    np.testing.assert_array_equal(np.asarray(g.logit_opacities), table["opacity"].astype(np.float64))
    rgb = 0.5 + SH_C0 * col("f_dc_0", "f_dc_1", "f_dc_2")  # DC only, unclipped
    np.testing.assert_allclose(np.asarray(g.rgb), rgb, rtol=0, atol=1e-15)
    scales = col("scale_0", "scale_1", "scale_2")
    np.testing.assert_allclose(np.asarray(g.log_scales), scales.mean(1), rtol=0, atol=1e-15)
    q = col("rot_0", "rot_1", "rot_2", "rot_3")
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    assert g.is_anisotropic == anisotropic
    if anisotropic:
        np.testing.assert_array_equal(np.asarray(g.log_scales_xyz), scales)
        np.testing.assert_allclose(np.asarray(g.quats), q, rtol=0, atol=1e-7)
        np.testing.assert_allclose(np.linalg.norm(np.asarray(g.quats), axis=1), 1.0, atol=1e-7)


# ------------------------------------------------------------------------------ round trips
def test_round_trip_isotropic_drops_inactive(tmp_path):
    rng = np.random.default_rng(0)
    g = _random_scene(rng, 40, capacity=64)
    keep = np.ones(64, bool)
    keep[[3, 17, 22]] = False
    g = g.prune(jnp.asarray(keep))
    path = tmp_path / "scene.ply"
    save_ply(path, g)
    back = load_ply(path)
    act = np.asarray(g.active_bool)
    assert back.capacity == 37 and back.active is None and not back.is_anisotropic
    assert back.dtype == jnp.float64
    np.testing.assert_array_equal(np.asarray(back.means), F32(np.asarray(g.means)[act]))
    np.testing.assert_array_equal(np.asarray(back.log_scales), F32(np.asarray(g.log_scales)[act]))
    np.testing.assert_array_equal(np.asarray(back.logit_opacities), F32(np.asarray(g.logit_opacities)[act]))
    np.testing.assert_allclose(np.asarray(back.rgb), np.asarray(g.rgb)[act], rtol=0, atol=1e-7)
    # the stored float32 values survive import and export exactly
    again = tmp_path / "again.ply"
    save_ply(again, back)
    assert again.read_bytes() == path.read_bytes()
    assert sorted(os.listdir(tmp_path)) == ["again.ply", "scene.ply"]  # no temporary files left


def test_round_trip_anisotropic(tmp_path):
    rng = np.random.default_rng(1)
    g = _random_scene(rng, 30, anisotropic=True, capacity=32)
    path = tmp_path / "aniso.ply"
    save_ply(path, g)
    back = load_ply(path)
    assert back.is_anisotropic and back.capacity == 30
    act = np.asarray(g.active_bool)
    np.testing.assert_array_equal(np.asarray(back.log_scales_xyz), F32(np.asarray(g.log_scales_xyz)[act]))
    np.testing.assert_array_equal(np.asarray(back.quats), F32(np.asarray(g.quats)[act]))
    np.testing.assert_allclose(np.asarray(back.log_scales), np.asarray(g.log_scales)[act], atol=1e-6)
    cov = np.asarray(g.covariances())[act]
    np.testing.assert_allclose(np.asarray(back.covariances()), cov, rtol=1e-5, atol=1e-9)
    again = tmp_path / "again.ply"
    save_ply(again, back)
    assert again.read_bytes() == path.read_bytes()


def test_anisotropic_option_and_dtype(tmp_path):
    rng = np.random.default_rng(2)
    iso, aniso = tmp_path / "iso.ply", tmp_path / "aniso.ply"
    save_ply(iso, _random_scene(rng, 8))
    save_ply(aniso, _random_scene(rng, 8, anisotropic=True))
    forced = load_ply(iso, anisotropic=True)
    assert forced.is_anisotropic
    np.testing.assert_array_equal(np.asarray(forced.quats), np.tile([1.0, 0, 0, 0], (8, 1)))
    iso_scales = np.repeat(np.asarray(forced.log_scales)[:, None], 3, 1)
    np.testing.assert_array_equal(np.asarray(forced.log_scales_xyz), iso_scales)
    dropped = load_ply(aniso, anisotropic=False, dtype=jnp.float32)
    assert not dropped.is_anisotropic and dropped.dtype == jnp.float32 and dropped.rgb.dtype == jnp.float32
    mean_scales = np.asarray(load_ply(aniso).log_scales)
    np.testing.assert_allclose(np.asarray(dropped.log_scales), mean_scales, atol=1e-6)


@pytest.mark.own_checks  # a str where the annotation says bool | "auto": load_ply's own error, not beartype's
def test_anisotropic_option_bad_value(tmp_path):
    iso = tmp_path / "iso.ply"
    save_ply(iso, _random_scene(np.random.default_rng(2), 8))
    with pytest.raises(ValueError, match="anisotropic"):
        load_ply(iso, anisotropic="yes")


def test_empty_scene(tmp_path):
    path = tmp_path / "empty.ply"
    save_ply(path, Gaussians.empty(16))
    assert PlyData.read(str(path))["vertex"].count == 0
    assert load_ply(path).capacity == 0


def test_failed_write_keeps_old_file(tmp_path, monkeypatch):
    rng = np.random.default_rng(3)
    path = tmp_path / "scene.ply"
    save_ply(path, _random_scene(rng, 5))
    before = path.read_bytes()

    def boom(fd):
        raise OSError("disk full")

    monkeypatch.setattr("raem_jax.ply.os.fsync", boom)
    with pytest.raises(OSError, match="disk full"):
        save_ply(path, _random_scene(rng, 9))
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["scene.ply"]


def test_export_overflow_is_reported(tmp_path):
    g = Gaussians.create(np.array([[1e300, 0.0, 0.0]]), 0.1)
    with pytest.raises(ValueError, match="x overflows float32"):
        save_ply(tmp_path / "big.ply", g)
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------------------------ reference layout
def test_written_file_is_reference_layout(tmp_path):
    rng = np.random.default_rng(4)
    g = _random_scene(rng, 12)
    path = tmp_path / "scene.ply"
    save_ply(path, g)
    ply = PlyData.read(str(path))
    assert [e.name for e in ply.elements] == ["vertex"]
    assert ply.text is False and ply.byte_order == "<"
    v = ply["vertex"]
    assert tuple(p.name for p in v.properties) == PLY_PROPERTIES
    assert all(v.data.dtype[k] == np.dtype("<f4") for k in PLY_PROPERTIES)
    for k in ("nx", "ny", "nz", "rot_1", "rot_2", "rot_3"):
        np.testing.assert_array_equal(v[k], 0.0)
    np.testing.assert_array_equal(v["rot_0"], 1.0)
    for k in ("scale_1", "scale_2"):
        np.testing.assert_array_equal(v[k], v["scale_0"])
    np.testing.assert_array_equal(v["f_dc_1"], np.float32((np.asarray(g.rgb)[:, 1] - 0.5) / SH_C0))
    # byte for byte what plyfile (as the reference trainer uses it) writes for the same table
    ref = tmp_path / "ref.ply"
    PlyData([PlyElement.describe(np.asarray(v.data), "vertex")]).write(str(ref))
    assert ref.read_bytes() == path.read_bytes()


def test_floor_labels_round_trip_as_an_extra_property(tmp_path):
    """A labelled map writes ``floor`` after the reference layout (plyfile reads it); import returns
    the active Gaussians' labels, and an unlabelled file gives an unlabelled map."""
    rng = np.random.default_rng(5)
    labels = rng.random(48) < 0.5
    g = Gaussians.create(rng.normal(size=(48, 3)), 0.02, rng.uniform(0.1, 0.9, 48), floor=labels, capacity=64)
    keep = np.arange(64) % 5 > 0
    g = g.prune(jnp.asarray(keep))
    path = tmp_path / "labelled.ply"
    save_ply(path, g)
    v = PlyData.read(str(path))["vertex"]
    assert tuple(p.name for p in v.properties) == PLY_PROPERTIES + (FLOOR_PROPERTY,)
    act = np.asarray(g.active_bool)
    np.testing.assert_array_equal(v[FLOOR_PROPERTY], np.where(labels[keep[:48]], 1.0, 0.0).astype(np.float32))
    back = load_ply(path)
    np.testing.assert_array_equal(np.asarray(back.floor_bool), np.asarray(g.floor_bool)[act])
    np.testing.assert_array_equal(np.asarray(back.means), F32(np.asarray(g.means)[act]))
    save_ply(tmp_path / "again.ply", back)
    assert (tmp_path / "again.ply").read_bytes() == path.read_bytes()
    plain = tmp_path / "plain.ply"
    save_ply(plain, Gaussians(g.means, g.log_scales, g.logit_opacities, g.rgb, g.active))
    assert load_ply(plain).floor is None


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3])
def test_reference_file_loads(tmp_path, sh_degree):
    rng = np.random.default_rng(10 + sh_degree)
    table = _reference_vertices(rng, 25, sh_degree=sh_degree)
    path = tmp_path / "ref.ply"
    PlyData([PlyElement.describe(table, "vertex")]).write(str(path))
    _expect_from_table(load_ply(path), table, anisotropic=True)


def test_reference_sh3_ascii_big_endian_and_extras(tmp_path):
    rng = np.random.default_rng(20)
    # shuffled property order, no normals, a uint8 extra, other elements before and after vertex
    table = _reference_vertices(rng, 30, order=lambda m: rng.permutation(m), normals=False)
    extra = rfn.append_fields(table, "label", rng.integers(0, 255, 30).astype("u1"), usemask=False)
    cameras = np.zeros(2, dtype=[("id", "i4"), ("fx", "f8")])
    faces = np.empty(3, dtype=[("vertex_indices", "O"), ("flag", "u1")])
    for i in range(3):
        faces[i] = (np.arange(i + 3, dtype="i4"), i)
    before = PlyElement.describe(faces, "face", val_types={"vertex_indices": "i4"})
    elements = [before, PlyElement.describe(cameras, "camera"), PlyElement.describe(extra, "vertex"),
                PlyElement.describe(faces, "face2", val_types={"vertex_indices": "i4"})]  # fmt: skip
    for text, order in [(False, "<"), (False, ">"), (True, "=")]:
        path = tmp_path / f"ref_{text}_{order}.ply"
        PlyData(elements, text=text, byte_order=order, comments=["made by a test"]).write(str(path))
        _expect_from_table(load_ply(path), table, anisotropic=True)
    head = (tmp_path / "ref_True_=.ply").read_bytes()[:40]
    assert b"format ascii" in head


def test_isotropic_detection(tmp_path):
    rng = np.random.default_rng(30)
    table = _reference_vertices(rng, 20, iso=True)  # equal scales, rotation +-w only (unnormalized)
    path = tmp_path / "iso.ply"
    PlyData([PlyElement.describe(table, "vertex")]).write(str(path))
    g = load_ply(path)
    _expect_from_table(g, table, anisotropic=False)
    np.testing.assert_array_equal(np.asarray(g.log_scales), table["scale_0"].astype(np.float64))
    # one tilted or stretched Gaussian makes the scene anisotropic
    for k, value in [("rot_2", 1e-3), ("scale_1", table["scale_0"][4] + 1e-3)]:
        t = table.copy()
        t[k][4] = value
        PlyData([PlyElement.describe(t, "vertex")]).write(str(path))
        _expect_from_table(load_ply(path), t, anisotropic=True)


# ------------------------------------------------------------------------------ errors
def _write_ref(path, table, text=False):
    PlyData([PlyElement.describe(table, "vertex")], text=text).write(str(path))


def test_error_missing_file(tmp_path):
    with pytest.raises(ValueError, match=r"nope\.ply.*no such file"):
        load_ply(tmp_path / "nope.ply")


def test_error_not_a_ply(tmp_path):
    path = tmp_path / "notes.ply"
    path.write_text("hello, world\n")
    with pytest.raises(ValueError, match=r"notes\.ply.*not a PLY"):
        load_ply(path)
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n")
    with pytest.raises(ValueError, match=r"notes\.ply.*end_header"):
        load_ply(path)
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement face 0\nend_header\n")
    with pytest.raises(ValueError, match=r"no 'vertex' element"):
        load_ply(path)


def test_error_missing_properties_named(tmp_path):
    rng = np.random.default_rng(40)
    table = _reference_vertices(rng, 4, sh_degree=0)
    keep = [k for k in table.dtype.names if k not in ("opacity", "rot_3")]
    path = tmp_path / "partial.ply"
    _write_ref(path, rfn.repack_fields(table[keep]))
    with pytest.raises(ValueError, match=r"partial\.ply.*required properties: opacity, rot_3"):
        load_ply(path)


@pytest.mark.parametrize("text", [False, True])
def test_error_truncated(tmp_path, text):
    rng = np.random.default_rng(41)
    path = tmp_path / "cut.ply"
    _write_ref(path, _reference_vertices(rng, 10, sh_degree=1), text=text)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 200])
    with pytest.raises(ValueError, match=r"cut\.ply.*truncated"):
        load_ply(path)


@pytest.mark.parametrize("text", [False, True])
def test_error_nan(tmp_path, text):
    rng = np.random.default_rng(42)
    table = _reference_vertices(rng, 10, sh_degree=0)
    table["scale_1"][7] = np.nan
    path = tmp_path / "nan.ply"
    _write_ref(path, table, text=text)
    with pytest.raises(ValueError, match=r"nan\.ply.*'scale_1' has 1 NaN"):
        load_ply(path)


def test_error_zero_quaternion(tmp_path):
    rng = np.random.default_rng(43)
    table = _reference_vertices(rng, 5, sh_degree=0)
    for k in ("rot_0", "rot_1", "rot_2", "rot_3"):
        table[k][2] = 0.0
    path = tmp_path / "zeroq.ply"
    _write_ref(path, table)
    with pytest.raises(ValueError, match=r"zeroq\.ply.*zero quaternion"):
        load_ply(path)


def test_save_ply_to_a_directory_names_it(tmp_path):
    with pytest.raises(IsADirectoryError, match=r"save_ply: .* is a directory; give a file name, e.g. .*map\.ply") as e:
        save_ply(tmp_path, _random_scene(np.random.default_rng(0), 4))
    assert ".tmp" not in str(e.value)
    assert list(tmp_path.iterdir()) == []
