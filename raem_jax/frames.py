"""Captured RGB-D frames on disk (docs/method.md#outputs): RGB as PNG, depth as float32 OpenEXR, cameras as JSON.

A frames directory holds ``rgb/NNNNNN.png`` (8-bit RGB), ``depth/NNNNNN.exr`` (one float32 channel
``Z``: z-depth in meters, 0 = no hit, ZIP compression, lossless) and ``frames.json``::

    {"format": "raem_jax.frames", "version": 1, "convention": "...",
     "frames": [{"index": 0, "rgb": "rgb/000000.png", "depth": "depth/000000.exr",
                 "camera": {"fx": ..., "fy": ..., "cx": ..., "cy": ..., "width": ..., "height": ...,
                            "near": ..., "far": ..., "w2c": [[...4 x 4...]]}}]}

Cameras are OpenCV (x right, y down, z forward) world-to-camera matrices with pixel centers at
+0.5 (docs/method.md#conventions). Every file is written to a temporary name in the same folder and renamed, so a
reader never sees a half-written file. Readers check shape and dtype and name the file on error.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
from jaxtyping import Float, UInt8

from ._checks import MissingFileError, atomic_write
from .camera import Camera

__all__ = [
    "Frame",
    "FrameFileError",
    "FrameLike",
    "MissingFileError",
    "write_rgb",
    "read_rgb",
    "write_depth",
    "read_depth",
    "camera_to_dict",
    "camera_from_dict",
    "write_frame",
    "write_frames",
    "read_frame",
    "read_frames",
]

FORMAT = "raem_jax.frames"
VERSION = 1
INDEX_FILE = "frames.json"
CONVENTION = (
    "OpenCV camera (x right, y down, z forward); w2c maps world to camera; pixel (u, v) has its "
    "center at (u + 0.5, v + 0.5); depth is z-depth in meters, 0 = no hit"
)


class FrameFileError(ValueError):
    """A frame file that exists but has the wrong content (corrupt, wrong shape or dtype)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Frame:
    """One captured view: RGB (H, W, 3) uint8, z-depth (H, W) float32 (0 = no hit) and its camera."""

    rgb: UInt8[np.ndarray, "h w 3"]
    depth: Float[np.ndarray, "h w"]
    camera: Camera

    def __post_init__(self):
        rgb, depth = np.asarray(self.rgb), np.asarray(self.depth)
        if not isinstance(self.camera, Camera) or self.camera.batch_shape != ():
            raise ValueError("Frame: camera must be a single Camera")
        hw = (self.camera.height, self.camera.width)
        _check_rgb(rgb, "Frame.rgb", hw)
        _check_depth(depth, "Frame.depth", hw)
        object.__setattr__(self, "rgb", rgb)
        object.__setattr__(self, "depth", depth)


@runtime_checkable
class FrameLike(Protocol):
    """Any object with a frame's ``rgb``, ``depth`` and ``camera`` (a :class:`Frame`, or a user's own type).

    What :meth:`raem_jax.mapping.Mapper.add_frame` reads. ``isinstance`` checks only that the three
    attributes exist; ``add_frame`` checks their values itself (a one-line ``MappingError``).
    """

    rgb: UInt8[np.ndarray, "h w 3"]
    depth: Float[np.ndarray, "h w"]
    camera: Camera


def _check_rgb(rgb: np.ndarray, what, shape=None) -> None:
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise FrameFileError(f"{what}: expected RGB uint8 of shape (H, W, 3), got {rgb.dtype} {rgb.shape}")
    if shape is not None and rgb.shape[:2] != tuple(shape):
        raise FrameFileError(f"{what}: expected image size {tuple(shape)} (H, W), got {rgb.shape[:2]}")


def _check_depth(depth: np.ndarray, what, shape=None) -> None:
    if depth.dtype != np.float32 or depth.ndim != 2:
        raise FrameFileError(f"{what}: expected depth float32 of shape (H, W), got {depth.dtype} {depth.shape}")
    if shape is not None and depth.shape != tuple(shape):
        raise FrameFileError(f"{what}: expected image size {tuple(shape)} (H, W), got {depth.shape}")
    if not np.all(np.isfinite(depth)) or np.any(depth < 0):
        raise FrameFileError(f"{what}: depth must be finite and non-negative (0 = no hit)")


