"""Benchmark of risk.path_risk (exact minimum AV@R per waypoint) against a plain NumPy loop.

Waypoints and Gaussian centers uniform in a 20 m cube, sigma uniform in [0.01, 0.1] m, eps = 0.1,
float32. Each case runs in its own subprocess so that its peak RSS is its own; in that process the
JAX call is timed first (first call, compilation included; then the best of ``--repeats`` warm
calls), then a straightforward NumPy loop over waypoints (vectorized over Gaussians), whose indices
are compared with JAX's. Beyond 2e9 pairs the NumPy loop runs over the first 1e9 / N waypoints
(1,000 for 1e4 x 1e6) and is extrapolated linearly (``--full-numpy`` runs them all).

``--baseline REV`` also times the ``path_risk`` of ``raem_jax/risk.py`` at git revision REV (a
revision where the risk was one module, e.g. f99c2bb) in the same process, its warm calls
interleaved with the current code's, and checks that both give the same alpha and index bit for
bit: a ratio that holds on a loaded machine.

    .venv/bin/python benchmarks/bench_risk.py            # the table (markdown)
    .venv/bin/python benchmarks/bench_risk.py --cases 10x1e5
    .venv/bin/python benchmarks/bench_risk.py --cases 1e3x1e6 1e3x1e7 --baseline f99c2bb
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CASES = ["10x1e5", "1e3x1e6", "1e4x1e6", "1e3x1e7"]


def _parse(case: str) -> tuple[int, int]:
    k, n = case.split("x")
    return int(float(k)), int(float(n))


def _baseline_module(rev: str):
    """``raem_jax/risk.py`` at git revision ``rev``, loaded as a module beside the current package."""
    root = Path(__file__).resolve().parents[1]
    source = subprocess.run(["git", "show", f"{rev}:raem_jax/risk.py"], cwd=root, check=True, capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "baseline_risk.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("raem_jax._baseline_risk", path)  # its relative imports: raem_jax
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run_case(case: str, repeats: int, full_numpy: bool, seed: int, baseline: str | None = None) -> dict:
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
    extra = {}
    if baseline:
        old = _baseline_module(baseline)
        a0, i0 = jax.block_until_ready(old.path_risk(waypoints, means, sigmas, 0.1))
        old_warm, new_warm = [], []
        for _ in range(repeats):
            for f, times in ((old.path_risk, old_warm), (risk.path_risk, new_warm)):
                t0 = time.perf_counter()
                jax.block_until_ready(f(waypoints, means, sigmas, 0.1))
                times.append(time.perf_counter() - t0)
        same = np.array_equal(np.asarray(a0), np.asarray(alpha)) and np.array_equal(np.asarray(i0), np.asarray(index))
        extra = {"baseline": baseline, "baseline_warm_s": min(old_warm), "interleaved_warm_s": min(new_warm), "baseline_bitwise_equal": bool(same)}

    kap = np.float32(risk.kappa(np.float32(0.1)))
    ks = kap * sigmas
    k_np = k if (full_numpy or k * n <= 2e9) else min(k, max(1, 10**9 // n))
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
        **extra,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="*", default=CASES, help="KxN cases (default: %(default)s)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--full-numpy", action="store_true", help="run the NumPy loop over every waypoint")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print JSON lines instead of the table")
    ap.add_argument("--baseline", help="git revision whose raem_jax/risk.py is timed in the same process")
    ap.add_argument("--_child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._child:
        print(json.dumps(_run_case(args._child, args.repeats, args.full_numpy, args.seed, args.baseline)))
        return 0
    rows = []
    for case in args.cases:
        cmd = [sys.executable, __file__, "--_child", case, "--repeats", str(args.repeats), "--seed", str(args.seed)]
        if args.full_numpy:
            cmd.append("--full-numpy")
        if args.baseline:
            cmd += ["--baseline", args.baseline]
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
        print("\\* NumPy loop timed on the first 1e9 / N waypoints and extrapolated linearly.")
    if args.baseline:
        print()
        print(f"| K x N | {args.baseline} warm (s) | this code, interleaved (s) | ratio | same alpha and index |")
        print("|---|---|---|---|---|")
        for r in rows:
            ratio = r["baseline_warm_s"] / r["interleaved_warm_s"]
            same = "yes" if r["baseline_bitwise_equal"] else "NO"
            print(f"| {r['case'].replace('x', ' x ')} | {r['baseline_warm_s']:.3f} | {r['interleaved_warm_s']:.3f} | {ratio:.2f}x | {same} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
