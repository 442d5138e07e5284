"""Benchmark of risk.path_risk (exact minimum AV@R per waypoint) against a plain NumPy loop.

Waypoints and Gaussian centers uniform in a 20 m cube, sigma uniform in [0.01, 0.1] m, eps = 0.1,
float32. Each case runs in its own subprocess so that its peak RSS is its own; in that process the
JAX call is timed first (first call, compilation included; then the best of ``--repeats`` warm
calls), then a straightforward NumPy loop over waypoints (vectorized over Gaussians), whose indices
are compared with JAX's. For 1e4 x 1e6 the NumPy loop runs over the first 1,000 waypoints and is
extrapolated linearly (``--full-numpy`` runs them all, about 3 minutes on 2 cores).

    .venv/bin/python benchmarks/bench_risk.py            # the table (markdown)
    .venv/bin/python benchmarks/bench_risk.py --cases 10x1e5
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

CASES = ["10x1e5", "1e3x1e6", "1e4x1e6"]


def _parse(case: str) -> tuple[int, int]:
    k, n = case.split("x")
    return int(float(k)), int(float(n))


def _run_case(case: str, repeats: int, full_numpy: bool, seed: int) -> dict:
    import jax
    import numpy as np

    from raem_jax import risk

    k, n = _parse(case)
    rng = np.random.default_rng(seed)
    means = rng.uniform(0, 20, (n, 3)).astype(np.float32)
    sigmas = rng.uniform(0.01, 0.1, n).astype(np.float32)
    waypoints = rng.uniform(0, 20, (k, 3)).astype(np.float32)

    t0 = time.perf_counter()
    alpha, index = jax.block_until_ready(risk.path_risk(waypoints, means, sigmas, 0.1))
    first = time.perf_counter() - t0
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        alpha, index = jax.block_until_ready(risk.path_risk(waypoints, means, sigmas, 0.1))
        warm.append(time.perf_counter() - t0)
    rss_jax = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    kap = np.float32(risk.kappa(np.float32(0.1)))
    ks = kap * sigmas
    k_np = k if (full_numpy or k * n <= 2e9) else min(k, 1000)
    np_index = np.empty(k_np, np.int64)
    t0 = time.perf_counter()
    for a in range(k_np):
        d = means - waypoints[a]
        av = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]) - ks
        np_index[a] = np.argmin(av)
    t_np = (time.perf_counter() - t0) * k / k_np
    best = min(warm)
    return {
        "case": case,
        "K": k,
        "N": n,
        "first_s": first,
        "warm_s": best,
        "pairs_per_s": k * n / best,
        "peak_rss_mb": rss_jax,
        "numpy_s": t_np,
        "numpy_extrapolated": k_np < k,
        "speedup": t_np / best,
        "index_agree": float(np.mean(np_index == np.asarray(index)[:k_np])),
        "device": jax.devices()[0].device_kind,
        "cpus": os.cpu_count(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="*", default=CASES, help="KxN cases (default: %(default)s)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--full-numpy", action="store_true", help="run the NumPy loop over every waypoint")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print JSON lines instead of the table")
    ap.add_argument("--_child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._child:
        print(json.dumps(_run_case(args._child, args.repeats, args.full_numpy, args.seed)))
        return 0
    rows = []
    for case in args.cases:
        cmd = [sys.executable, __file__, "--_child", case, "--repeats", str(args.repeats), "--seed", str(args.seed)]
        if args.full_numpy:
            cmd.append("--full-numpy")
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
        if args.json:
            print(json.dumps(rows[-1]), flush=True)
    if args.json:
        return 0
    print(f"path_risk, float32, eps = 0.1, JAX on {rows[0]['device']}, {rows[0]['cpus']} CPUs (first call includes compilation)")
    print()
    print("| K x N | first call (s) | warm (s) | pairs/s | peak RSS (MB) | NumPy loop (s) | speed-up | same index |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        star = "*" if r["numpy_extrapolated"] else ""
        print(
            f"| {r['case'].replace('x', ' x ')} | {r['first_s']:.2f} | {r['warm_s']:.3f} | {r['pairs_per_s']:.2e} | "
            f"{r['peak_rss_mb']:.0f} | {r['numpy_s']:.2f}{star} | {r['speedup']:.0f}x | {100 * r['index_agree']:.1f} % |"
        )
    if any(r["numpy_extrapolated"] for r in rows):
        print()
        print("\\* NumPy loop timed on the first 1,000 waypoints and extrapolated linearly.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
