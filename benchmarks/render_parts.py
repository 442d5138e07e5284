"""Where one view's render and gradient go on a saved map: the depth sort, the binning, the forward pass, value and gradient.

    .venv/bin/python benchmarks/render_parts.py STATE.mapper [--repeats 3]

``STATE.mapper`` is a run's saved mapper (``state/step_NNN.mapper`` of a run directory, e.g. the
last step of a ``paper.toml`` run); the view is its last captured frame, the pair capacity the one
that renders it completely. Each part is compiled first, then timed (best of ``--repeats``); the
gradient is that of an L1 colour loss against the frame, through the renderer's custom VJP.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from common import best_time, machine
from raem_jax.mapping import Mapper
from raem_jax.rendering import bin_tiles, depth_order, pair_capacity, project, render
from raem_jax.rendering._binning import FINE_TILE


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("state", help="a saved mapper (state/step_NNN.mapper of a run directory)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    mapper = Mapper.restore(args.state)
    g, frame = mapper.gaussians, mapper.frames[-1]
    cam = frame.camera
    cap = pair_capacity(g, cam)
    rgb = jnp.asarray(np.asarray(frame.rgb, np.float32) / (255.0 if frame.rgb.dtype == np.uint8 else 1.0))
    proj = jax.jit(lambda g: project(g, cam))(g)
    parts = {
        "depth sort (depth_order)": (jax.jit(lambda p: depth_order(p.depth, p.valid)), proj),
        "binning, sort included (bin_tiles)": (jax.jit(lambda p: bin_tiles(p, cam.width, cam.height, cap, tile=FINE_TILE).gaussian), proj),
        "forward render (render)": (jax.jit(lambda g: render(g, cam, pair_capacity=cap).rgb), g),
        "value and gradient of an L1 loss": (jax.jit(jax.grad(lambda g: jnp.abs(render(g, cam, pair_capacity=cap).rgb - rgb).sum())), g),
    }
    print(f"# {machine()}")
    print(f"# {args.state}: {int(g.active_bool.sum())} Gaussians in {g.capacity} slots, {cam.width} x {cam.height}, pair capacity {cap}")
    print("| part | ms |\n|---|---|")
    for name, (fn, x) in parts.items():
        jax.block_until_ready(fn(x))  # compile
        print(f"| {name} | {1e3 * best_time(fn, x, repeats=args.repeats):.1f} |", flush=True)


if __name__ == "__main__":
    main()
