"""Which sort a sweep's workers should take on the CPU: the host sort, or the plain sort with a warm cache.

    .venv/bin/python benchmarks/bench_sweep_sort.py --stage1-from DIR [--config experiments/configs/cpu128.toml]
        [--scene default] [--seed 0] [--policy fisherrf] [--stage2-views N] [--out DIR]

The host sort (the default, ``raem_jax/_backend.py``) is faster to run, but JAX never writes a
program with its host callback to the persistent compilation cache, so every run compiles the
renderer, the mapping step and the Fisher passes afresh. With the plain sort (``RAEM_HOST_SORT=0``)
every program is cacheable: a sweep's runs after the first compile almost nothing. Which wins
depends on how much of a run is compiling, so this measures it on the runs a sweep makes: one
stage-2 run of ``--config`` on ``--scene`` and ``--seed`` (all its stage-2 views) from the finished FisherRF stage 1 in
``--stage1-from`` (a sweep folder, e.g. ``results/table1_128`` for ``cpu128.toml``), through
``run_sweep`` with ``--jobs 1``, each in a fresh spawn worker: with the host sort; with the plain
sort and an empty cache (it is filled); with the plain sort and that cache warm. Prints one row
per mode (the run's ``wall_s.run``, its phases, the cache's size) and the warm plain run's speed-up
against the host sort's; the three must give the same W2 (the sorts sort integer keys: the same order).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
from pathlib import Path

from common import machine
from raem_jax.sweep import plan_sweep, run_sweep

PHASES = ("score", "fit", "evaluate")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="experiments/configs/cpu128.toml")
    parser.add_argument("--scene", default="default")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", default="fisherrf")
    parser.add_argument("--stage2-views", type=int, help="stage-2 views per run (default: the config's)")
    parser.add_argument("--stage1-from", required=True, metavar="DIR", help="a sweep folder with the config's finished FisherRF stage 1")
    parser.add_argument("--out", help="working folder (default: a temporary one)")
    args = parser.parse_args()
    root = Path(args.out or tempfile.mkdtemp(prefix="bench_sweep_sort_"))
    root.mkdir(parents=True, exist_ok=True)
    views = f'"protocol.stage2_views" = {args.stage2_views}\n' if args.stage2_views else ""
    sweep = root / "stage2.toml"
    sweep.write_text(f'base = "{Path(args.config).resolve()}"\n[set]\nseed = {args.seed}\n"scene.name" = "{args.scene}"\n'
                     f'"policy.stage1" = "fisherrf"\n{views}'
                     f'[grid]\n"policy.name" = ["{args.policy}"]\n')  # fmt: skip
    source = _stage1_copy(sweep, Path(args.stage1_from), root / "stage1")
    cache = root / "cache"
    print(f"machine: {machine()}; load average before: {os.getloadavg()[0]:.2f}")
    print(f"one stage-2 run of {args.config} ({args.scene}, seed {args.seed}, {args.policy}) from the stage 1 in {args.stage1_from}, "
          "--jobs 1, a fresh worker each")
    print(f"{'mode':<18} {'run [s]':>8} " + " ".join(f"{p + ' [s]':>12}" for p in PHASES) + f" {'W2 mean':>20} {'cache files':>11}")
    walls, w2 = {}, set()
    for mode, sort, setting in (("host sort", "1", False), ("plain, cold cache", "0", cache), ("plain, warm cache", "0", cache)):
        os.environ["RAEM_HOST_SORT"] = sort  # the worker's sort at import; run_sweep's host_sort sets it as well
        out = root / mode.replace(" ", "_").replace(",", "")
        (row,) = run_sweep(sweep, out, jobs=1, compile_cache=setting, stage1_from=[source], host_sort=sort == "1")
        if row["status"] != "ok":
            raise SystemExit(f"{mode}: the run {row['status']}: {row.get('error')}")
        wall = _metrics_wall(out / row["run"])
        walls[mode] = wall["run"]
        w2.add(row["w2_mean"])
        files = sum(1 for f in cache.rglob("*") if f.is_file()) if cache.is_dir() else 0
        print(f"{mode:<18} {wall['run']:>8.1f} " + " ".join(f"{wall.get(p, 0.0):>12.1f}" for p in PHASES)
              + f" {row['w2_mean']:>20.17f} {files:>11d}")  # fmt: skip
    print(f"plain sort with a warm cache against the host sort: {walls['host sort'] / walls['plain, warm cache']:.2f}x "
          f"(cold: {walls['host sort'] / walls['plain, cold cache']:.2f}x)")
    print(f"load average after: {os.getloadavg()[0]:.2f}; the same W2 in all three: {len(w2) == 1}")


def _stage1_copy(sweep: Path, folder: Path, into: Path) -> Path:
    """A folder holding only the stage 1 the run starts from (its config, step records and saved state):
    the source folder may hold a finished run of this very config, which the sweep would copy, not run."""
    from raem_jax.experiment import rundir

    (row,) = plan_sweep(sweep, into.parent / "plan", stage1_from=[folder])
    if row["action"] not in ("stage 2", "reuse"):
        raise SystemExit(f"{folder}: no finished stage 1 of this run's config there")
    src = folder / Path(row["source"]).name if row["action"] == "stage 2" else Path(row["source"])
    dst = into / src.name
    (dst / "state").mkdir(parents=True, exist_ok=True)
    for f in (rundir.CONFIG_FILE, rundir.STEPS_FILE):
        shutil.copyfile(src / f, dst / f)
    shutil.copyfile(rundir.state_path(src, None), rundir.state_path(dst, None))
    return into


def _metrics_wall(run_dir: Path) -> dict:
    """The run's own process time (``wall_s.run``) and each phase summed over the steps it ran itself
    (the stage-1 records copied from the source, ``reused_from``, left out)."""
    from raem_jax.experiment import rundir

    steps = [json.loads(line) for line in (run_dir / rundir.STEPS_FILE).read_text().splitlines() if line.strip()]
    own = [s for s in steps if not s.get("reused_from")]
    return {"run": rundir.read_metrics(run_dir).wall_s["run"], **{p: sum(s["wall_s"].get(p, 0.0) for s in own) for p in PHASES}}


if __name__ == "__main__":
    main()
