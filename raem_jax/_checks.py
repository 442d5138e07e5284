"""The few helpers every stage shares: tracer tests, float leaves, power-of-two buckets, argument
checks, the package's error types and the array-like annotations several modules share. Imports
nothing from the package when it loads (:func:`check_gaussians` reads the class when called), so
every module may use it.

Errors a user meets are one line naming the entry point and the argument; the types here are the
ones shared across modules (a missing file is :class:`MissingFileError` whether it is a mesh, a
path, a frame or a PLY).
"""

from __future__ import annotations

import functools
import math
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeAlias

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Real

__all__ = [
    "Means",
    "MissingFileError",
    "NestedList",
    "Numbers",
    "ObstacleMask",
    "Spread",
    "Waypoints",
    "atomic_write",
    "check_gaussians",
    "check_number",
    "check_positive_int",
    "checked_jit",
    "device_array",
    "error_if",
    "failed_check",
    "float_leaf",
    "is_traced",
    "pow2_ceil",
    "pow2_floor",
]


# --------------------------------------------------------------------------- shared annotations
# What the entry points that validate their inputs themselves (``np.asarray``, then a one-line
# ``ValueError`` naming the argument) accept. Real numbers: integers are promoted to the float
# dtype the function computes in. A Python list's shape cannot be annotated: the function checks it.

#: Numbers as (nested) Python lists or tuples, ``[[0.0, 0.0, 0.5], [1.0, 1.0, 0.5]]``, read with ``np.asarray``.
NestedList: TypeAlias = Sequence[ArrayLike] | Sequence[Sequence[ArrayLike]] | Sequence[Sequence[Sequence[ArrayLike]]]
#: Real numbers of any shape (a scalar, an array or a nested list): the elementwise functions.
Numbers: TypeAlias = Real[ArrayLike, "..."] | NestedList
#: A path of K waypoints (K, 3), meters.
Waypoints: TypeAlias = Real[ArrayLike, "k 3"] | NestedList
#: The centers of N Gaussians (N, 3), meters.
Means: TypeAlias = Real[ArrayLike, "n 3"] | NestedList
#: The spread of N Gaussians: isotropic sigmas (N,) or covariances (N, 3, 3).
Spread: TypeAlias = Real[ArrayLike, " n"] | Real[ArrayLike, "n 3 3"] | NestedList
#: One flag per Gaussian (N,): bools, or numbers where nonzero is True (``Gaussians.mask`` stores 0/1 floats).
ObstacleMask: TypeAlias = Bool[ArrayLike, " n"] | Real[ArrayLike, " n"] | NestedList


class MissingFileError(FileNotFoundError, ValueError):
    """A scene, path, frame or PLY file that does not exist (both a ``FileNotFoundError`` and a ``ValueError``)."""