def _existing(path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise MissingFileError(f"frame file not found: {p}")
    return p


# --------------------------------------------------------------------------- images
def write_rgb(path, rgb: UInt8[np.ndarray, "h w 3"]) -> None:
    """Write an RGB uint8 image as 8-bit PNG (atomically)."""
    from PIL import Image

    rgb = np.asarray(rgb)
    _check_rgb(rgb, f"write_rgb({path})")
    atomic_write(Path(path), lambda tmp: Image.fromarray(rgb, mode="RGB").save(tmp, format="PNG"))


def read_rgb(path, *, shape: tuple[int, int] | None = None) -> UInt8[np.ndarray, "h w 3"]:
    """Read an 8-bit RGB PNG; ``shape`` (H, W) is checked when given."""
    from PIL import Image, UnidentifiedImageError

    p = _existing(path)
    try:
        with Image.open(p) as im:
            if im.format != "PNG" or im.mode != "RGB":
                raise FrameFileError(f"{p}: expected an 8-bit RGB PNG, got {im.format} mode {im.mode}")
            rgb = np.array(im)
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise FrameFileError(f"{p}: not a readable PNG ({e})") from None
    _check_rgb(rgb, p, shape)
    return rgb


def write_depth(path, depth: Float[np.ndarray, "h w"]) -> None:
    """Write a float32 z-depth image as single-channel (``Z``) OpenEXR, ZIP-compressed (lossless)."""
    import OpenEXR

    depth = np.asarray(depth)
    _check_depth(depth, f"write_depth({path})")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    data = np.ascontiguousarray(depth)

    def write(tmp):
        with OpenEXR.File(header, {"Z": data}) as f:
            f.write(tmp)

    atomic_write(Path(path), write)


def read_depth(path, *, shape: tuple[int, int] | None = None) -> Float[np.ndarray, "h w"]:
    """Read a float32 z-depth OpenEXR (channel ``Z``); ``shape`` (H, W) is checked when given."""
    import OpenEXR

    p = _existing(path)
    try:
        with OpenEXR.File(str(p)) as f:
            channels = f.channels()
            if "Z" not in channels:
                raise FrameFileError(f"{p}: expected an EXR depth channel 'Z', found {sorted(channels)}")
            depth = np.array(channels["Z"].pixels)
    except FrameFileError:
        raise
    except Exception as e:  # OpenEXR raises RuntimeError/OSError variants for bad files
        raise FrameFileError(f"{p}: not a readable OpenEXR file ({type(e).__name__}: {e})") from None
    _check_depth(depth, p, shape)
    return depth


# --------------------------------------------------------------------------- cameras
def camera_to_dict(camera: Camera) -> dict:
    """JSON-ready intrinsics and pose of a single camera."""
    if camera.batch_shape != ():
        raise ValueError("camera_to_dict: expected a single camera")
    return {
        "fx": float(camera.fx),
        "fy": float(camera.fy),
        "cx": float(camera.cx),
        "cy": float(camera.cy),
        "width": int(camera.width),
        "height": int(camera.height),
        "near": float(camera.near),
        "far": float(camera.far),
        "w2c": np.asarray(camera.w2c, dtype=np.float64).tolist(),
    }


def camera_from_dict(d: dict, *, source: str = "camera") -> Camera:
    """The camera of :func:`camera_to_dict`; ``source`` names the file in errors."""
    try:
        w2c = np.array(d["w2c"], dtype=np.float64)
        cam = Camera(
            float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]),
            w2c, float(d.get("near", 0.01)), float(d.get("far", 100.0)),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise FrameFileError(f"{source}: bad camera entry ({type(e).__name__}: {e})") from None
    return cam


# --------------------------------------------------------------------------- directories
def _read_index(directory: Path) -> dict:
    p = directory / INDEX_FILE
    if not p.is_file():
        raise MissingFileError(f"frame index not found: {p}")
    try:
        index = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FrameFileError(f"{p}: not valid JSON ({e})") from None
    if not isinstance(index, dict) or index.get("format") != FORMAT or not isinstance(index.get("frames"), list):
        raise FrameFileError(f"{p}: not a {FORMAT} index")
    if index.get("version") != VERSION:
        raise FrameFileError(f"{p}: unsupported version {index.get('version')!r} (expected {VERSION})")
    return index


def write_frame(directory, index: int, frame: Frame) -> None:
    """Write one frame (PNG, EXR) and add or replace its entry in ``frames.json`` (each atomically)."""
    if not isinstance(frame, Frame):
        raise ValueError(f"write_frame: expected a Frame, got {type(frame).__name__}")
    if not (isinstance(index, (int, np.integer)) and index >= 0):
        raise ValueError(f"write_frame: index must be a non-negative integer, got {index!r}")
    directory = Path(directory)
    rgb_rel, depth_rel = f"rgb/{int(index):06d}.png", f"depth/{int(index):06d}.exr"
    write_rgb(directory / rgb_rel, frame.rgb)
    write_depth(directory / depth_rel, frame.depth)
    if (directory / INDEX_FILE).exists():
        meta = _read_index(directory)
    else:
        meta = {"format": FORMAT, "version": VERSION, "convention": CONVENTION, "frames": []}
    entries = [e for e in meta["frames"] if e.get("index") != int(index)]
    entries.append({"index": int(index), "rgb": rgb_rel, "depth": depth_rel, "camera": camera_to_dict(frame.camera)})
    meta["frames"] = sorted(entries, key=lambda e: e["index"])
    text = json.dumps(meta, indent=1)
    atomic_write(directory / INDEX_FILE, lambda tmp: Path(tmp).write_text(text))


def write_frames(directory, frames) -> None:
    """Write frames 0..N-1 into ``directory``."""
    for i, frame in enumerate(frames):
        write_frame(directory, i, frame)


def _load_entry(directory: Path, entry: dict) -> Frame:
    source = str(directory / INDEX_FILE)
    try:
        rgb_rel, depth_rel, cam_d = entry["rgb"], entry["depth"], entry["camera"]
    except (KeyError, TypeError):
        raise FrameFileError(f"{source}: frame entry {entry!r} lacks rgb, depth or camera") from None
    camera = camera_from_dict(cam_d, source=f"{source} (frame {entry.get('index')})")
    hw = (camera.height, camera.width)
    return Frame(read_rgb(directory / rgb_rel, shape=hw), read_depth(directory / depth_rel, shape=hw), camera)


def read_frame(directory, index: int) -> Frame:
    """The frame with ``index`` from a frames directory."""
    directory = Path(directory)
    for entry in _read_index(directory)["frames"]:
        if entry.get("index") == index:
            return _load_entry(directory, entry)
    raise FrameFileError(f"{directory / INDEX_FILE}: no frame with index {index}")


def read_frames(directory) -> list[Frame]:
    """All frames of a frames directory, in index order."""
    directory = Path(directory)
    return [_load_entry(directory, e) for e in _read_index(directory)["frames"]]
