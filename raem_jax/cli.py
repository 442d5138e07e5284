"""The ``raem`` command line (argparse with subcommands; later stages add ``run``, ``sweep``, ``report``).

``raem demo`` runs the risk assessment (SPEC 6, 7) on a small built-in scene and prints one row per
waypoint: alpha_k (m), the index of the AV@R-closest obstacle Gaussian, the RaEM masking radius
r_mask(k) and the number of obstacle Gaussians inside that ball.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np

from .gaussians import Gaussians
from .risk import environment_mask, masking_radius, obstacle_mask, path_risk

__all__ = ["main", "demo_scene"]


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


def _demo(args: argparse.Namespace) -> int:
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


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="raem", description="Risk-aware active view acquisition (RaEM + FisherRF) on Gaussian maps.")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="risk assessment on a small built-in example (per-waypoint table)")
    demo.add_argument("--eps", type=float, default=0.1, help="AV@R confidence level in (0, 1) (default 0.1)")
    demo.add_argument("--beta1", type=float, default=0.2, help="masking radius scale beta_1 (default 0.2)")
    demo.add_argument("--beta2", type=float, default=1.0, help="masking radius decay beta_2 (default 1.0)")
    demo.add_argument("--seed", type=int, default=0, help="seed of the built-in scene (default 0)")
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
