"""Where the candidate cameras look: the two heading rules of ``sample_candidate_cameras`` compared.

Usage: python benchmarks/candidate_headings.py [--scenes default office ...] [--n 250] [--seed 3] [--size 64]
       python benchmarks/candidate_headings.py --content [--scenes ...]   (the content rule's defaults)

For each scene, both heading rules (``aim="anchor"``, ``aim="random"``) and both stages' anchors
(stage 1: around the path; stage 2: around the mean of area-uniform samples of the obstacle
surface, standing in for the explored map's center), one table row with:

- ``R``: the circular mean resultant length of the yaw (1: all look one way, 0: uniform), and the
  pitch's standard deviation;
- the look-at points (the first hit of each candidate's central ray): their std in x and y (m);
- per critical waypoint (clearance under 0.17 m; without one, the waypoint of lowest clearance):
  how many candidates see the obstacle point nearest to it, i.e. it projects into the image, in
  front of the camera, and a ray cast to it reaches it;
- the sampling time per call (after one warm-up call that builds the scene's cached structures).

``--content`` measures the content rule of random headings instead: random headings proposed
with the rule off (``min_content=0``), then, for each content depth and minimum share, the share
of proposals kept, the yaw spread of the stage-2 views kept, and how often kept and rejected
proposals see a critical obstacle point. Tables: ``docs/candidates.md``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

from raem_jax import scenes  # noqa: E402
from raem_jax.candidates import content_share, sample_candidate_cameras  # noqa: E402
from raem_jax.groundtruth import surface_distance  # noqa: E402
from raem_jax.scenes import _geometry as geometry  # noqa: E402

STAGE_SCENES = ("default", "office", "corridor", "living_room", "kitchen")
CRITICAL = 0.17  # m: waypoints nearer than this to an obstacle are safety-critical


def critical_points(scene) -> tuple[np.ndarray, np.ndarray]:
    """The critical waypoints' indices and the obstacle point nearest to each, (K,) and (K, 3)."""
    clearance = surface_distance(scene, scene.path)
    k = np.nonzero(clearance < CRITICAL)[0]
    if len(k) == 0:
        k = np.array([int(np.argmin(clearance))])
    nearest, _, _ = trimesh.proximity.closest_point(scene.obstacle_mesh(), scene.path[k])
    return k, np.asarray(nearest, dtype=np.float64)


def map_center(scene) -> np.ndarray:
    """The stage-2 anchor: the mean of 20,000 area-uniform samples of the obstacle surface."""
    samples, _ = trimesh.sample.sample_surface(scene.obstacle_mesh(), 20000, seed=0)
    return np.asarray(samples, dtype=np.float64).mean(0)


def sees(scene, cams, points: np.ndarray) -> np.ndarray:
    """(C, K): camera c sees point k: inside its image, in front of it, and unoccluded (a ray cast to it reaches it)."""
    rot, trans = np.asarray(cams.rotation, np.float64), np.asarray(cams.translation, np.float64)
    pos = np.asarray(cams.position, np.float64)
    fx, fy, cx, cy = (np.asarray(v, np.float64) for v in (cams.fx, cams.fy, cams.cx, cams.cy))
    out = np.zeros((len(pos), len(points)), dtype=bool)
    for k, q in enumerate(points):
        pc = np.einsum("cij,j->ci", rot, q) + trans
        z = np.maximum(pc[:, 2], 1e-12)
        u, v = fx * pc[:, 0] / z + cx, fy * pc[:, 1] / z + cy
        cand = (pc[:, 2] > float(cams.near)) & (u >= 0) & (u < cams.width) & (v >= 0) & (v < cams.height)
        seg = q - pos[cand]
        t, _ = geometry.first_hits(scene.mesh, pos[cand], seg)
        out[cand, k] = t >= 1.0 - 1e-3 / np.linalg.norm(seg, axis=1)  # the first hit is the point itself (1 mm)
    return out


def resultant(yaw: np.ndarray) -> float:
    """Circular mean resultant length of angles (radians)."""
    return float(np.abs(np.mean(np.exp(1j * yaw))))


