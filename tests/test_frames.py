"""Frames I/O: PNG and float32 OpenEXR round trips, the JSON index, documented errors, atomic writes."""

import json

import numpy as np
import pytest

from raem_jax import frames as F
from raem_jax.camera import look_at


def _frame(h=24, w=40, seed=0):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.01, 50.0, (h, w)).astype(np.float32)
    depth[rng.random((h, w)) < 0.2] = 0.0
    cam = look_at([0.1, 0.2, 1.3], [2.0, 1.0, 0.4], width=w, height=h, fov_deg=73.0)
    return F.Frame(rgb, depth, cam)


def test_exr_round_trip_bit_exact(tmp_path):
    rng = np.random.default_rng(1)
    depth = rng.uniform(0, 100, (31, 17)).astype(np.float32)
    special = np.array([0.0, 1e-38, 1.4e-45, 3.4e38, 1.0 + 2**-23, 0.30000001, 99.99999], np.float32)
    depth.ravel()[: len(special)] = special
    F.write_depth(tmp_path / "d.exr", depth)
    back = F.read_depth(tmp_path / "d.exr", shape=(31, 17))
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back.view(np.uint32), depth.view(np.uint32))


def test_png_round_trip(tmp_path):
    rgb = _frame().rgb
    F.write_rgb(tmp_path / "c.png", rgb)
    np.testing.assert_array_equal(F.read_rgb(tmp_path / "c.png"), rgb)


def test_frames_directory_round_trip(tmp_path):
    fr = [_frame(seed=i) for i in range(3)]
    F.write_frames(tmp_path, fr)
    back = F.read_frames(tmp_path)
    assert len(back) == 3
    for a, b in zip(fr, back):
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(np.asarray(a.camera.w2c), np.asarray(b.camera.w2c))
        assert (b.camera.width, b.camera.height) == (40, 24)
        assert float(b.camera.fx) == float(a.camera.fx) and float(b.camera.cy) == float(a.camera.cy)
    # replacing one frame keeps the index sorted and unique
    F.write_frame(tmp_path, 1, fr[0])
    meta = json.loads((tmp_path / "frames.json").read_text())
    assert [e["index"] for e in meta["frames"]] == [0, 1, 2]
    np.testing.assert_array_equal(F.read_frame(tmp_path, 1).depth, fr[0].depth)
    assert not [p for p in tmp_path.rglob("*.tmp")]


@pytest.mark.own_checks  # wrong dtypes and sizes: Frame's own errors, not jaxtyping's
def test_frame_validation():
    f = _frame()
    with pytest.raises(ValueError, match="uint8"):
        F.Frame(f.rgb.astype(np.float32), f.depth, f.camera)
    with pytest.raises(ValueError, match="float32"):
        F.Frame(f.rgb, f.depth.astype(np.float64), f.camera)
    with pytest.raises(ValueError, match="image size"):
        F.Frame(f.rgb[:-1], f.depth[:-1], f.camera)
    bad = f.depth.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        F.Frame(f.rgb, bad, f.camera)


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(F.MissingFileError, match="nope.png"):
        F.read_rgb(tmp_path / "nope.png")
    with pytest.raises(ValueError, match="nope.exr"):
        F.read_depth(tmp_path / "nope.exr")
    (tmp_path / "junk.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(F.FrameFileError, match="junk.png"):
        F.read_rgb(tmp_path / "junk.png")
    (tmp_path / "junk.exr").write_bytes(b"v/1\x01 not an exr at all" * 10)
    with pytest.raises(F.FrameFileError, match="junk.exr"):
        F.read_depth(tmp_path / "junk.exr")
    with pytest.raises(F.MissingFileError, match="frames.json"):
        F.read_frames(tmp_path)
    (tmp_path / "frames.json").write_text("{not json")
    with pytest.raises(F.FrameFileError, match="frames.json"):
        F.read_frames(tmp_path)


def test_wrong_shape_and_dtype_named(tmp_path):
    from PIL import Image

    F.write_rgb(tmp_path / "c.png", _frame().rgb)
    with pytest.raises(F.FrameFileError, match=r"c\.png.*image size"):
        F.read_rgb(tmp_path / "c.png", shape=(10, 10))
    Image.fromarray(np.zeros((4, 4), np.uint8), mode="L").save(tmp_path / "g.png")
    with pytest.raises(F.FrameFileError, match=r"g\.png.*RGB"):
        F.read_rgb(tmp_path / "g.png")
    import OpenEXR

    half = np.ones((4, 4), np.float16)
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"Z": half}) as f:
        f.write(str(tmp_path / "h.exr"))
    with pytest.raises(F.FrameFileError, match=r"h\.exr.*float32"):
        F.read_depth(tmp_path / "h.exr")
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                      {"R": np.ones((4, 4), np.float32)}) as f:
        f.write(str(tmp_path / "r.exr"))
    with pytest.raises(F.FrameFileError, match=r"r\.exr.*'Z'"):
        F.read_depth(tmp_path / "r.exr")
    F.write_depth(tmp_path / "d.exr", np.ones((4, 5), np.float32))
    with pytest.raises(F.FrameFileError, match=r"d\.exr.*image size"):
        F.read_depth(tmp_path / "d.exr", shape=(5, 4))


def test_failed_write_leaves_old_file_and_no_temp(tmp_path, monkeypatch):
    target = tmp_path / "d.exr"
    F.write_depth(target, np.full((3, 3), 2.0, np.float32))
    with pytest.raises(ValueError, match="finite"):
        F.write_depth(target, np.full((3, 3), np.nan, np.float32))
    import OpenEXR

    def boom(self, path):
        with open(path, "wb") as fh:
            fh.write(b"partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(OpenEXR.File, "write", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        F.write_depth(target, np.ones((3, 3), np.float32))
    monkeypatch.undo()
    np.testing.assert_array_equal(F.read_depth(target), np.full((3, 3), 2.0, np.float32))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.exr"]
