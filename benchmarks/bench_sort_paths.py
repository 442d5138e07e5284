"""The renderer's host sort on the CPU backend: scoring candidates with each sort path and chunks in flight.

    .venv/bin/python benchmarks/bench_sort_paths.py [--candidates 250] [--rounds 3]

Scores the Fisher benchmark's candidates (N = 5e4 volume, 256 x 256, chunks of 4) with the sort
through ``jax.pure_callback`` (the former path, one chunk at a time: two in flight could deadlock),
through :data:`raem_jax._backend.host_sort_p` one chunk at a time, and with two chunks in flight;
the variants alternate in one process (``jax.clear_caches()`` between them, best of 2 each), so
the machine's drift touches all alike. Prints each variant's time and whether its scores equal
the first's bitwise.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from bench_fisher import best_time, candidates
from common import machine, peak_rss_mb, synthetic_volume
from raem_jax import fisher
from raem_jax.camera import Camera, stack_cameras
from raem_jax.fisher import _views as views
from raem_jax.rendering import _binning as binning
from raem_jax.rendering import pair_capacity


def pure_callback_sort(keys):
    """The former CPU sort: NumPy through ``jax.pure_callback`` (it device_puts its argument)."""

    def host(k):
        return jax.pure_callback(
            lambda a: np.sort(np.asarray(a), axis=-1), jax.ShapeDtypeStruct(k.shape, k.dtype), k, vmap_method="broadcast_all"
        )

    return jax.lax.platform_dependent(keys, cpu=host, default=jnp.sort)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--candidates", type=int, default=250)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    print(f"# bench_sort_paths: {machine()}")
    g = synthetic_volume(50_000)
    cam = fisher.canonical_camera(Camera(128.0, 128.0, 128.0, 128.0, 256, 256, np.eye(4, dtype=np.float32)), jnp.float32)
    cands = stack_cameras(candidates(args.candidates))
    h_train = fisher.accumulate(g, [cam], chunk=1)
    cap = pair_capacity(g, cands)
    primitive = binning.sort_keys
    variants = [("pure_callback", pure_callback_sort, 1), ("primitive", primitive, 1), ("primitive", primitive, 2)]
    ref = None
    print(f"| round | sort | chunks in flight | score {args.candidates} candidates s | first call s | scores equal |")
    print("|---|---|---|---|---|---|")
    try:
        for r in range(args.rounds):
            for name, sort, workers in variants:
                binning.sort_keys, views.CONCURRENT_CHUNKS = sort, workers
                jax.clear_caches()
                score = lambda: fisher.eig_scores(g, cands, h_train, chunk=4, pair_capacity=cap)  # noqa: E731
                first, best = best_time(score, 2)
                s = np.asarray(score())
                ref = s if ref is None else ref
                print(f"| {r} | {name} | {workers} | {best:.2f} | {first:.1f} | {np.array_equal(s, ref)} |", flush=True)
    finally:
        binning.sort_keys, views.CONCURRENT_CHUNKS = primitive, 2
    print(f"peak RSS {peak_rss_mb():.0f} MB")


if __name__ == "__main__":
    main()
