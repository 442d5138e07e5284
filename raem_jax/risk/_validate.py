"""Argument checks shared by the risk and metrics functions (eager, before tracing: docs/method.md#conventions).

Concrete inputs are checked in NumPy, before any tracing, and raise a one-line ``ValueError``
naming the function and the argument; traced inputs (inside a caller's ``jit``) get an
``equinox.error_if`` runtime check. Never a silent NaN.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .._checks import device_array, error_if, is_traced

__all__ = [
    "as_dtype",
    "check_eps",
    "check_finite",
    "check_mask",
    "check_no_nan",
    "check_points",
    "check_scalar",
    "check_sigma",
    "check_values",
    "float_dtype",
    "opacity_filter",
    "real_array",
]


def check_values(fn: str, name: str, x, bad, problem: str, *, range_ok=None):
    """Validate the raw input ``x``: ``bad(xp, a)`` flags bad entries (xp is numpy or jax.numpy).

    Concrete inputs are checked in NumPy, before any tracing, and raise ``ValueError``; traced
    inputs (inside a caller's jit) get an ``equinox.error_if`` runtime check. ``range_ok(lo, hi)``,
    when given, decides a concrete non-empty array from its minimum and maximum alone (NaN when it
    holds a NaN: NumPy's reductions propagate it), in place of ``bad`` on every entry; it must
    accept exactly the arrays ``bad`` accepts.
    """
    msg = f"{fn}: {name} {problem}"
    if is_traced(x):
        return error_if(x, jnp.any(bad(jnp, x)), msg)
    a = np.asarray(x)
    if range_ok is not None:
        failed = a.size > 0 and not range_ok(a.min(), a.max())
    else:
        failed = np.any(bad(np, a))
    if failed:
        raise ValueError(msg)
    return x


def float_dtype(*xs):
    """The floating dtype the inputs compute in (nested lists count as NumPy arrays)."""
    xs = [np.asarray(x) if isinstance(x, (list, tuple)) else x for x in xs]
    dt = jnp.result_type(*xs)
    return dt if jnp.issubdtype(dt, jnp.floating) else jnp.result_type(float)


def real_array(fn: str, name: str, x):
    """``x`` as an array (NumPy when concrete, so validation never traces), real-valued."""
    if not is_traced(x) and not isinstance(x, (np.ndarray, jax.Array)):
        try:
            x = np.asarray(x)
        except ValueError:
            raise ValueError(f"{fn}: {name} must be a rectangular array of numbers (got a ragged sequence)") from None
    dt = x.dtype
    if not (jnp.issubdtype(dt, jnp.floating) or jnp.issubdtype(dt, jnp.integer) or dt == bool):
        raise ValueError(f"{fn}: {name} must be real-valued, got dtype {dt}")
    return x


def _finite_range(lo, hi) -> bool:
    return bool(np.isfinite(lo) & np.isfinite(hi))


def check_finite(fn, name, x):
    return check_values(fn, name, real_array(fn, name, x), lambda xp, a: ~xp.isfinite(a), "contains NaN or inf", range_ok=_finite_range)


def check_no_nan(fn, name, x):
    """A distance-like array: NaN and -inf are errors, +inf (no obstacle) is allowed."""
    return check_values(
        fn, name, real_array(fn, name, x), lambda xp, a: xp.isnan(a) | (a == -xp.inf), "contains NaN or -inf",
        range_ok=lambda lo, hi: bool((lo > -np.inf) & ~np.isnan(hi)),
    )  # fmt: skip


def check_sigma(fn, name, x):
    x = check_finite(fn, name, x)
    return check_values(fn, name, x, lambda xp, a: a < 0, "must be non-negative (a standard deviation)", range_ok=lambda lo, hi: bool(lo >= 0))


def check_eps(fn, eps):
    return check_values(fn, "eps", real_array(fn, "eps", eps), lambda xp, a: ~((a > 0) & (a < 1)), "must lie in the open interval (0, 1) (and not be NaN)")


def check_scalar(fn, name, x):
    if np.ndim(x) != 0:
        raise ValueError(f"{fn}: {name} must be a scalar, got shape {tuple(np.shape(x))}")
    return x


def check_points(fn: str, name: str, x, n: int | None = None):
    x = real_array(fn, name, x)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{fn}: {name} must have shape (N, 3), got {tuple(x.shape)}")
    if n is not None and x.shape[0] != n:
        raise ValueError(f"{fn}: {name} must have {n} rows (one per Gaussian), got {x.shape[0]}")
    return check_finite(fn, name, x)


def check_mask(fn: str, name: str, mask, n: int):
    """A boolean (N,) mask (nonzero = True); None means all True."""
    if mask is None:
        return jnp.ones((n,), bool)
    m = real_array(fn, name, mask)
    if m.shape != (n,):
        raise ValueError(f"{fn}: {name} must have shape ({n},) (one entry per Gaussian), got {tuple(m.shape)}")
    if m.dtype != bool:
        m = check_values(fn, name, m, lambda xp, a: xp.isnan(a), "contains NaN", range_ok=lambda lo, hi: not bool(np.isnan(lo) | np.isnan(hi)))
    return jnp.asarray(m) != 0


def as_dtype(x, dtype) -> Array:
    """``x`` as a JAX array of ``dtype``; a NumPy array already of that dtype is only transferred."""
    if isinstance(x, np.ndarray) and x.dtype == dtype:
        return device_array(x)
    return jnp.asarray(x).astype(dtype)



def opacity_filter(fn, valid, opacities, min_opacity, n, dt):
    mo = check_values(fn, "min_opacity", check_scalar(fn, "min_opacity", real_array(fn, "min_opacity", min_opacity)), lambda xp, a: ~((a >= 0) & (a <= 1)), "must lie in [0, 1]")
    if opacities is None:
        if is_traced(mo) or float(mo) > 0:
            raise ValueError(f"{fn}: min_opacity > 0 needs opacities (one per Gaussian)")
        return valid
    op = real_array(fn, "opacities", opacities)
    if op.shape != (n,):
        raise ValueError(f"{fn}: opacities must have shape ({n},), got {tuple(op.shape)}")
    op = check_values(
        fn, "opacities", op, lambda xp, a: ~((a >= 0) & (a <= 1)), "must lie in [0, 1] (and not be NaN)",
        range_ok=lambda lo, hi: bool((lo >= 0) & (hi <= 1)),
    )  # fmt: skip
    return valid & (as_dtype(op, dt) >= as_dtype(mo, dt))

