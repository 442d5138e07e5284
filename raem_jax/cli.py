"""The ``raem`` command line (argparse with subcommands; later stages add ``run``, ``sweep``, ``report``).

``raem demo`` is the main job on the embedded ``default`` scene, until the staged experiment
(SPEC 9) exists: ground-truth RGB-D views (pyrender), a Gaussian map initialized from them (SPEC 5's
unprojection, not yet fitted), the per-waypoint risk table (SPEC 6, 7: alpha_k, the AV@R-closest
obstacle Gaussian, the masking radius r_mask(k), the obstacle Gaussians in that ball; SPEC 9: the
exact clearance d_hat_k and W2), and the next-best view among candidates by FisherRF and
RaEM-FisherRF (SPEC 8). ``--out DIR`` writes the frames, the map (PLY) and the results (JSON).
``raem demo --toy`` prints the risk table alone for a few dozen hand-placed Gaussians.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .gaussians import Gaussians
from .risk import environment_mask, masking_radius, obstacle_mask, path_risk

__all__ = ["main", "demo_scene", "scene_demo"]


def demo_scene(seed: int = 0) -> tuple[Gaussians, np.ndarray, float]:
    """A built-in example: (Gaussians, 10 waypoints at 0.3 m height, floor height 0.0).

    A straight 4.5 m path along x, a floor patch (not an obstacle), a wall 1.2 m to the side, a
    box 0.25 m from the path at waypoints 2-3 and a post 0.15 m from waypoint 7; so some
    waypoints are safety-critical (alpha_k < 0.17 m, where the default RaEM mask is non-empty).
    """
    rng = np.random.default_rng(seed)
    waypoints = np.stack([np.linspace(0.0, 4.5, 10), np.zeros(10), np.full(10, 0.3)], axis=1)
    floor = np.stack([rng.uniform(-0.5, 5.0, 12), rng.uniform(-1.0, 1.0, 12), np.zeros(12)], axis=1)
    wall = np.stack([np.linspace(-0.5, 5.0, 12), np.full(12, 1.2), rng.uniform(0.1, 1.5, 12)], axis=1)
    box = np.stack([rng.uniform(0.9, 1.5, 8), rng.uniform(0.12, 0.35, 8), rng.uniform(0.1, 0.5, 8)], axis=1)
    post = np.stack([np.full(6, 3.5), np.full(6, -0.15), np.linspace(0.1, 0.9, 6)], axis=1)
    means = np.concatenate([floor, wall, box, post])
    sigmas = np.concatenate([np.full(12, 0.05), rng.uniform(0.02, 0.06, 12), rng.uniform(0.01, 0.04, 8), np.full(6, 0.02)])
    opacities = np.full(len(means), 0.8)
    return Gaussians.create(means, sigmas, opacities, dtype=np.float32), waypoints.astype(np.float32), 0.0


def _toy_demo(args: argparse.Namespace) -> int:
    g, waypoints, floor = demo_scene(args.seed)
    obstacles = obstacle_mask(g, floor)
    alpha, index = path_risk(waypoints, g.means, g.sigmas, args.eps, obstacle_mask=obstacles)
    radius = masking_radius(alpha, args.beta1, args.beta2)
    masked = np.stack([np.asarray(environment_mask(waypoints[k : k + 1], g.means, radius[k], obstacle_mask=obstacles)) for k in range(len(waypoints))])
    union = np.asarray(environment_mask(waypoints, g.means, radius, obstacle_mask=obstacles))
    print(f"raem demo: {g.capacity} Gaussians ({int(np.sum(obstacles))} obstacles above the floor), {len(waypoints)} waypoints, eps = {args.eps}, beta1 = {args.beta1}, beta2 = {args.beta2}")
    print(f"{'k':>3} {'x':>6} {'y':>6} {'z':>6} {'alpha_k [m]':>12} {'closest':>8} {'r_mask [m]':>11} {'masked':>7}")
    for k, p in enumerate(waypoints):
        a = float(alpha[k])
        print(f"{k:>3} {p[0]:6.2f} {p[1]:6.2f} {p[2]:6.2f} {a:12.4f} {int(index[k]):>8d} {float(radius[k]):11.4f} {int(masked[k].sum()):>7d}")
    print(f"masked environment M(p): {int(union.sum())} of {int(np.sum(obstacles))} obstacle Gaussians")
    return 0


def scene_demo(
    scene_name: str = "default",
    *,
    views: int = 3,
    candidates: int = 32,
    size: int = 128,
    stride: int = 2,
    eps: float = 0.1,
    beta1: float = 0.2,
    beta2: float = 1.0,
    seed: int = 0,
) -> dict:
    """Ground truth, an initial map, the risk table and a next-best-view pick on a procedural scene.

    Returns the scene, the captured frames, the map and a results dict (per-waypoint arrays and
    one entry per policy: chosen candidate, its score, mask size, fallback).
    """
    import jax

    from . import groundtruth, metrics, policies
    from .camera import unstack_cameras
    from .frames import Frame
    from .mapping import unproject
    from .scenes import procedural

    scene = procedural(scene_name)
    cams = groundtruth.sample_candidate_cameras(scene, views + candidates, seed=seed, width=size, height=size)
    all_cams = unstack_cameras(cams)
    captured, cand = all_cams[:views], jax.tree.map(lambda x: x[views:], cams)
    with groundtruth.RGBDRenderer(scene) as gt:
        frames = [Frame(*gt.render(c), c) for c in captured]
    g = unproject(frames[0].rgb, frames[0].depth, captured[0], stride=stride)
    for f in frames[1:]:
        g = g.append(unproject(f.rgb, f.depth, f.camera, stride=stride))

    path = np.asarray(scene.path)
    obstacles = obstacle_mask(g, scene.floor_height)
    alpha, index = path_risk(path, g.means, g.sigmas, eps, obstacle_mask=obstacles)
    radius = masking_radius(alpha, beta1, beta2)
    masked = [int(np.asarray(environment_mask(path[k : k + 1], g.means, radius[k], obstacle_mask=obstacles)).sum()) for k in range(len(path))]
    d_hat = groundtruth.surface_distance(scene, path)
    mu, sigma = metrics.closest_distance(path, g.means, g.sigmas, eps, obstacle_mask=obstacles)
    w2, w2_mean, w2_joint = metrics.path_w2(mu, sigma, d_hat)

    state = policies.train_state(g, captured)
    config = policies.PolicyConfig(eps=eps, beta1=beta1, beta2=beta2, floor_height=scene.floor_height)
    picks = {}
    for name in ("fisherrf", "raem_fisherrf", "random"):
        sel = policies.select(name, g, path, cand, state, jax.random.PRNGKey(seed), config=config)
        picks[name] = {
            "index": sel.index,
            "score": float(sel.scores[sel.index]),
            "mask_size": sel.mask_size,
            "fell_back": sel.fell_back,
            "position": [float(x) for x in np.asarray(all_cams[views + sel.index].position)],
        }
    results = {
        "scene": scene_name,
        "gaussians": g.num_active(),
        "obstacle_gaussians": int(np.asarray(obstacles).sum()),
        "eps": eps,
        "beta1": beta1,
        "beta2": beta2,
        "waypoints": path.tolist(),
        "alpha": np.asarray(alpha, float).tolist(),
        "closest": np.asarray(index).tolist(),
        "r_mask": np.asarray(radius, float).tolist(),
        "masked": masked,
        "d_hat": np.asarray(d_hat, float).tolist(),
        "w2": np.asarray(w2, float).tolist(),
        "w2_mean": float(w2_mean),
        "w2_joint": float(w2_joint),
        "candidates": candidates,
        "policies": picks,
    }
    return {"scene": scene, "frames": frames, "gaussians": g, "results": results}


def _write_outputs(out_dir: str, demo: dict) -> None:
    """Frames, the map as PLY and the results as JSON, into a new directory (written whole or not at all)."""
    from .frames import write_frames
    from .ply import save_ply

    target = Path(out_dir)
    if target.exists() and any(target.iterdir()):
        raise ValueError(f"--out {target}: directory exists and is not empty")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".raem-demo-", dir=target.parent))
    write_frames(tmp / "frames", demo["frames"])
    save_ply(tmp / "map.ply", demo["gaussians"])
    (tmp / "results.json").write_text(json.dumps(demo["results"], indent=1))
    if target.exists():
        target.rmdir()
    os.replace(tmp, target)


def _demo(args: argparse.Namespace) -> int:
    if args.toy:
        return _toy_demo(args)
    demo = scene_demo(
        args.scene, views=args.views, candidates=args.candidates, size=args.size,
        eps=args.eps, beta1=args.beta1, beta2=args.beta2, seed=args.seed,
    )
    r = demo["results"]
    print(
        f"raem demo: scene {r['scene']!r}, map of {r['gaussians']} Gaussians from {args.views} RGB-D views "
        f"({r['obstacle_gaussians']} obstacles above the floor), eps = {r['eps']}, beta1 = {r['beta1']}, beta2 = {r['beta2']}"
    )
    print(f"{'k':>3} {'x':>6} {'y':>6} {'z':>6} {'alpha_k [m]':>12} {'closest':>8} {'r_mask [m]':>11} {'masked':>7} {'d_hat [m]':>10} {'W2 [m]':>8}")
    for k, p in enumerate(r["waypoints"]):
        print(
            f"{k:>3} {p[0]:6.2f} {p[1]:6.2f} {p[2]:6.2f} {r['alpha'][k]:12.4f} {r['closest'][k]:>8d} "
            f"{r['r_mask'][k]:11.4f} {r['masked'][k]:>7d} {r['d_hat'][k]:10.4f} {r['w2'][k]:8.4f}"
        )
    print(f"mean W2 = {r['w2_mean']:.4f} m, joint W2 = {r['w2_joint']:.4f} m")
    print(f"next-best view among {r['candidates']} candidates:")
    for name, pick in r["policies"].items():
        note = " (empty mask: fell back to the unmasked score)" if pick["fell_back"] else ""
        pos = ", ".join(f"{x:.2f}" for x in pick["position"])
        print(f"  {name:<14} candidate {pick['index']:>3} at ({pos}), score {pick['score']:.4g}, mask {pick['mask_size']}{note}")
    if args.out:
        _write_outputs(args.out, demo)
        print(f"wrote {args.out}")
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="raem", description="Risk-aware active view acquisition (RaEM + FisherRF) on Gaussian maps.")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="the main job on the embedded default scene (risk table, next-best view)")
    demo.add_argument("--toy", action="store_true", help="only the risk table, on a few dozen hand-placed Gaussians")
    demo.add_argument("--scene", default="default", help="procedural scene name (default 'default')")
    demo.add_argument("--views", type=int, default=3, help="captured RGB-D views the map starts from (default 3)")
    demo.add_argument("--candidates", type=int, default=32, help="candidate views to score (default 32)")
    demo.add_argument("--size", type=int, default=128, help="image side in pixels (default 128)")
    demo.add_argument("--out", help="write frames, map.ply and results.json into this new directory")
    demo.add_argument("--eps", type=float, default=0.1, help="AV@R confidence level in (0, 1) (default 0.1)")
    demo.add_argument("--beta1", type=float, default=0.2, help="masking radius scale beta_1 (default 0.2)")
    demo.add_argument("--beta2", type=float, default=1.0, help="masking radius decay beta_2 (default 1.0)")
    demo.add_argument("--seed", type=int, default=0, help="seed of the candidate poses / built-in toy scene (default 0)")
    demo.set_defaults(func=_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``raem`` console script."""
    args = _parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as e:
        print(f"raem: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
