"""What the sweep's persistent compilation cache saves per run (issue 25).

    .venv/bin/python benchmarks/bench_sweep_cache.py [--config experiments/configs/cpu.toml]
        [--iterations 10] [--policy fisherrf] [--sort host|plain] [--out DIR]

Runs one run of ``--config`` three times through ``run_sweep`` (``--jobs 1``), each in a fresh
spawn worker, so that nothing compiled stays in memory between them: without the cache
(``compile_cache=False``), with an empty cache (it is filled), and with that cache warm. The runs
keep the config's image size, views and candidate counts, so they compile what a full run
compiles, but fit ``--iterations`` per view (60 in the cpu protocol) to keep the benchmark short:
the saving is in seconds per run and does not depend on the iterations. Prints one row per mode:
the run's wall time, the cache's entries (and how many the run added) and size, and the saving
against no cache; the three runs
must give the same W2 (the cache reuses what the compiler made).

``--sort plain`` runs the workers with ``RAEM_HOST_SORT=0``: on the CPU the host sort's callback
keeps the large programs out of the cache, the plain sort does not (``raem_jax/_backend.py``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

from common import machine
from raem_jax.sweep import run_sweep


def _folder_size_mb(folder: Path) -> tuple[int, float]:
    files = [f for f in folder.rglob("*") if f.is_file()] if folder.is_dir() else []
    return len(files), sum(f.stat().st_size for f in files) / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="experiments/configs/cpu.toml")
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--policy", default="fisherrf")
    parser.add_argument("--sort", choices=("host", "plain"), default="host",
                        help="the workers' sort on the CPU: the host-sort fast path (default) or the plain sort (RAEM_HOST_SORT=0)")
    parser.add_argument("--out", help="working folder (default: a temporary one)")
    args = parser.parse_args()
    os.environ["RAEM_HOST_SORT"] = "1" if args.sort == "host" else "0"  # the workers' sort; run_sweep's host_sort sets it too
    root = Path(args.out or tempfile.mkdtemp(prefix="bench_sweep_cache_"))
    root.mkdir(parents=True, exist_ok=True)
    sweep = root / "one.toml"
    sweep.write_text(f'base = "{Path(args.config).resolve()}"\n[set]\n"mapping.iterations" = {args.iterations}\n'
                     f'[grid]\n"policy.name" = ["{args.policy}"]\n')  # fmt: skip
    cache = root / "cache"
    print(f"machine: {machine()}; load average before: {os.getloadavg()[0]:.2f}")
    print(f"one run of {args.config} with {args.iterations} mapping iterations per view, policy {args.policy}, {args.sort} sort")
    print(f"{'mode':<12} {'run wall [s]':>12} {'W2 mean':>9} {'entries':>8} {'new':>5} {'cache [MB]':>10} {'saved [s]':>10}")
    base, before = None, 0
    w2 = set()
    for mode, setting in (("no cache", False), ("cold cache", cache), ("warm cache", cache)):
        (row,) = run_sweep(sweep, root / mode.replace(" ", "_"), jobs=1, compile_cache=setting, host_sort=args.sort == "host")
        if row["status"] != "ok":
            raise SystemExit(f"{mode}: the run {row['status']}: {row.get('error')}")
        wall = row["wall_s"]
        base = wall if base is None else base
        w2.add(row["w2_mean"])
        entries, mb = _folder_size_mb(cache)
        print(f"{mode:<12} {wall:>12.1f} {row['w2_mean']:>9.4f} {entries:>8d} {entries - before:>5d} {mb:>10.1f} {base - wall:>10.1f}")
        before = entries
    print(f"load average after: {os.getloadavg()[0]:.2f}; same W2 in all three: {len(w2) == 1}")


if __name__ == "__main__":
    main()
