"""Backend-specific speed and rounding paths, each beside the plain version it stands in for.

The math modules call the named function here and read plainly; a backend that does not need a
trick (a GPU) gets the plain version. Each pair is tested to agree (``tests/test_backend.py``); the
timings that justify them are in ``docs/benchmarks.md``.

=========================  ==================================  ===========================
fast path                  what it does                        plain version
=========================  ==================================  ===========================
:func:`sort_keys`          NumPy sort in a host callback       ``jnp.sort`` (non-CPU, or
                           on the CPU backend (its own         ``RAEM_HOST_SORT=0``)
                           primitive, :data:`host_sort_p`)
:func:`spatial_argsort`    NumPy sort of (code, position)      ``jnp.argsort``
                           keys when eager on CPU
:func:`run_chunks`         host threads, ``workers`` at once   one call after the other
:func:`rounding_zero`      a runtime 0 that pins rounding      the constant 0
=========================  ==================================  ===========================

JAX never writes a program with a host callback to its persistent compilation cache, so on the
CPU the renderer's, the mapping step's and the Fisher passes' programs are compiled afresh in every
process. ``RAEM_HOST_SORT=0`` in the environment (read once, at import; :func:`use_host_sort` at run
time) makes :func:`sort_keys` the plain sort everywhere: every program is then cacheable, for work
that compiles more than it computes (the test suite, a sweep's runs, which share one cache); the
results are the same (integer keys).

The Fisher diagonal's two strips per view (``raem_jax.fisher._views.strips``) is the one fast
path that needs a camera, so it lives there, beside its plain whole-view version.
"""

from __future__ import annotations

import concurrent.futures
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.core import Primitive
from jax.interpreters import batching, mlir

from ._checks import is_traced

__all__ = [
    "HOST_SORT", "host_sort_p", "rounding_zero", "run_chunks", "sort_keys", "sort_keys_host", "sort_keys_plain", "spatial_argsort",
    "spatial_argsort_plain", "use_host_sort",
]


# ---------------------------------------------------------------------------------- sorting
def _numpy_sort(keys: np.ndarray) -> tuple[np.ndarray]:
    return (np.sort(keys, axis=-1),)


def _host_sort_lowering(ctx, keys):
    # XLA hands the callback its operand as a NumPy array and takes NumPy results: nothing in the
    # callback calls into JAX. ``jax.pure_callback`` device_puts its arguments first, a transfer
    # that needs a free thread of XLA's CPU pool, and two chunks in flight on 2 cores deadlocked
    # with both pool threads waiting in its callbacks (docs/fisher.md)
    out, _, _ = mlir.emit_python_callback(
        ctx, _numpy_sort, None, [keys], ctx.avals_in, ctx.avals_out, has_side_effect=False, returns_token=False
    )
    return out


def _host_sort_batch(args, dims):
    (keys,), (dim,) = args, dims
    return host_sort_p.bind(jnp.moveaxis(keys, dim, 0)), 0  # the sorted (last) axis stays last


#: Ascending sort along the last axis of an unsigned-integer array, by NumPy on the host (CPU
#: lowering) or by ``jnp.sort`` (every other backend). Integer keys: no derivative.
host_sort_p = Primitive("raem_host_sort")
host_sort_p.def_abstract_eval(lambda keys: keys)
host_sort_p.def_impl(jax.jit(lambda keys: host_sort_p.bind(keys)))  # eagerly: compiled once per shape
mlir.register_lowering(host_sort_p, _host_sort_lowering, platform="cpu", cacheable=False)
mlir.register_lowering(host_sort_p, mlir.lower_fun(lambda keys: jnp.sort(keys, axis=-1), multiple_results=False))
batching.primitive_batchers[host_sort_p] = _host_sort_batch


def _host_sort_setting(value: str) -> bool:
    """``RAEM_HOST_SORT``'s value as a bool: ``1`` (the default) or ``0``."""
    if value not in ("0", "1"):
        raise ValueError(f"RAEM_HOST_SORT must be 1 (the CPU's host sort, the default) or 0 (the plain sort), got {value!r}")
    return value == "1"


#: Whether :func:`sort_keys` takes the host sort on the CPU backend (``RAEM_HOST_SORT``, read at import).
HOST_SORT = _host_sort_setting(os.environ.get("RAEM_HOST_SORT", "1"))


