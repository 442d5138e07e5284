"""3DGS PLY interchange (docs/method.md#gaussian-scene, docs/ply.md): :func:`save_ply` and :func:`load_ply`, numpy only.

Files use the layout of the reference INRIA 3DGS trainer: one ``vertex`` element whose float32
properties are ``x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 [f_rest_*] opacity scale_0 scale_1 scale_2
rot_0 rot_1 rot_2 rot_3``. Opacity is stored as a logit, scales as logs, the quaternion w first,
and the colour as the degree-0 spherical-harmonic coefficient ``f_dc = (rgb - 0.5) / SH_C0``;
``f_rest`` (higher SH degrees, channel-major) is written by other trainers and ignored here.

Export writes SH degree 0 (no ``f_rest``), zero normals, and only the active Gaussians, in
binary little-endian, atomically (a temporary file in the same folder, then a rename), so a
reader never sees a half-written file. The bytes equal what ``plyfile`` writes for the same
array, which common splat viewers open. A map with floor labels (:attr:`raem_jax.Gaussians.floor`)
gets one more float32 property, ``floor`` (1 floor, 0 not), after ``rot_3``: viewers skip it as
they skip any extra property, and :func:`load_ply` reads it back.

Import reads binary little/big-endian and ascii files of SH degree 0 to 3, with extra
properties, any property order, any numeric property types, and other elements before or after
``vertex``. Colour is ``rgb = 0.5 + SH_C0 * f_dc``, kept unclipped (as the renderer uses colours
as given); clip it yourself where [0, 1] is needed. Export then import returns the float32 values
of means, log scales, opacity logits and quaternions exactly; rgb goes through ``f_dc`` in
float32, so about one value in six comes back off by a rounding step (at most 1e-7 absolute). A scene comes back isotropic when every Gaussian's three log scales agree
up to float32 rounding and its rotation is the identity (q or -q); otherwise anisotropic, with
``log_scales_xyz``, normalized ``quats`` (w first; rows already unit to float32 rounding are kept
as stored) and ``log_scales`` = the mean log scale.
Every problem with a file (not a PLY, missing properties, truncated data, NaN or infinite
values) raises :class:`ValueError` naming the file; a missing file (or, on export, a missing
folder) raises :class:`~raem_jax._checks.MissingFileError`, both a ``FileNotFoundError`` and a
``ValueError``, as :func:`raem_jax.scenes.load_scene` does.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import jax.numpy as jnp
import numpy as np
from jaxtyping import Float

from ._checks import MissingFileError, atomic_write
from .gaussians import Gaussians

__all__ = ["SH_C0", "PLY_PROPERTIES", "FLOOR_PROPERTY", "save_ply", "load_ply"]

#: Degree-0 real spherical-harmonic constant, 1 / (2 sqrt(pi)).
SH_C0 = 0.28209479177387814

#: Vertex properties :func:`save_ply` writes, in order (all float32).
PLY_PROPERTIES = (
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
    "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
)  # fmt: skip

#: The extra vertex property of a labelled map's floor Gaussians (1 floor, 0 not).
FLOOR_PROPERTY = "floor"

#: Vertex properties :func:`load_ply` requires.
_REQUIRED = ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
             "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")  # fmt: skip

# PLY scalar type names (both spellings) -> numpy type codes.
_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_MAX_HEADER = 1 << 20
_F32_EPS = float(np.finfo(np.float32).eps)


# ------------------------------------------------------------------------------------ export
def save_ply(path: str | os.PathLike, gaussians: Gaussians) -> None:
    """Write the active Gaussians to ``path`` in the reference 3DGS PLY layout (SH degree 0)."""
    if Path(path).is_dir():
        raise IsADirectoryError(f"save_ply: {os.fspath(path)!r} is a directory; give a file name, e.g. {os.fspath(Path(path) / 'map.ply')!r}")
    keep = np.asarray(gaussians.active_bool)
    n = int(keep.sum())
    means = np.asarray(gaussians.means, np.float64)[keep]
    f_dc = (np.asarray(gaussians.rgb, np.float64)[keep] - 0.5) / SH_C0
    if gaussians.is_anisotropic:
        log_scales = np.asarray(gaussians.log_scales_xyz, np.float64)[keep]
        quats = np.asarray(gaussians.quats, np.float64)[keep]
    else:
        log_scales = np.repeat(np.asarray(gaussians.log_scales, np.float64)[keep, None], 3, axis=1)
        quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    columns = {
        "x": means[:, 0], "y": means[:, 1], "z": means[:, 2],
        "f_dc_0": f_dc[:, 0], "f_dc_1": f_dc[:, 1], "f_dc_2": f_dc[:, 2],
        "opacity": np.asarray(gaussians.logit_opacities, np.float64)[keep],
        "scale_0": log_scales[:, 0], "scale_1": log_scales[:, 1], "scale_2": log_scales[:, 2],
        "rot_0": quats[:, 0], "rot_1": quats[:, 1], "rot_2": quats[:, 2], "rot_3": quats[:, 3],
    }  # fmt: skip
    names = PLY_PROPERTIES
    if gaussians.floor is not None:
        names = names + (FLOOR_PROPERTY,)
        columns[FLOOR_PROPERTY] = np.asarray(gaussians.floor_bool)[keep].astype(np.float64)
    data = np.zeros(n, dtype=[(name, "<f4") for name in names])
    with np.errstate(over="raise"):
        try:
            for name, column in columns.items():
                data[name] = column
        except FloatingPointError:
            raise ValueError(f"save_ply({os.fspath(path)!r}): {name} overflows float32") from None
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {name}" for name in names]
    header += ["end_header", ""]
    payload = "\n".join(header).encode("ascii") + data.tobytes()
    try:
        atomic_write(path, lambda tmp: Path(tmp).write_bytes(payload), make_parents=False)
    except MissingFileError as e:
        raise MissingFileError(f"save_ply: {e}") from None


# ------------------------------------------------------------------------------------ import
@dataclass(frozen=True)
class _Property:
    """One header property: name, numpy type code, and the count type when it is a list."""

    name: str
    code: str
    count_code: str | None = None


@dataclass(frozen=True)
class _Element:
    """One header element: name, row count and properties."""

    name: str
    count: int
    properties: tuple[_Property, ...]

    @property
    def has_lists(self) -> bool:
        """Whether any property is a list (rows then have variable size)."""
        return any(p.count_code is not None for p in self.properties)


def _fail(path: str, problem: str) -> ValueError:
    return ValueError(f"load_ply({path!r}): {problem}")


def _parse_header(path: str, raw: bytes) -> tuple[str | None, list[_Element], int]:
    """The format's byte order ('<', '>', or None for ascii), the elements, and the data offset."""
    if raw[:8].split()[:1] != [b"ply"]:
        raise _fail(path, "not a PLY file (it does not start with the 'ply' magic line)")
    end = -1
    for marker in (b"\nend_header\n", b"\nend_header\r\n", b"\rend_header\r"):
        at = raw.find(marker, 0, _MAX_HEADER)
        if at >= 0 and (end < 0 or at < end):
            end, end_len = at, len(marker)
    if end < 0:
        raise _fail(path, "truncated or malformed header (no 'end_header' line)")
    try:
        lines = raw[:end].decode("ascii").splitlines()[1:]
    except UnicodeDecodeError:
        raise _fail(path, "header is not ascii text") from None
    fmt: str | None = None
    seen_format = False
    elements: list[tuple[str, int, list[_Property]]] = []
    for line in lines:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        key = words[0]
        if key == "format" and len(words) == 3 and not seen_format:
            if words[1] not in _FORMATS:
                raise _fail(path, f"unknown PLY format {words[1]!r}")
            fmt, seen_format = _FORMATS[words[1]], True
        elif key == "element" and len(words) == 3:
            try:
                count = int(words[2])
            except ValueError:
                count = -1
            if count < 0:
                raise _fail(path, f"bad element count in header line {line!r}")
            elements.append((words[1], count, []))
        elif key == "property" and elements:
            props = elements[-1][2]
            if len(words) == 3 and words[1] in _TYPES:
                prop = _Property(words[2], _TYPES[words[1]])
            elif len(words) == 5 and words[1] == "list" and words[2] in _TYPES and words[3] in _TYPES:
                prop = _Property(words[4], _TYPES[words[3]], _TYPES[words[2]])
            else:
                raise _fail(path, f"malformed property line {line!r}")
            if any(p.name == prop.name for p in props):
                raise _fail(path, f"element {elements[-1][0]!r} repeats property {prop.name!r}")
            props.append(prop)
        else:
            raise _fail(path, f"malformed header line {line!r}")
    if not seen_format:
        raise _fail(path, "header has no 'format' line")
    parsed = [_Element(name, count, tuple(props)) for name, count, props in elements]
    return fmt, parsed, end + end_len


