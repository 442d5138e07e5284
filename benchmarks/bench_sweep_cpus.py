"""Runs per hour of a sweep whose workers run on their own CPUs, against workers sharing them all.

    .venv/bin/python benchmarks/bench_sweep_cpus.py [--config experiments/configs/cpu.toml]
        [--stage2-views 2] [--policies fisherrf raem_fisherrf] [--modes alone shared pinned]
        [--rounds 1] [--stage1-from DIR] [--out DIR]

Runs the same stage-2 runs (one per ``--policies``, ``--stage2-views`` views each, all from one
FisherRF stage 1 of ``--config``) through ``run_sweep`` in each mode: ``alone`` one at a time
(``--jobs 1``), ``shared`` all at once with the workers free to use every CPU
(``pin_cpus=False``), ``pinned`` all at once with each worker on its own share of the CPUs (the
default). The stage 1 comes from ``--stage1-from`` (a sweep folder holding a finished run of that
stage 1, e.g. ``results/table1_128`` for ``cpu128.toml``) or is made first. Prints one row per mode
and round: the sweep's wall time, its runs per hour, and the speed-up against ``shared``; every mode
must give the same W2 per run (where a run runs does not change what it computes). Each sweep
compiles afresh (``compile_cache=False``), so that no mode inherits another's compiled code.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from common import machine
from raem_jax.sweep import run_sweep

MODES = {"alone": {"jobs": 1}, "shared": {"pin_cpus": False}, "pinned": {"pin_cpus": True}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="experiments/configs/cpu.toml")
    parser.add_argument("--stage2-views", type=int, default=2)
    parser.add_argument("--policies", nargs="+", default=["fisherrf", "raem_fisherrf"])
    parser.add_argument("--modes", nargs="+", choices=tuple(MODES), default=list(MODES))
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--stage1-from", metavar="DIR", help="a sweep folder with the config's finished FisherRF stage 1")
    parser.add_argument("--out", help="working folder (default: a temporary one)")
    args = parser.parse_args()
    root = Path(args.out or tempfile.mkdtemp(prefix="bench_sweep_cpus_"))
    root.mkdir(parents=True, exist_ok=True)
    base = f'base = "{Path(args.config).resolve()}"\n[set]\n"policy.stage1" = "fisherrf"\n'
    source = Path(args.stage1_from) if args.stage1_from else root / "stage1"
    if not args.stage1_from:  # one FisherRF run makes the stage 1 (the stage-2 view count is not part of it)
        (root / "stage1.toml").write_text(base + '"protocol.stage2_views" = 1\n[grid]\n"policy.name" = ["fisherrf"]\n')
        (row,) = run_sweep(root / "stage1.toml", source, compile_cache=False)
        if row["status"] not in ("ok", "skipped"):
            raise SystemExit(f"the stage-1 run {row['status']}: {row.get('error')}")
    names = ", ".join(f'"{p}"' for p in args.policies)
    (root / "stage2.toml").write_text(base + f'"protocol.stage2_views" = {args.stage2_views}\n[grid]\n"policy.name" = [{names}]\n')
    jobs = len(args.policies)
    print(f"machine: {machine()}; CPUs this process may use: {len(os.sched_getaffinity(0))}; load average before: {os.getloadavg()[0]:.2f}")
    print(f"{jobs} stage-2 runs of {args.config} ({', '.join(args.policies)}), {args.stage2_views} views each, from the stage 1 in {source}")
    print(f"{'mode':<8} {'round':>5} {'sweep wall [s]':>14} {'runs per hour':>13} {'runs wall_s.run [s]':>22}")
    walls: dict[str, list[float]] = {m: [] for m in args.modes}
    w2: dict[str, set] = {p: set() for p in args.policies}
    for k in range(args.rounds):
        order = args.modes if k % 2 == 0 else args.modes[::-1]  # alternated: drift does not favour one mode
        for mode in order:
            t0 = time.perf_counter()
            rows = run_sweep(root / "stage2.toml", root / f"{mode}_{k}", compile_cache=False, stage1_from=[source],
                             **{"jobs": jobs, **MODES[mode]})  # fmt: skip
            wall = time.perf_counter() - t0
            bad = [r for r in rows if r["status"] != "ok"]
            if bad:
                raise SystemExit(f"{mode}: {bad[0]['run']} {bad[0]['status']}: {bad[0].get('error')}")
            for r in rows:
                w2[r["policy"]].add(r["w2_mean"])
            walls[mode].append(wall)
            runs = " / ".join(f"{r['wall_s']:.1f}" for r in rows)
            print(f"{mode:<8} {k:>5d} {wall:>14.1f} {3600 * jobs / wall:>13.1f} {runs:>22}")
    med = {m: statistics.median(v) for m, v in walls.items()}
    if "shared" in med:
        print("speed-up against shared (median sweep wall): " + ", ".join(f"{m} {med['shared'] / v:.2f}x" for m, v in med.items()))
    print(f"load average after: {os.getloadavg()[0]:.2f}; the same W2 per run in every mode: {all(len(v) == 1 for v in w2.values())}")


if __name__ == "__main__":
    main()