def use_host_sort(on: bool) -> None:
    """Set :data:`HOST_SORT` for what this process traces from now on (``RAEM_HOST_SORT`` at run time).

    For a process that has traced nothing yet, such as a fresh sweep worker: a function traced
    earlier keeps the sort it was traced with (either gives the same results).
    """
    global HOST_SORT
    HOST_SORT = bool(on)


def sort_keys_plain(keys):
    """The plain ascending sort, ``jnp.sort``."""
    return jnp.sort(keys)


def sort_keys_host(keys):
    """The fast path: on the CPU backend NumPy's vectorized sort through a host callback (faster than
    XLA's comparator sort, ``docs/benchmarks.md``); on every other backend :func:`sort_keys_plain`."""
    return jax.lax.platform_dependent(keys, cpu=host_sort_p.bind, default=sort_keys_plain)


def sort_keys(keys):
    """Ascending sort of one unsigned-integer key array (the renderer's only sort primitive).

    :func:`sort_keys_host` where :data:`HOST_SORT` (the default), else :func:`sort_keys_plain`.
    Equal keys are identical, so both give the same result. The choice is made when a function is
    traced: set ``RAEM_HOST_SORT`` before the process compiles anything.
    """
    return sort_keys_host(keys) if HOST_SORT else sort_keys_plain(keys)


def spatial_argsort_plain(codes):
    """The plain permutation sorting ``codes``, ``jnp.argsort`` (int32)."""
    return jnp.argsort(codes).astype(jnp.int32)


def spatial_argsort(codes):
    """A permutation sorting ``codes`` (int32): NumPy's when eager on CPU, else :func:`spatial_argsort_plain`.

    Callers use the order only for speed (risk's pruned search), never for the result.
    """
    if not is_traced(codes) and jax.default_backend() == "cpu":
        return jax.device_put(_numpy_argsort(np.asarray(codes)))
    return spatial_argsort_plain(codes)


def _numpy_argsort(codes: np.ndarray) -> np.ndarray:
    """The stable argsort (int32) of 32-bit ``codes``, as one NumPy sort of 64-bit (code, position) keys.

    NumPy sorts plain integers with its vectorized sort, in place of an argsort (the timings:
    ``docs/benchmarks.md``, "Risk"); the position in the low 32 bits breaks ties by index, as
    ``jnp.argsort`` does.
    """
    key = codes.astype(np.uint64) << np.uint64(32)
    key |= np.arange(codes.shape[0], dtype=np.uint32)
    key.sort()
    return key.astype(np.uint32).view(np.int32)


# ---------------------------------------------------------------------------------- concurrency
def run_chunks(call: Callable[[int], object], n: int, workers: int, *, traced: bool = False) -> list:
    """``[call(0), ..., call(n - 1)]``, from ``workers`` host threads at once when that can help.

    One traversal keeps the CPU backend's cores only partly busy, and chunks in flight from two
    threads fill the gaps. The plain version (one thread, or traced arguments: tracing is per
    thread) calls one after the other. Results do not depend on ``workers``. XLA's CPU client runs
    the computations' host callbacks one at a time on its pool threads; :func:`sort_keys`'s
    callback needs nothing from that pool, so any number of computations may be in flight.
    """
    if traced or workers == 1 or n <= 1:
        return [call(k) for k in range(n)]
    # JAX compiles a function once even when threads call it together for the first time
    with concurrent.futures.ThreadPoolExecutor(max_workers=int(workers)) as pool:
        return list(pool.map(lambda k: jax.block_until_ready(call(k)), range(n)))


# ---------------------------------------------------------------------------------- rounding
#: Whether :func:`rounding_zero` pins the rounding of products (the plain version is 0).
PIN_ROUNDING = True


def rounding_zero(x, *, pin: bool | None = None):
    """A 0 to add to every product that feeds a sum, so that each is rounded on its own.

    XLA contracts ``a * b + c`` into a fused multiply-add wherever the two land in one fusion, so
    the last bit of a sum depends on fusion decisions; ``a * b + zero`` with a ``zero`` the compiler
    cannot see is 0 is rounded as NumPy would, in every code path (risk's pruned search and brute
    force then agree bit for bit). Pinned: taken from the data ``x`` (finite by validation);
    plain (``pin=False``): the constant 0, which agrees to rounding.
    """
    pin = PIN_ROUNDING if pin is None else pin
    if not pin:
        return jnp.zeros((), x.dtype)
    if x.size == 0:
        return jnp.zeros((), x.dtype)
    return jnp.minimum(jnp.abs(x.reshape(-1)[0]), 0)