def _read_binary(path: str, buf: memoryview, offset: int, el: _Element, order: str, want: bool):
    """Read (or skip when not ``want``) a binary element; returns (columns or None, new offset)."""
    if not el.has_lists:
        row = np.dtype([(p.name, order + p.code) for p in el.properties])
        size = el.count * row.itemsize
        if offset + size > len(buf):
            raise _fail(
                path,
                f"truncated data: element {el.name!r} needs {size} bytes, "
                f"{max(len(buf) - offset, 0)} remain",
            )
        if not want:
            return None, offset + size
        table = np.frombuffer(buf, dtype=row, count=el.count, offset=offset)
        return {p.name: table[p.name].astype(np.float64) for p in el.properties}, offset + size
    columns = {p.name: np.empty(el.count) for p in el.properties if p.count_code is None}
    try:
        for i in range(el.count):
            for p in el.properties:
                if p.count_code is None:
                    item = np.dtype(order + p.code)
                    if want:
                        columns[p.name][i] = np.frombuffer(buf, item, 1, offset)[0]
                    offset += item.itemsize
                else:
                    length = int(np.frombuffer(buf, np.dtype(order + p.count_code), 1, offset)[0])
                    offset += np.dtype(p.count_code).itemsize + length * np.dtype(p.code).itemsize
        if offset > len(buf):
            raise ValueError
    except ValueError:
        raise _fail(path, f"truncated data in element {el.name!r}") from None
    return (columns if want else None), offset


