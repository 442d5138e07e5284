"""Ground-truth RGB-D throughput: views per second at 256 x 256 (pyrender offscreen EGL).

Usage: python benchmarks/bench_groundtruth.py [--views N] [--scenes default warehouse]

For each scene: the renderer's set-up time (EGL context, mesh upload, depth-offset calibration),
then N views at candidate poses near the path (the protocol's sampler, docs/method.md#candidate-poses), each view one color pass plus
one depth pass at the shifted principal point.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from raem_jax import scenes  # noqa: E402
from raem_jax.camera import unstack_cameras  # noqa: E402
from raem_jax.candidates import sample_candidate_cameras  # noqa: E402
from raem_jax.groundtruth import RGBDRenderer, surface_distance  # noqa: E402


def largest_scene() -> str:
    """The suite scene with the largest extent."""
    return max(scenes.suite(), key=lambda n: scenes.procedural(n).extent)


def bench(name: str, n_views: int, size: int = 256) -> dict:
    scene = scenes.procedural(name)
    cams = unstack_cameras(sample_candidate_cameras(scene, n_views, seed=0, width=size, height=size, aim="anchor"))
    t0 = time.perf_counter()
    renderer = RGBDRenderer(scene)
    setup = time.perf_counter() - t0
    renderer.render(cams[0])  # warm-up: shader compilation, buffer allocation
    t0 = time.perf_counter()
    valid = 0.0
    for cam in cams:
        _, depth = renderer.render(cam)
        valid += float(np.mean(depth > 0))
    dt = time.perf_counter() - t0
    renderer.close()
    t0 = time.perf_counter()
    surface_distance(scene, scene.path)
    dist_ms = 1e3 * (time.perf_counter() - t0)
    return {
        "scene": name,
        "faces": len(scene.mesh.faces),
        "extent": scene.extent,
        "setup_s": setup,
        "views_per_s": n_views / dt,
        "ms_per_view": 1e3 * dt / n_views,
        "valid": valid / n_views,
        "dist_ms": dist_ms,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=50)
    ap.add_argument("--scenes", nargs="*", default=None)
    args = ap.parse_args(argv)
    names = args.scenes or ["default", largest_scene()]
    rows = [bench(n, args.views) for n in names]
    print("| scene | faces | extent (m) | set-up (s) | views/s at 256x256 | ms/view | valid depth | d_hat for 10 waypoints (ms) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['scene']} | {r['faces']} | {r['extent']:.1f} | {r['setup_s']:.2f} | {r['views_per_s']:.1f} | "
              f"{r['ms_per_view']:.1f} | {r['valid']:.2f} | {r['dist_ms']:.1f} |")


if __name__ == "__main__":
    main()
