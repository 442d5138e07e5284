"""Backend-specific speed and rounding paths, each beside the plain version it stands in for.

The math modules call the named function here and read plainly; a backend that does not need a
trick (a GPU) gets the plain version. Each pair is tested to agree (``tests/test_backend.py``); the
timings that justify them are in ``docs/benchmarks.md``.

=========================  ==================================  ===========================
fast path                  what it does                        plain version
=========================  ==================================  ===========================
:func:`sort_keys`          NumPy sort via a host callback      ``jnp.sort`` (non-CPU)
                           on the CPU backend
:func:`spatial_argsort`    NumPy argsort when eager on CPU     ``jnp.argsort``
:func:`run_chunks`         host threads, ``workers`` at once   one call after the other
                           (at most cores - 1 on the CPU)
:func:`rounding_zero`      a runtime 0 that pins rounding      the constant 0
=========================  ==================================  ===========================

The Fisher diagonal's two strips per view (``raem_jax.fisher.batching.strips``) is the one fast
path that needs a camera, so it lives there, beside its plain whole-view version.
"""

from __future__ import annotations

import concurrent.futures
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import is_traced

__all__ = ["cpu_thread_limit", "rounding_zero", "run_chunks", "sort_keys", "sort_keys_plain", "spatial_argsort", "spatial_argsort_plain"]


# ---------------------------------------------------------------------------------- sorting
def _host_sort(keys):
    return jax.pure_callback(
        lambda a: np.sort(np.asarray(a), axis=-1),
        jax.ShapeDtypeStruct(keys.shape, keys.dtype),
        keys,
        vmap_method="broadcast_all",
    )


def sort_keys_plain(keys):
    """The plain ascending sort, ``jnp.sort``."""
    return jnp.sort(keys)


def sort_keys(keys):
    """Ascending sort of one unsigned-integer key array (the renderer's only sort primitive).

    On the CPU backend NumPy's vectorized sort through a host callback (faster than XLA's comparator
    sort, ``docs/benchmarks.md``); on every other backend :func:`sort_keys_plain`. Equal keys are
    identical, so both give the same result.
    """
    return jax.lax.platform_dependent(keys, cpu=_host_sort, default=sort_keys_plain)


def spatial_argsort_plain(codes):
    """The plain permutation sorting ``codes``, ``jnp.argsort`` (int32)."""
    return jnp.argsort(codes).astype(jnp.int32)


def spatial_argsort(codes):
    """A permutation sorting ``codes`` (int32): NumPy's when eager on CPU, else :func:`spatial_argsort_plain`.

    Callers use the order only for speed (risk's pruned search), never for the result.
    """
    if not is_traced(codes) and jax.default_backend() == "cpu":
        return jnp.asarray(np.argsort(np.asarray(codes)).astype(np.int32))
    return spatial_argsort_plain(codes)


# ---------------------------------------------------------------------------------- concurrency
def cpu_thread_limit() -> int:
    """Computations the CPU backend may run at once from host threads: one fewer than its cores.

    XLA's CPU client runs a computation's host callbacks (the renderer's :func:`sort_keys`) on its
    thread pool, one thread per core, and a callback waits for the transfer of its arguments, which
    needs a free pool thread. With as many computations in flight as the pool has threads, every
    thread can be waiting in a callback: a deadlock (seen on 2 cores while scoring 250 candidates
    at 256 x 256). One thread kept free rules it out.
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores - 1)


def run_chunks(call: Callable[[int], object], n: int, workers: int, *, traced: bool = False) -> list:
    """``[call(0), ..., call(n - 1)]``, from ``workers`` host threads at once when that can help.

    One traversal keeps the CPU backend's cores only partly busy, and chunks in flight from two
    threads fill the gaps. On the CPU backend at most :func:`cpu_thread_limit` threads are used
    (so none on 2 cores). The plain version (one thread, or traced arguments: tracing is per
    thread) calls one after the other. Results do not depend on ``workers``.
    """
    if jax.default_backend() == "cpu":
        workers = min(workers, cpu_thread_limit())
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
