"""Observed space as a voxel grid or as direct tests against the captured depth maps: cost and agreement.

    .venv/bin/python benchmarks/bench_unseen.py [--n 50000] [--candidates 250] [--views 4] [--voxels 0.2,0.1,0.05] [--rays 32]

The renderer benchmark's N = 5e4 synthetic volume, 256 x 256 candidates (``bench_fisher.py``'s), a
20-waypoint path through the volume, ``--views`` captured views whose depth images are the map's
rendered surface. For each voxel size it times :func:`raem_jax.unseen.coverage_scores` with
``method="grid"`` and ``method="direct"`` on the same candidates after compilation (best of 2) and
reports how far the grid's scores are from the direct ones (max and mean absolute difference,
Spearman rank correlation, whether both pick the same best candidate).
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from scipy.stats import spearmanr

from bench_fisher import candidates
from common import synthetic_volume
from raem_jax import unseen
from raem_jax.camera import look_at, stack_cameras
from raem_jax.rendering import pair_capacity, render


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50_000)
    ap.add_argument("--candidates", type=int, default=250)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--voxels", default="0.2,0.1,0.05")
    ap.add_argument("--rays", type=int, default=32)
    ap.add_argument("--radius", type=float, default=unseen.RADIUS)
    args = ap.parse_args()

    g = synthetic_volume(args.n)
    path = np.linspace([-1.0, -0.5, 3.0], [1.0, 0.5, 4.0], 20)
    views = [look_at(eye, [0.0, 0.0, 3.5], (0.0, -1.0, 0.0), width=256, height=256, fov_deg=90.0) for eye in np.linspace([-1.2, -1.0, 0.0], [1.2, 1.0, 0.5], args.views)]
    depths = []
    for v in views:
        out = render(g, v, pair_capacity=pair_capacity(g, v))
        depths.append(np.where(out.silhouette >= 0.5, out.depth / np.maximum(out.silhouette, 1e-6), 0.0))
    depths = np.stack(depths)
    cands = stack_cameras(candidates(args.candidates))
    cap = pair_capacity(g, cands)
    print(f"N = {args.n}, {args.candidates} candidates 256 x 256, {args.views} captured views, radius {args.radius} m, {args.rays}^2 rays, {jax.devices()[0].platform}")
    print("| voxel (m) | grid voxels | grid: build + score (s) | direct: score (s) | max abs diff | mean abs diff | Spearman | same best |")
    print("|---|---|---|---|---|---|---|---|")
    for voxel in [float(v) for v in args.voxels.split(",")]:
        res = {}
        for method in ("grid", "direct"):
            run = lambda: unseen.coverage_scores(g, cands, path, views, depths, radius=args.radius, voxel=voxel, rays=args.rays, method=method, pair_capacity=cap)  # noqa: E731
            jax.block_until_ready(run())
            best = np.inf
            for _ in range(2):
                t = time.perf_counter()
                out = np.asarray(jax.block_until_ready(run()))
                best = min(best, time.perf_counter() - t)
            res[method] = (best, out)
        grid = unseen.unseen_grid(path, views, depths, radius=args.radius, voxel=voxel)
        (tg, sg), (td, sd) = res["grid"], res["direct"]
        diff = np.abs(sg - sd)
        rho = spearmanr(sg, sd).statistic
        print(f"| {voxel:g} | {grid.near.size:,} | {tg:.2f} | {td:.2f} | {diff.max():.4f} | {diff.mean():.4f} | {rho:.4f} | {int(np.argmax(sg)) == int(np.argmax(sd))} |")


if __name__ == "__main__":
    main()
