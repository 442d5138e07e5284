"""The traversals' blocks of tiles (``rendering._traversal.block_pixels``): time against the slot-pixel work they do.

    .venv/bin/python benchmarks/bench_blocks.py [--state STATE.mapper ...] [--sizes 8192 auto 2048 1024] [--rounds 5]

The traversals sort tiles by list length and run each block of tiles until its last pixel ends, so
a block computes every slot for all its pixels, ended or not. A size is a fixed number of pixels per
block or ``auto``, the renderer's rule (``block_pixels``: about ``BLOCKS`` blocks per image, at least
``BLOCK_PIXELS`` pixels each). For each size this prints the slot-pixel evaluations of the forward
pass as a multiple of the per-pixel minimum (every pixel stopped where its own list or
transmittance ended), and the time of a forward render and of an L1 colour loss's value and
gradient. Every size is compiled first (the rule is read when a function is traced: the caches are
cleared and each size compiled ahead of time), then the sizes run in turn, ``--rounds`` times, best
of them: a ratio against the first size within one process. Maps: the 256 x 256 surface map of
``common.surface_map`` and, with ``--state``, the last 4 captured views of each run's saved mapper.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import raem_jax.rendering._traversal as traversal
from common import machine, surface_map
from raem_jax.mapping import Mapper
from raem_jax.rendering import bin_tiles, forward_traversal, pair_capacity, project, render, render_rgbd


def list_ends(g, cam) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's end slot (t, q) and each tile's list length (t,) in one view's forward pass (no block size changes them)."""
    proj = project(g, cam)
    bins = bin_tiles(proj, cam.width, cam.height, pair_capacity(g, cam))
    _, trav, _ = forward_traversal(proj, jnp.concatenate([g.rgb, proj.depth[:, None]], 1), bins)
    return np.asarray(trav.end), np.asarray(trav.length)


def block_work(end: np.ndarray, length: np.ndarray) -> float:
    """Slot-pixel evaluations of the forward pass's blocks (the rule as set now) over the per-pixel minimum."""
    n_tiles, q = end.shape
    per_block = max(1, min(n_tiles, traversal.block_pixels(n_tiles * q) // q))
    stop = end.max(1)[np.argsort(-length, kind="stable")]
    chunk = traversal.CHUNK
    work = sum(per_block * q * -(-int(stop[b : b + per_block].max()) // chunk) * chunk for b in range(0, n_tiles, per_block))
    return work / max(int(end.sum()), 1)


def views_of(args):
    g, cam = surface_map()
    yield "surface map (4e5 Gaussians), 256 x 256, 1 view", g, [(cam, None)]
    for state in args.state:
        m = Mapper.restore(state)
        yield f"{state}, last 4 views", m.gaussians, [(f.camera, f.rgb) for f in m.frames[-4:]]


def target_of(cam, rgb):
    if rgb is None:
        return jnp.zeros((cam.height, cam.width, 3))
    return jnp.asarray(np.asarray(rgb, np.float32) / (255.0 if rgb.dtype == np.uint8 else 1.0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--state", nargs="*", default=[], help="runs' saved mappers (state/step_NNN.mapper)")
    ap.add_argument("--sizes", nargs="+", default=["8192", "auto", "2048", "1024"], help="pixels per block, or auto")
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    default = traversal.BLOCK_PIXELS, traversal.BLOCKS

    def set_size(b: str) -> None:
        """``auto``: the renderer's rule; a number: that many pixels per block whatever the image."""
        traversal.BLOCK_PIXELS, traversal.BLOCKS = default if b == "auto" else (int(b), 2**62)

    print(f"# {machine()}")
    for name, g, views in views_of(args):
        fns, work, per_block = {}, {}, {}
        lists = [list_ends(g, cam) for cam, _ in views]
        for b in args.sizes:
            # The renderer's jitted pieces keep their traces across callers: clear them so that this
            # size is traced, and compile ahead of time so that the timed programs stay this size's.
            set_size(b)
            jax.clear_caches()
            fns[b] = []
            for cam, rgb in views:
                cap, tgt = pair_capacity(g, cam), target_of(cam, rgb)
                fwd = jax.jit(lambda g, cam=cam, cap=cap: render(g, cam, pair_capacity=cap).rgb).lower(g).compile()
                vg = jax.jit(jax.value_and_grad(lambda g, cam=cam, cap=cap, tgt=tgt: jnp.abs(render_rgbd(g, cam, pair_capacity=cap)[0] - tgt).sum()))
                fns[b].append((fwd, vg.lower(g).compile()))
            work[b] = np.mean([block_work(end, length) for end, length in lists])
            per_block[b] = traversal.block_pixels(lists[0][0].size)  # the tiles' pixels, as the renderer counts them
        set_size("auto")
        best = {(b, k): np.inf for b in args.sizes for k in range(2)}
        for _ in range(args.rounds):
            for b in args.sizes:
                for k in range(2):
                    t = time.perf_counter()
                    for f in fns[b]:
                        jax.block_until_ready(f[k](g))
                    best[b, k] = min(best[b, k], time.perf_counter() - t)
        first = args.sizes[0]
        print(f"\n## {name}\n")
        print(
            "| block size | pixels per block | forward slot-pixel work / per-pixel minimum | forward [ms] | value and gradient [ms] | forward vs first | gradient vs first |"
        )
        print("|---|---|---|---|---|---|---|")
        for b in args.sizes:
            print(
                f"| {b} | {per_block[b]} | {work[b]:.2f}x | {1e3 * best[b, 0]:.1f} | {1e3 * best[b, 1]:.1f} | {best[first, 0] / best[b, 0]:.2f}x | {best[first, 1] / best[b, 1]:.2f}x |",
                flush=True,
            )


if __name__ == "__main__":
    main()
