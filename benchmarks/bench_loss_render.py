"""The mapping loss's render: its gradient with and without the silhouette, and where a fit's time goes.

    .venv/bin/python benchmarks/bench_loss_render.py [--size 128] [--views 4] [--repeats 5] [--profile-views 11]

First, on a map unprojected from ``--views`` views of the ``default`` scene (no fitting), the
value and gradient of a 4-view L1 loss composited with the silhouette (as ``render`` does) and
without it (as ``rendering.render_rgbd`` does), best of ``--repeats`` alternating, and whether both
agree bitwise. Then (``--profile-views 0`` skips it) a :class:`~raem_jax.mapping.Mapper` fits
``--profile-views`` views with the default config and prints each view's wall time, Gaussians,
capacity and pair table, and its seconds of XLA compiling (``jax.monitoring`` events).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import monitoring

from bench_mapping import capture
from common import machine
from raem_jax.mapping import Mapper, MappingConfig, View
from raem_jax.rendering import bin_tiles, composite, pair_capacity, project
from raem_jax.scenes import procedural


def loss_gradient(window: View, cap: int, size: int, silhouette: bool):
    """The jit-compiled value and gradient of the window's color + 0.5 depth L1 loss."""

    def loss(g):
        def one(v):
            proj = project(g, v.camera)
            bins = bin_tiles(proj, size, size, cap)
            feats = [g.rgb, proj.depth[:, None]] + ([jnp.ones_like(proj.depth)[:, None]] if silhouette else [])
            img = composite(proj, jnp.concatenate(feats, -1), bins, size, size)
            return jnp.sum(jnp.abs(img[..., :3] - v.rgb)) + 0.5 * jnp.sum(v.valid * jnp.abs(img[..., 3] - v.depth))

        return jnp.sum(jax.lax.map(one, window))

    return jax.jit(jax.value_and_grad(loss))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--profile-views", type=int, default=11)
    args = ap.parse_args()
    print(f"# bench_loss_render: {machine()}")
    scene = procedural("default")
    frames = capture(scene, max(args.views, args.profile_views), 0, args.size)
    m = Mapper(dataclasses.replace(MappingConfig(), iterations=0), seed=0)
    for f in frames[: args.views]:
        m.add_frame(f)
    g = m.gaussians
    win = jax.tree.map(lambda *x: jnp.stack(x), *m._views[-4:])  # the 4 views stacked, mapped over
    cap = pair_capacity(g, win.camera, headroom=1.5)
    fns = {s: loss_gradient(win, cap, args.size, s) for s in (True, False)}
    outs = {s: jax.block_until_ready(f(g)) for s, f in fns.items()}
    same = float(outs[True][0]) == float(outs[False][0]) and all(
        np.array_equal(a, b) for a, b in zip(jax.tree.leaves(outs[True][1]), jax.tree.leaves(outs[False][1]))
    )
    best = dict.fromkeys(fns, np.inf)
    for _ in range(args.repeats):
        for s, f in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(f(g))
            best[s] = min(best[s], time.perf_counter() - t)
    n = int(np.asarray(g.active_bool).sum())
    print(f"{n} Gaussians, {args.size} x {args.size}, 4 views: loss gradient with the silhouette {best[True] * 1e3:.1f} ms, "
          f"without {best[False] * 1e3:.1f} ms; bitwise equal: {same}")
    if not args.profile_views:
        return
    compile_s = collections.Counter()
    monitoring.register_event_duration_secs_listener(lambda event, duration, **kw: compile_s.update({event: duration}))
    mapper = Mapper(MappingConfig(), seed=0)
    t0 = time.perf_counter()
    print("| view | wall s | Gaussians | capacity | pair table | XLA compile s |")
    print("|---|---|---|---|---|---|")
    for f in frames[: args.profile_views]:
        before, t = compile_s["/jax/core/compile/backend_compile_duration"], time.perf_counter()
        step = mapper.add_frame(f)
        compiled = compile_s["/jax/core/compile/backend_compile_duration"] - before
        print(f"| {step.view} | {time.perf_counter() - t:.1f} | {step.num_gaussians} | {step.capacity} | {step.pair_capacity} | {compiled:.1f} |", flush=True)
    print(f"total {time.perf_counter() - t0:.1f} s, of it XLA compiling {compile_s['/jax/core/compile/backend_compile_duration']:.1f} s")


if __name__ == "__main__":
    main()