def _read_ascii(path: str, tokens: list[bytes], pos: int, el: _Element, want: bool):
    """Read (or skip when not ``want``) an ascii element; returns (columns or None, new position)."""
    try:
        if not el.has_lists:
            k = len(el.properties)
            need = el.count * k
            if pos + need > len(tokens):
                left = len(tokens) - pos
                raise _fail(path, f"truncated data: element {el.name!r} needs {need} values, {left} remain")
            if not want:
                return None, pos + need
            table = np.array(tokens[pos : pos + need], dtype=np.float64).reshape(el.count, k)
            return {p.name: table[:, j] for j, p in enumerate(el.properties)}, pos + need
        columns = {p.name: np.empty(el.count) for p in el.properties if p.count_code is None}
        for i in range(el.count):
            for p in el.properties:
                if p.count_code is None:
                    if want:
                        columns[p.name][i] = float(tokens[pos])
                    pos += 1
                else:
                    pos += 1 + int(tokens[pos])
        if pos > len(tokens):
            raise IndexError
        return (columns if want else None), pos
    except IndexError:
        raise _fail(path, f"truncated data in element {el.name!r}") from None
    except ValueError as err:
        if str(err).startswith("load_ply("):
            raise
        raise _fail(path, f"unreadable number in element {el.name!r} ({err})") from None


