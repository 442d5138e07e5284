"""One mapping iteration's gradient: the VJP's reverse unroll, and one program over the window against one call per view.

    .venv/bin/python benchmarks/bench_fit_iteration.py [--size 128] [--views 11] [--unrolls 16,8,4,3,2] [--repeats 6]

On a map unprojected from ``--views`` views of the ``default`` scene (no fitting, so it builds in
seconds), with the pair table the mapper would size for them:

1. the forward render and the value and gradient of one view's color + 0.5 depth L1 loss for every
   reverse-pass unroll in ``--unrolls`` (``rendering.VJP_CHUNK``, set before each compile; every variant
   compiled ahead of time, then timed alternating, best of ``--repeats``), with the gradient's
   largest difference from the first unroll's;
2. the value and gradient of a 4-view window: one program mapping the stacked views (``lax.map``,
   as the fit ran before each view became its own call), the four per-view calls one after the
   other, and the same calls two at a time from host threads (``mapping.window_value_and_grad``,
   what the fit runs), best of ``--repeats`` alternating.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from bench_mapping import capture
from common import machine
from raem_jax import rendering as render_module
from raem_jax.camera import stack_cameras
from raem_jax.mapping import Mapper, MappingConfig, view_terms
from raem_jax.mapping import _fitting as fitting
from raem_jax.rendering import pair_capacity
from raem_jax.scenes import procedural


def alternate(fns: dict, repeats: int) -> dict:
    """Best wall time (ms) of every zero-argument callable, run in turn ``repeats`` times."""
    best = dict.fromkeys(fns, np.inf)
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(fn())
            best[name] = min(best[name], time.perf_counter() - t)
    return {name: 1e3 * b for name, b in best.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--views", type=int, default=11)
    ap.add_argument("--unrolls", default="16,8,4,3,2")
    ap.add_argument("--repeats", type=int, default=6)
    args = ap.parse_args()
    print(f"# bench_fit_iteration: {machine()}")
    frames = capture(procedural("default"), args.views, 0, args.size)
    mapper = Mapper(dataclasses.replace(MappingConfig(), iterations=0), seed=0)
    for f in frames:
        mapper.add_frame(f)
    g, views = mapper.gaussians, mapper._views
    cap = pair_capacity(g, stack_cameras([v.camera for v in views]), headroom=MappingConfig().pair_headroom)
    n = int(np.asarray(g.active_bool).sum())
    print(f"# {n} Gaussians (capacity {g.capacity}), {args.size} x {args.size}, pair table {cap}")

    view = views[-1]

    def loss(g):
        l_rgb, l_depth, _ = view_terms(g, view, cap)
        return l_rgb + 0.5 * l_depth

    default = render_module.VJP_CHUNK
    compiled = {}
    try:
        for unroll in (int(u) for u in args.unrolls.split(",")):
            render_module.VJP_CHUNK = unroll
            jax.clear_caches()  # the VJP reads the unroll when it is traced
            t = time.perf_counter()
            compiled[unroll] = jax.jit(jax.value_and_grad(loss)).lower(g).compile()
            compile_s = time.perf_counter() - t
            print(f"# unroll {unroll}: gradient compiled in {compile_s:.1f} s")
    finally:
        render_module.VJP_CHUNK = default
        jax.clear_caches()
    forward = jax.jit(loss).lower(g).compile()
    grads = {u: jax.tree.leaves(f(g)[1]) for u, f in compiled.items()}
    first = next(iter(grads.values()))
    times = alternate({"forward": lambda: forward(g)} | {u: (lambda f=f: f(g)) for u, f in compiled.items()}, args.repeats)
    print("| reverse unroll (slots per loop iteration) | value and gradient ms | / forward | largest gradient difference from the first |")
    print("|---|---|---|---|")
    for u in compiled:
        diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in zip(grads[u], first))
        print(f"| {u}{' (VJP_CHUNK)' if u == default else ''} | {times[u]:.1f} | {times[u] / times['forward']:.2f} | {diff:.2e} |")
    print(f"forward {times['forward']:.1f} ms")

    window = views[-4:]
    steps = fitting.compiled_steps(MappingConfig(), cap)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *window)

    def window_loss(g):
        def one(v):
            l_rgb, l_depth, _ = view_terms(g, v, cap)
            return l_rgb + 0.5 * l_depth

        return jnp.sum(jax.lax.map(one, stacked))

    mapped = jax.jit(jax.value_and_grad(window_loss))

    variants = {
        "one program, lax.map over the 4 views": lambda: mapped(g),
        "4 per-view calls, one at a time": lambda: fitting.window_value_and_grad(steps, g, window, workers=1),
        "4 per-view calls, 2 in flight (the fit's)": lambda: fitting.window_value_and_grad(steps, g, window),
    }
    outs = {name: jax.block_until_ready(fn()) for name, fn in variants.items()}
    (value, grad), ours = outs["one program, lax.map over the 4 views"], outs["4 per-view calls, 2 in flight (the fit's)"]
    diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(ours.grad)))
    scale = max(float(np.max(np.abs(np.asarray(b)))) for b in jax.tree.leaves(ours.grad))
    print(f"# window loss {float(value):.6g} (one program) against {float(ours.value):.6g} (per view); gradients differ by {diff:.2e} at most (largest entry {scale:.3g})")
    times = alternate(variants, args.repeats)
    print("| a 4-view window's value and gradient | ms |")
    print("|---|---|")
    for name, ms in times.items():
        print(f"| {name} | {ms:.1f} |")


if __name__ == "__main__":
    main()
