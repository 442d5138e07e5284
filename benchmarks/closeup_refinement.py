"""A far view, then a close one: does the critical waypoint's risk estimate follow the close view?

    PYOPENGL_PLATFORM=egl .venv/bin/python benchmarks/closeup_refinement.py [--scenes all] [--size 128]
        [--far 3.2] [--near 0.7] [--rules off,naive,supersede]

For every scene (``all``: the procedural suite) it takes the critical waypoint (lowest clearance
``surface_distance(scene, scene.path)``) and the obstacle point nearest it, captures a first view
from ``--far`` meters of that point and a close one from ``--near`` meters (:func:`closeup_cameras`),
maps the far view with the defaults of :class:`~raem_jax.mapping.MappingConfig` and the scene's floor
height, then adds the close view under each refinement rule (``MappingConfig.refine``; the first
view never refines, so the rules share its fit). Per rule it prints the waypoint's W2 (its
AV@R-closest obstacle Gaussian's ``N(mu, sigma^2)`` against the truth ``N(d_hat, 1e-3^2)``), that
Gaussian's sigma, the Gaussians the close view superseded and added, and the far view's PSNR and
depth L1 after the close view's fit (what superseding did to the surfaces the close view does not
show); and, once, the same after the far view alone and the close view's pixel footprint
``D / f`` at the obstacle point's pixel (``D`` the depth observed there; the test takes the
point's own depth, the same unless the pixel sees past the obstacle's edge). ``tests/test_mapping.py`` runs the same views.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import trimesh

from raem_jax import Frame, look_at, metrics, risk
from raem_jax.groundtruth import RGBDRenderer, free_space, surface_distance
from raem_jax.mapping import Mapper, MappingConfig, view_quality
from raem_jax.scenes import procedural, suite
from raem_jax.scenes._geometry import first_hits

#: Horizontal directions tried for each camera, degrees from the obstacle point -> waypoint direction.
ANGLES = (0, 15, -15, 30, -30, 45, -45, 60, -60, 75, -75, 90, -90, 110, -110, 130, -130, 150, -150, 180)


def closeup_cameras(scene, *, far: float = 3.2, near: float = 0.7, size: int = 128):
    """The critical waypoint ``k``, the obstacle point ``q`` nearest it, and the far and close cameras.

    Each camera stands ``far`` (``near``) meters from ``q``, looking at it, in free space (0.15 m /
    0.1 m from every surface) with ``q`` the first surface its central ray meets: the first pose
    that qualifies among horizontal directions ``ANGLES`` from the direction ``q -> p_k`` and eye
    heights (far: 1.5, 1.2, 1.8, 0.9 m; close: 0.3, 0.5, 0.15, 0, -0.15 m from ``q``'s, then 1 m).
    Raises ``ValueError`` when none does.
    """
    d_hat = surface_distance(scene, scene.path)
    k = int(np.argmin(d_hat))
    p = scene.path[k]
    q = trimesh.proximity.closest_point(scene.obstacle_mesh(), p[None])[0][0]
    h = np.array([p[0] - q[0], p[1] - q[1], 0.0])
    h = h / np.linalg.norm(h) if np.linalg.norm(h) > 1e-3 else np.array([1.0, 0.0, 0.0])
    cams = {}
    for name, dist, heights, clearance in (
        ("far", far, (1.5, 1.2, 1.8, 0.9), 0.15),
        ("close", near, tuple(q[2] + dz for dz in (0.3, 0.5, 0.15, 0.0, -0.15)) + (1.0,), 0.1),
    ):
        for angle in np.deg2rad(ANGLES):
            c, s = np.cos(angle), np.sin(angle)
            direction = np.array([c * h[0] - s * h[1], s * h[0] + c * h[1], 0.0])
            for z in heights:
                eye = q + np.sqrt(max(dist**2 - (z - q[2]) ** 2, 0.01)) * direction
                eye[2] = z
                t, _ = first_hits(scene.mesh, eye[None], (q - eye)[None])
                if free_space(scene, eye[None], clearance)[0] and t[0] > 0.97:
                    cams[name] = look_at(eye, q, width=size, height=size)
                    break
            if name in cams:
                break
        if name not in cams:
            raise ValueError(f"closeup_cameras: no {name} view of {scene.name!r}'s obstacle point {np.round(q, 2)}")
    return k, q, cams["far"], cams["close"]


def waypoint_w2(g, scene, k: int) -> tuple[float, float]:
    """W2 of waypoint ``k`` (its AV@R-closest obstacle Gaussian against ``N(d_hat, 1e-3^2)``) and that Gaussian's sigma."""
    obstacles = risk.obstacle_mask(g, scene.floor_height)
    mu, sigma = metrics.closest_distance(scene.path, g, 0.1, obstacle_mask=obstacles)
    per, _, _ = metrics.path_w2(mu, sigma, surface_distance(scene, scene.path), 1e-3)
    return float(per[k]), float(sigma[k])


def run_scene(name: str, *, size: int, far: float, near: float, rules: list[str], workdir: Path) -> dict:
    """One scene's numbers: the far view's, then each rule's after the close view."""
    scene = procedural(name)
    k, q, far_cam, close_cam = closeup_cameras(scene, far=far, near=near, size=size)
    with RGBDRenderer(scene) as gt:
        frames = [Frame(*gt.render(c), c) for c in (far_cam, close_cam)]
    mapper = Mapper(MappingConfig(), seed=0, floor_height=scene.floor_height)
    t = time.perf_counter()
    mapper.add_frame(frames[0])
    far_s = time.perf_counter() - t
    state = workdir / f"{name}.npz"
    mapper.save(state)
    uv, _ = close_cam.project(jnp.asarray(q))
    u, v = (int(x) for x in np.floor(np.asarray(uv)))
    row = {"scene": name, "k": k, "d_hat": float(surface_distance(scene, scene.path)[k]), "far_s": far_s,
           "footprint": float(frames[1].depth[v, u]) / float(close_cam.fx), "far": waypoint_w2(mapper.gaussians, scene, k),
           "far_view": view_quality(mapper.gaussians, frames[0])}
    for rule in rules:
        m = Mapper.restore(state)
        m.config = dataclasses.replace(m.config, refine=rule)
        step = m.add_frame(frames[1])
        row[rule] = (*waypoint_w2(m.gaussians, scene, k), step.superseded, step.added, view_quality(m.gaussians, frames[0]), step.wall_s)
    return row


def main() -> None:
    from common import machine  # the benchmarks' helpers, on the path when run as a script

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="all")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--far", type=float, default=3.2)
    ap.add_argument("--near", type=float, default=0.7)
    ap.add_argument("--rules", default="off,naive,supersede")
    args = ap.parse_args()
    names = suite() if args.scenes == "all" else args.scenes.split(",")
    rules = args.rules.split(",")
    print(f"# closeup_refinement: {machine()}; {args.size} x {args.size}, far {args.far} m, close {args.near} m")
    head = "| scene | k | d_hat m | close footprint cm | far: W2 / sigma cm |"
    head += "".join(f" {r}: W2 / sigma cm |" for r in rules)
    head += "".join(f" {r}: superseded / added |" for r in rules)
    head += " far view PSNR dB / depth L1 cm: after far |" + "".join(f" {r} |" for r in rules) + " close fit s |"
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            row = run_scene(name, size=args.size, far=args.far, near=args.near, rules=rules, workdir=Path(tmp))
            cm = lambda pair: f"{100 * pair[0]:.2f} / {100 * pair[1]:.2f}"  # noqa: E731
            quality = lambda q: f"{q.psnr:.2f} / {100 * q.depth_l1:.2f}"  # noqa: E731
            line = f"| {name} | {row['k']} | {row['d_hat']:.3f} | {100 * row['footprint']:.2f} | {cm(row['far'])} |"
            line += "".join(f" {cm(row[r][:2])} |" for r in rules)
            line += "".join(f" {row[r][2]} / {row[r][3]} |" for r in rules)
            line += f" {quality(row['far_view'])} |" + "".join(f" {quality(row[r][4])} |" for r in rules)
            line += " " + " / ".join(f"{row[r][5]:.1f}" for r in rules) + " |"
            print(line, flush=True)


if __name__ == "__main__":
    main()