def heading_rows(name: str, n: int, seed: int, size: int) -> list[str]:
    scene = scenes.procedural(name)
    k, points = critical_points(scene)
    rows = []
    for stage, around in ((1, "path"), (2, map_center(scene))):
        for aim in ("anchor", "random"):
            kw = dict(around=around, seed=seed, width=size, height=size, aim=aim)
            sample_candidate_cameras(scene, 8, **kw)  # warm-up: the scene's cached grids and samples
            t0 = time.perf_counter()
            cams = sample_candidate_cameras(scene, n, **kw)
            dt = time.perf_counter() - t0
            fwd, pos = np.asarray(cams.rotation, np.float64)[:, 2], np.asarray(cams.position, np.float64)
            t, _ = geometry.first_hits(scene.mesh, pos, fwd)
            hit = pos[np.isfinite(t)] + t[np.isfinite(t), None] * fwd[np.isfinite(t)]
            pitch = np.degrees(np.arcsin(np.clip(fwd[:, 2], -1, 1)))
            seen = sees(scene, cams, points).sum(0)
            crit = ", ".join(f"{i}: {s}" for i, s in zip(k, seen))
            rows.append(f"| {name} | {stage} | {aim} | {resultant(np.arctan2(fwd[:, 1], fwd[:, 0])):.2f} | {pitch.std():.1f} | "
                        f"{hit[:, 0].std():.2f} | {hit[:, 1].std():.2f} | {crit} | {dt:.2f} |")
            print(rows[-1], flush=True)
    return rows


def content_rows(names: list[str], n: int, seed: int, size: int) -> list[str]:
    depths, shares = (3.0, 4.0, 5.0), (1 / 16, 1 / 8, 1 / 4)
    per = []  # per scene and stage: (stage, yaw, {depth: share}, sees a critical point)
    for name in names:
        scene = scenes.procedural(name)
        _, points = critical_points(scene)
        for stage, around in ((1, "path"), (2, map_center(scene))):
            cams = sample_candidate_cameras(scene, n, around=around, seed=seed, width=size, height=size, min_content=0.0)
            fwd, pos = np.asarray(cams.rotation, np.float64)[:, 2], np.asarray(cams.position, np.float64)
            share = {d: content_share(scene, pos, fwd, width=size, height=size, content_depth=d) for d in depths}
            per.append((stage, np.arctan2(fwd[:, 1], fwd[:, 0]), share, sees(scene, cams, points).any(1)))
    rows = []
    for d in depths:
        for m in shares:
            keep = [s[d] >= m for _, _, s, _ in per]
            acc = [kp.mean() for kp in keep]
            r2 = [resultant(y[kp]) for (st, y, _, _), kp in zip(per, keep) if st == 2 and kp.any()]
            vis = np.concatenate([v for *_, v in per])
            kept = np.concatenate(keep)
            rej = f"{vis[~kept].mean():.3f}" if (~kept).any() else "-"
            rows.append(f"| {d:.0f} | {m:.4g} | {np.mean(acc):.3f} | {np.min(acc):.2f} | {np.mean(r2):.3f} | {np.max(r2):.3f} | "
                        f"{vis[kept].mean():.3f} | {rej} | {(~kept).sum()} |")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=None, help=f"default: {' '.join(STAGE_SCENES)} (with --content: the whole suite)")
    ap.add_argument("--n", type=int, default=250, help="candidates per call (with --content: proposals per scene and stage)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--size", type=int, default=64, help="image side (px); the field of view is 90 degrees")
    ap.add_argument("--content", action="store_true", help="measure the content rule's depth and share instead")
    args = ap.parse_args()
    print(f"# {platform.machine()}, {os.cpu_count()} cores; n {args.n}, seed {args.seed}, {args.size} x {args.size}\n")
    if args.content:
        names = args.scenes or list(scenes.suite())
        print(f"scenes: {' '.join(names)}\n")
        print("| depth (m) | min share | kept | kept (worst) | stage-2 yaw R | R (worst) | kept see critical | rejected see critical | rejected |")
        print("|---|---|---|---|---|---|---|---|---|")
        print("\n".join(content_rows(names, args.n, args.seed, args.size)))
        return
    print("| scene | stage | aim | yaw R | pitch std (deg) | look-at std x (m) | y (m) | candidates seeing waypoint k's obstacle point | s per call |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.scenes or STAGE_SCENES:
        heading_rows(name, args.n, args.seed, args.size)


if __name__ == "__main__":
    main()