def _read_vertices(path: str) -> dict[str, Float[np.ndarray, " n"]]:
    """The vertex element's scalar properties, as float64 columns."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise MissingFileError(f"load_ply({path!r}): no such file") from None
    except IsADirectoryError:
        raise _fail(path, "is a directory, not a PLY file") from None
    except OSError as err:
        raise _fail(path, f"cannot be read ({err.strerror})") from None
    order, elements, offset = _parse_header(path, raw)
    if not any(el.name == "vertex" for el in elements):
        raise _fail(path, "no 'vertex' element in the header")
    if order is None:
        tokens, pos = raw[offset:].split(), 0
    for el in elements:
        want = el.name == "vertex"
        if order is None:
            columns, pos = _read_ascii(path, tokens, pos, el, want)
        else:
            columns, offset = _read_binary(path, memoryview(raw), offset, el, order, want)
        if want:
            return columns
    raise AssertionError("unreachable")


def load_ply(
    path: str | os.PathLike,
    *,
    dtype=None,
    anisotropic: bool | Literal["auto"] = "auto",
) -> Gaussians:
    """Read a 3DGS PLY (any trainer, SH degree 0 to 3) into :class:`Gaussians`, all active.

    A ``floor`` property (``save_ply``'s floor labels) becomes :attr:`Gaussians.floor` (nonzero:
    floor); without one the map is unlabelled. ``anisotropic="auto"`` keeps the full covariance only where the file has one (see the module
    docstring); ``True`` always keeps it, ``False`` always drops it (mean log scale). ``dtype``
    defaults to the default float (float64 with x64 enabled).
    """
    if anisotropic not in ("auto", True, False):
        raise ValueError(f"load_ply: anisotropic must be 'auto', True or False, got {anisotropic!r}")
    path = os.fspath(path)
    cols = _read_vertices(path)
    missing = [name for name in _REQUIRED if name not in cols]
    if missing:
        raise _fail(path, f"the vertex element lacks required properties: {', '.join(missing)}")
    for name in _REQUIRED:
        bad = int(np.count_nonzero(~np.isfinite(cols[name])))
        if bad:
            raise _fail(path, f"property {name!r} has {bad} NaN or infinite value(s)")
    stack = lambda names: np.stack([cols[k] for k in names], axis=1)  # noqa: E731
    means = stack(("x", "y", "z"))
    rgb = 0.5 + SH_C0 * stack(("f_dc_0", "f_dc_1", "f_dc_2"))
    log_scales_xyz = stack(("scale_0", "scale_1", "scale_2"))
    quats = stack(("rot_0", "rot_1", "rot_2", "rot_3"))
    norms = np.linalg.norm(quats, axis=1, keepdims=True)
    if np.any(norms == 0):
        raise _fail(path, f"{int(np.sum(norms == 0))} Gaussian(s) have a zero quaternion")
    # Rows already unit to float32 rounding are kept as stored, so export-import is exact.
    quats = np.where(np.abs(norms - 1.0) <= 4 * _F32_EPS, quats, quats / norms)
    if anisotropic == "auto":
        anisotropic = not _is_isotropic(log_scales_xyz, quats)
    floor = None
    if FLOOR_PROPERTY in cols:
        if not np.all(np.isfinite(cols[FLOOR_PROPERTY])):
            raise _fail(path, f"property {FLOOR_PROPERTY!r} has NaN or infinite values")
        floor = (cols[FLOOR_PROPERTY] != 0).astype(np.float64)
    dtype = dtype or jnp.result_type(float)
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return Gaussians(
        cast(means),
        cast(log_scales_xyz.mean(axis=1)),
        cast(cols["opacity"]),
        cast(rgb),
        None,
        cast(log_scales_xyz) if anisotropic else None,
        cast(quats) if anisotropic else None,
        None if floor is None else cast(floor),
    )


def _is_isotropic(log_scales_xyz: Float[np.ndarray, "n 3"], quats: Float[np.ndarray, "n 4"]) -> bool:
    """Whether every Gaussian has equal scales (up to float32 rounding) and an identity rotation."""
    spread = log_scales_xyz.max(axis=1) - log_scales_xyz.min(axis=1)
    tol = 4 * _F32_EPS * np.maximum(1.0, np.abs(log_scales_xyz).max(axis=1))
    equal = np.all(spread <= tol)
    identity = np.all(np.linalg.norm(quats[:, 1:], axis=1) <= 4 * _F32_EPS)
    return bool(equal and identity)
