"""Mapping benchmark (issue 11): fit quality, the cost of one iteration, end-to-end time and memory.

    .venv/bin/python benchmarks/bench_mapping.py [--scenes default,office,corridor] [--sizes 128,256]
        [--views 6,11] [--iterations 60] [--heldout 4] [--repeats 5] [--seed 0] [--aim anchor]
        [--set KEY=VALUE ...]

For every scene and image size it captures ``max(views)`` ground-truth RGB-D views as the
experiment does (candidate poses around the path, in free space: ``sample_candidate_cameras``;
``--aim anchor``, the default, aims them as before the random headings, so the views and the
tables in ``docs/benchmarks.md`` stay comparable; ``--aim random`` takes the experiment's new rule),
fits them one by one with :class:`raem_jax.mapping.Mapper`, and after 6 and 11 views (``--views``)
prints: training-view PSNR, depth L1 and relative depth L1 (``|D - D_obs| / D_obs``) on valid
pixels, held-out-view PSNR and depth L1 on covered pixels (rendered silhouette > 0.5; of the
rendered depth and of the expected depth D / S), their relative depth L1 and their depth L1 on the
surfaces within 2 m of the path (the observed point's distance to the path's polyline, where the
risk is decided), the share of those pixels that are well sampled (a training view saw their
surface within 60 degrees of its normal, ``surface_sampling >= 0.5``) and the PSNR and depth L1
on them alone, the Gaussian count, the mean closest-distance W2 along the path
(`docs/experiment.md`; the mappers get the scene's floor height, so floor splats carry their
label) of the fitted map and of the unfitted one (the same densification, 0 iterations), the
wall time so far (compilation included) and peak RSS. Then, on the final map, one
mapping iteration with a full window (4 views) against 4 forward renders of the same map, best of
``--repeats``, alternating.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
import tomllib

import jax
import jax.numpy as jnp
import numpy as np

from common import machine, peak_rss_mb
from raem_jax import load_config, metrics, risk, sample_candidate_cameras
from raem_jax.camera import stack_cameras, unstack_cameras
from raem_jax.frames import Frame
from raem_jax.groundtruth import RGBDRenderer, surface_distance
from raem_jax.mapping import Mapper, MappingConfig, surface_points, surface_sampling, view_quality
from raem_jax.mapping import _fitting as fitting
from raem_jax.rendering import pair_capacity, render
from raem_jax.scenes import procedural


def capture(scene, n: int, seed: int, size: int, aim: str = "anchor") -> list[Frame]:
    cams = unstack_cameras(sample_candidate_cameras(scene, n, seed=seed, width=size, height=size, aim=aim))
    with RGBDRenderer(scene) as gt:
        return [Frame(*gt.render(c), c) for c in cams]


#: A held-out pixel is well sampled when a training view saw its surface within 60 degrees of the
#: normal (``surface_sampling >= 0.5``): there one-pixel isotropic Gaussians tile the surface.
WELL_SAMPLED = 0.5
#: Surfaces within this distance (m) of the path are where the risk is decided.
NEAR_PATH = 2.0


def path_distance(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance (m) from each point (..., 3) to the path's polyline (its segments between waypoints)."""
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(np.einsum("...sk,sk->...s", points[..., None, :] - a, ab) / np.einsum("sk,sk->s", ab, ab), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(points[..., None, :] - closest, axis=-1).min(-1)


def quality(g, frames: list[Frame], covered_only: bool, training: list[Frame] | None = None, path: np.ndarray | None = None) -> tuple[float, ...]:
    """Means over the frames of PSNR (dB), depth L1 (cm), expected-depth L1 (cm) and relative depth L1 (%) (:func:`view_quality`).

    With ``path``, also the depth L1 (cm) on the pixels whose surface lies within ``NEAR_PATH`` of
    it. With ``training``, also the share of covered pixels that are well sampled (%) and the PSNR
    and depth L1 on those pixels alone.
    """
    rows = []
    for f in frames:
        q = view_quality(g, f, covered_only=covered_only)
        row = [q.psnr, 100.0 * q.depth_l1, 100.0 * q.expected_depth_l1, 100.0 * q.relative_depth_l1]
        if path is not None:
            near = np.nan_to_num(path_distance(surface_points(f), path), nan=np.inf) <= NEAR_PATH
            row.append(100.0 * view_quality(g, f, covered_only=covered_only, where=near).depth_l1)
        if training is not None:
            good = surface_sampling(f, training) >= WELL_SAMPLED
            s = view_quality(g, f, covered_only=covered_only, where=good)
            row += [100.0 * s.color_pixels / max(q.color_pixels, 1), s.psnr, 100.0 * s.depth_l1]
        rows.append(row)
    return tuple(float(x) for x in np.nanmean(np.asarray(rows, np.float64), axis=0))


def w2_mean(g, scene, d_hat) -> float:
    obstacles = risk.obstacle_mask(g, scene.floor_height)
    mu, sigma = metrics.closest_distance(scene.path, g.means, g.sigmas, obstacle_mask=obstacles)
    return float(metrics.path_w2(mu, sigma, d_hat)[1])


def iteration_ratio(mapper: Mapper, repeats: int) -> tuple[float, float, int]:
    """Best times (ms) of one full-window iteration and of as many forward renders, and the window size."""
    cfg, g = mapper.config, mapper.gaussians
    size = cfg.window + 1
    views = mapper._views[-size:]
    cameras = stack_cameras([v.camera for v in views])
    cap = pair_capacity(g, cameras, headroom=cfg.pair_headroom)
    steps = fitting.compiled_steps(cfg, cap)
    state = steps.init(g, fitting.window_value_and_grad(steps, g, views))
    forward = jax.jit(lambda g, c: render(g, c, pair_capacity=cap).rgb)

    def step():  # one iteration as the fit runs it: the views' gradients, then the solver's step
        return steps.step(g, state, fitting.window_value_and_grad(steps, g, views))

    jax.block_until_ready(forward(g, cameras))
    jax.block_until_ready(step())
    tf, ts = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(forward(g, cameras))
        tf.append(time.perf_counter() - t)
        t = time.perf_counter()
        jax.block_until_ready(step())
        ts.append(time.perf_counter() - t)
    return 1e3 * min(ts), 1e3 * min(tf), size


def _value(text: str):
    """A --set value as TOML reads it (numbers, booleans, strings), or the bare word (``refine=off``)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="default,office,corridor")
    ap.add_argument("--sizes", default="128,256")
    ap.add_argument("--views", default="6,11")
    ap.add_argument("--iterations", type=int, default=60)
    ap.add_argument("--heldout", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--aim", default="anchor", help="candidate headings: anchor (as before) or random (sample_candidate_cameras)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a MappingConfig field (repeatable), e.g. --set stride=2 --set refine=off")
    ap.add_argument("--no-ratio", action="store_true", help="skip the iteration / forward-render ratio")
    args = ap.parse_args()
    checkpoints = sorted(int(v) for v in args.views.split(","))
    config = load_config(MappingConfig, {k: _value(v) for k, v in (kv.split("=", 1) for kv in args.set)})
    print(f"# bench_mapping: {machine()}")
    print(f"# {config}; aim={args.aim}")
    print("| scene | size | views | train PSNR | train depth L1 cm | train rel. depth L1 % | held-out PSNR (covered) | held-out depth L1 cm | held-out D/S L1 cm "
          "| held-out rel. depth L1 % | held-out depth L1 within 2 m of the path cm | well sampled % | well-sampled PSNR | well-sampled depth L1 cm "
          "| Gaussians | W2 fitted | W2 unfitted | wall s | peak RSS MB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    ratios = []
    for name in args.scenes.split(","):
        scene = procedural(name)
        d_hat = surface_distance(scene, scene.path)
        for size in (int(s) for s in args.sizes.split(",")):
            frames = capture(scene, checkpoints[-1], args.seed, size, args.aim)
            heldout = capture(scene, args.heldout, args.seed + 1000, size, args.aim)
            fitted = Mapper(dataclasses.replace(config, iterations=args.iterations), seed=args.seed, floor_height=scene.floor_height)
            raw = Mapper(dataclasses.replace(config, iterations=0), seed=args.seed, floor_height=scene.floor_height)
            fit_s = 0.0
            for k, frame in enumerate(frames, start=1):
                t = time.perf_counter()
                fitted.add_frame(frame)
                fit_s += time.perf_counter() - t
                raw.add_frame(frame)
                if k in checkpoints:
                    g = fitted.gaussians
                    tp, tl, _, tr = quality(g, frames[:k], covered_only=False)
                    hp, hl, he, hr, hn, share, sp, sl = quality(g, heldout, covered_only=True, training=frames[:k], path=scene.path)
                    n = int(np.asarray(g.active_bool).sum())
                    print(f"| {name} | {size} | {k} | {tp:.2f} | {tl:.3f} | {tr:.2f} | {hp:.2f} | {hl:.3f} | {he:.3f} | {hr:.2f} | {hn:.3f} | {share:.1f} | {sp:.2f} | {sl:.3f} | {n} | "
                          f"{w2_mean(g, scene, d_hat):.4f} | {w2_mean(raw.gaussians, scene, d_hat):.4f} | {fit_s:.1f} | {peak_rss_mb():.0f} |", flush=True)
            if not args.no_ratio:
                ratios.append((name, size, *iteration_ratio(fitted, args.repeats), int(np.asarray(fitted.gaussians.active_bool).sum())))
    print()
    print("| scene | size | Gaussians | window V | one iteration ms | V forward renders ms | ratio (target <= 4.5) |")
    print("|---|---|---|---|---|---|---|")
    for name, size, it_ms, fwd_ms, v, n in ratios:
        print(f"| {name} | {size} | {n} | {v} | {it_ms:.0f} | {fwd_ms:.0f} | {it_ms / fwd_ms:.2f} |")


if __name__ == "__main__":
    jnp.zeros(())  # initialize the backend before timing
    main()