def is_traced(*trees) -> bool:
    """Whether any leaf of ``trees`` is a JAX tracer (we are inside a caller's ``jit``/``vmap``/``grad``)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(trees))


#: The messages of the package's run-time checks (:func:`error_if`), which :func:`checked_jit` raises.
_RUNTIME_MESSAGES: set[str] = set()


def error_if(x, pred, msg: str):
    """``equinox.error_if(x, pred, msg)``, its message recorded so that :func:`checked_jit` raises it.

    The run-time argument checks of the package go through here (a NaN in traced waypoints, a traced
    ``eps`` outside (0, 1)); ``msg`` is the one-line message of the eager check.
    """
    _RUNTIME_MESSAGES.add(msg)
    return eqx.error_if(x, pred, msg)


def failed_check(error: BaseException) -> str | None:
    """The message of the package's run-time check that ``error`` reports, or None for any other error.

    Equinox raises a failed ``error_if`` as an ``equinox.EquinoxRuntimeError`` whose text holds the
    check's message among lines of its own (no attribute carries the message alone). The message is
    found by looking for the recorded ones in that text (the longest that occurs: one message may
    contain another), so nothing depends on how equinox lays the text out, only on the message
    being in it (``tests/test_errors.py`` checks that it is).
    """
    text = str(error)
    found = [m for m in _RUNTIME_MESSAGES if m in text]
    return max(found, key=len) if found else None


def checked_jit(fn: Callable, **jit_kwargs) -> Callable:
    """``fn`` compiled with ``equinox.filter_jit``, whose failed run-time checks raise one-line ``ValueError``s.

    Inside a compiled function an argument check can only run when the values exist, as an
    ``equinox.error_if`` (a NaN in traced waypoints, a traced ``eps`` outside (0, 1)). Under plain
    ``jax.jit`` its message reaches the caller inside XLA's callback traceback and a banner; a
    function compiled with ``checked_jit`` raises the same ``ValueError`` the eager call raises
    (``"avar: eps must lie in ..."``). As with ``filter_jit``, array leaves are traced and
    everything else (Python numbers, strings, configs) is static, so a bad Python number fails at
    trace time, eagerly.

    **Arguments:**

    - ``fn``: the function to compile.
    - ``jit_kwargs``: passed to ``equinox.filter_jit`` (``donate``, ...).

    **Returns:** the compiled function. It waits for its result, so that a failed check raises at
    the call (a ``ValueError``; any other error unchanged, among them an ``equinox.error_if`` of
    the caller's own).
    """
    compiled = eqx.filter_jit(fn, **jit_kwargs)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        try:
            return jax.block_until_ready(compiled(*args, **kwargs))
        except eqx.EquinoxRuntimeError as e:
            message = failed_check(e)
            if message is None:
                raise
            raise ValueError(message) from None

    return call


def device_array(x: np.ndarray) -> Array:
    """A NumPy array moved to the default device, its dtype canonicalized as ``jnp.asarray`` does.

    A transfer: ``jnp.asarray`` of a NumPy array compiles a small XLA program for every new shape
    (JAX 0.10), which the mapper's per-view bookkeeping would pay on every view.
    """
    x = np.asarray(x)
    return jax.device_put(x.astype(jax.dtypes.canonicalize_dtype(x.dtype), copy=False))


def float_leaf(x):
    """``x`` as a JAX array of a floating dtype (integers and bools become the default float)."""
    if isinstance(x, np.ndarray) and np.issubdtype(x.dtype, np.floating):
        return device_array(x)
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


def pow2_ceil(n: int) -> int:
    """The smallest power of two >= max(n, 1)."""
    return 1 << (max(int(n), 1) - 1).bit_length()


def pow2_floor(n: int) -> int:
    """The largest power of two <= max(n, 1)."""
    return 1 << (max(int(n), 1).bit_length() - 1)


def check_positive_int(fn: str, name: str, value, *, minimum: int = 1, allow_none: bool = False) -> int | None:
    """``value`` as an int >= ``minimum`` (a bool is not an int here), or a ``ValueError`` naming it."""
    if value is None and allow_none:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < minimum:
        what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise ValueError(f"{fn}: {name} must be {what}{' or None' if allow_none else ''}, got {value!r}")
    return int(value)


def check_gaussians(fn: str, x) -> None:
    """A ``TypeError`` naming ``fn`` unless ``x`` is a :class:`~raem_jax.gaussians.Gaussians` (a map)."""
    from .gaussians import Gaussians  # at call time: gaussians imports this module

    if not isinstance(x, Gaussians):
        raise TypeError(f"{fn}: expected Gaussians, got {type(x).__name__}")


def check_number(fn: str, name: str, value, *, lo=None, hi=None, lo_open=False, hi_open=False) -> float:
    """``value`` as a finite float in the given range, or a ``ValueError`` naming it (never a TypeError)."""
    ok = not isinstance(value, (bool, np.bool_, str, bytes)) and np.ndim(value) == 0
    try:
        v = float(value) if ok else math.nan
    except (TypeError, ValueError):
        v = math.nan
    if math.isfinite(v):
        ok = (lo is None or (v > lo if lo_open else v >= lo)) and (hi is None or (v < hi if hi_open else v <= hi))
    else:
        ok = False
    if not ok:
        if lo is not None and hi is not None:
            rng = f" in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        elif lo is not None:
            rng = f" {'>' if lo_open else '>='} {lo:g}"
        else:
            rng = ""
        raise ValueError(f"{fn}: {name} must be a finite number{rng}, got {value!r}")
    return v


def atomic_write(path, write: Callable[[str], None], *, make_parents: bool = True) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it into place.

    A reader never sees a half-written file (the data is synced before the rename), and a failed
    write leaves no temporary file. The
    file gets the permissions of a plain ``open`` (the umask's). With ``make_parents=False`` a
    missing folder is a :class:`MissingFileError` naming it.
    """
    path = Path(path)
    folder = path.parent
    if make_parents:
        folder.mkdir(parents=True, exist_ok=True)
    elif not folder.is_dir():
        raise MissingFileError(f"the folder of {str(path)!r} does not exist ({folder})")
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)  # on disk before it takes the name
        finally:
            os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
