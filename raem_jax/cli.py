"""The ``raem`` command line: ``raem run``, ``demo``, ``risk``, ``sweep``, ``report``, ``view`` (argparse subcommands).

- ``raem run CONFIG [--out DIR] [--set key=value ...] [--force] [--stage1-from DIR]`` runs the
  staged experiment of docs/method.md#protocol (:func:`raem_jax.experiment.run_experiment`) into a run directory
  (docs/method.md#outputs), resuming an earlier run of the same config there.
- ``raem demo [--out DIR]`` is the main job: the quick protocol (``experiments/configs/quick.toml``)
  on the default scene for FisherRF and RaEM-FisherRF, sharing one stage 1, then the W2 table of
  both and the RaEM mask size at each stage-2 step. ``raem demo --toy`` prints the risk table of
  a few dozen hand-placed Gaussians (no rendering, no fitting).
- ``raem sweep SWEEP [--out DIR] [--backend local|ray] [--address ...] [--jobs N] [--stage1-from DIR]
  [--no-compile-cache] [--no-pin-cpus] [--host-sort] [--dry-run]`` runs a sweep file (``--dry-run``: says what it would run)
  (:mod:`raem_jax.sweep`); ``raem report DIR ... [--out DIR]`` writes its tables and plots
  (:mod:`raem_jax.report`).
- ``raem view RUN_DIR [OTHER_RUN_DIR] [--port N] [--host H]`` shows a finished run, or two sharing
  stage 1, in 3D in a browser (:mod:`raem_jax.viewer`, ``docs/viewer.md``) until Ctrl-C.
- ``raem risk MAP.ply --path PATH.csv`` prints the risk table (alpha_k, the AV@R-closest Gaussian,
  r_mask, the masked count) of a 3DGS PLY made by any tool, anisotropic covariances included.

Arguments, input files and the output folder are checked before any work; an error is one line
on stderr (``raem: error: ...``) and exit status 2, never a traceback. Progress goes to stderr:
a bar rewritten in place on a terminal, plain lines otherwise.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .gaussians import Gaussians
from .policies import BETA1, BETA2, EPS
from .risk import environment_mask, masking_radius, obstacle_mask, path_risk

__all__ = ["QUICK_CONFIG", "demo_scene", "main"]

#: The demo's protocol (also what the tests run end to end).
QUICK_CONFIG = Path(__file__).resolve().parents[1] / "experiments" / "configs" / "quick.toml"


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("raem_jax")
    except PackageNotFoundError:  # pragma: no cover - running from a bare checkout
        return "unknown"


# ------------------------------------------------------------------------------------ progress
class Progress:
    """Progress of a run on ``stream``: a tqdm bar on a terminal, one plain line per phase otherwise."""

    def __init__(self, stream=None, *, label: str = "", unit: str = "step"):
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.label, self.unit, self.t0 = label, unit, time.perf_counter()
        self._bar = None

    def __call__(self, step: int, total: int, phase: str, detail: str | None = None) -> None:
        """Report ``phase`` of ``step`` of ``total``; ``detail`` (within a phase) only updates a terminal's bar."""
        if self.tty:
            from tqdm import tqdm

            if self._bar is None:
                self._bar = tqdm(
                    total=total, desc=self.label or None, unit=self.unit, file=self.stream, dynamic_ncols=True,
                    bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} " + self.unit + "s [{elapsed}] {postfix}",
                )  # fmt: skip
            self._bar.total, self._bar.n = total, min(step, total)
            self._bar.set_postfix_str(phase + (f": {detail}" if detail else ""), refresh=False)
            self._bar.refresh()
        elif detail is None:
            head = f"{self.label}: " if self.label else ""
            t = time.perf_counter() - self.t0
            self.stream.write(f"{head}{self.unit} {min(step, total)}/{total}: {phase} ({t:.0f} s)\n")
            self.stream.flush()

    def close(self) -> None:
        """End the bar (terminal only)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None


# ------------------------------------------------------------------------------------ raem run
def _load(config_file: str, overrides: Sequence[str]):
    from .experiment import load_experiment_config

    p = Path(config_file)
    if p.is_dir():
        raise ValueError(f"config file {p} is a directory; give a TOML file, e.g. experiments/configs/quick.toml")
    if not p.is_file():
        raise ValueError(f"config file not found: {p}")
    return load_experiment_config(p, overrides)


def _check_out(out: Path) -> None:
    """``--out``: a directory, or a path one can create; checked by making (and removing) a folder in its nearest existing parent."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a directory")
    base = out
    while not base.exists() and base.parent != base:
        base = base.parent
    if not base.is_dir():
        raise ValueError(f"--out {out}: {base} is not a directory")
    try:
        probe = tempfile.mkdtemp(prefix=".raem-probe-", dir=base)
    except OSError as e:
        raise ValueError(f"--out {out}: cannot write in {base} ({e.strerror or e})") from None
    os.rmdir(probe)


def _describe(config) -> str:
    """One line of what a config runs: scene, view size, views per stage, candidates, iterations, policy."""
    cap, prot = config.capture, config.protocol
    scene = repr(config.scene.name) if config.scene.mesh is None else str(config.scene.mesh)
    return (
        f"scene {scene}, {cap.width} x {cap.height} views, {len(prot.initial_views) or 1} initial + {prot.stage1_views} "
        f"stage-1 + {prot.stage2_views} stage-2 views, {prot.stage1_candidates} / {prot.stage2_candidates} candidates per "
        f"stage-1 / stage-2 step, {config.mapping.iterations} mapping iterations per view, policy {config.policy.name}, "
        f"seed {config.seed}"
    )


def _run(args: argparse.Namespace) -> int:
    from .experiment import ExperimentConfig, dump_experiment_config, run_experiment

    config = _load(args.config, args.set or [])
    out = Path(args.out) if args.out else Path("runs") / Path(args.config).stem
    _check_out(out)
    if dump_experiment_config(config) == dump_experiment_config(ExperimentConfig()):
        head = f"raem run: {args.config}: every value is the default, the paper's full protocol (tens of minutes)"
    else:
        head = f"raem run: {args.config}"
    print(f"{head}: {_describe(config)}", flush=True)
    bar = Progress(label=f"raem run {out}")
    try:
        results = run_experiment(config, out, force=args.force, stage1_from=args.stage1_from, progress=bar)
    finally:
        bar.close()
    m = results.metrics
    _print_w2_table({config.policy.name: m}, m.d_hat)
    sizes = ", ".join(str(s) for s in m.mask_sizes_stage2) or "none"
    print(f"stage-2 mask sizes ({config.policy.name}): {sizes}; empty at steps {m.mask_empty_steps or 'none'}")
    print(f"coverage of the obstacle surface near the path: {m.coverage:.1%}; {m.num_gaussians} Gaussians")
    w = m.wall_s
    phases = ", ".join(f"{p} {w[p]:.1f} s" for p in ("sample", "score", "oracle", "capture", "fit", "evaluate", "plots") if p in w)
    print(f"wall time per phase (all steps, resumed parts included): {phases}; this invocation {w['run']:.1f} s")
    print(f"run directory: {out}")
    return 0


# ------------------------------------------------------------------------------------ tables
def _print_w2_table(metrics_by_policy: dict, d_hat) -> None:
    names = list(metrics_by_policy)
    print(f"{'k':>3} {'d_hat [m]':>10} " + " ".join(f"{'W2 ' + n:>20}" for n in names))
    for k, d in enumerate(d_hat):
        print(f"{k:>3} {d:10.4f} " + " ".join(f"{_num(metrics_by_policy[n].w2_per_waypoint[k]):>20}" for n in names))
    print(f"{'mean':>3} {'':>10} " + " ".join(f"{_num(metrics_by_policy[n].w2_mean):>20}" for n in names))
    print(f"{'joint':>3}{'':>10} " + " ".join(f"{_num(metrics_by_policy[n].w2_joint):>20}" for n in names))


def _num(x) -> str:
    return x if isinstance(x, str) else f"{x:.4f}"


# ------------------------------------------------------------------------------------ raem demo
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


def _risk_table(waypoints, means, spread, obstacles, eps, beta1, beta2) -> tuple[list, int]:
    """Rows (k, p_k, alpha_k, closest, r_mask, masked count) and the size of the union M(p)."""
    alpha, index = path_risk(waypoints, means, spread, eps, obstacle_mask=obstacles)
    radius = masking_radius(alpha, beta1, beta2)
    rows = []
    for k, p in enumerate(np.asarray(waypoints)):
        m = environment_mask(waypoints[k : k + 1], means, radius[k], obstacle_mask=obstacles)
        rows.append((k, p, float(alpha[k]), int(index[k]), float(radius[k]), int(np.asarray(m).sum())))
    union = int(np.asarray(environment_mask(waypoints, means, radius, obstacle_mask=obstacles)).sum())
    return rows, union


def _print_risk_rows(rows) -> None:
    print(f"{'k':>3} {'x':>6} {'y':>6} {'z':>6} {'alpha_k [m]':>12} {'closest':>8} {'r_mask [m]':>11} {'masked':>7}")
    for k, p, a, i, r, c in rows:
        print(f"{k:>3} {p[0]:6.2f} {p[1]:6.2f} {p[2]:6.2f} {a:12.4f} {i:>8d} {r:11.4f} {c:>7d}")


def _check_risk_args(args: argparse.Namespace) -> None:
    """The risk options of ``raem risk`` and ``raem demo --toy``, checked before any work."""
    if not 0 < args.eps < 1:
        raise ValueError(f"--eps must lie in (0, 1), got {args.eps}")
    if not args.beta1 > 0 or not args.beta2 >= 0:
        raise ValueError(f"--beta1 must be positive and --beta2 non-negative, got {args.beta1}, {args.beta2}")


def _toy_demo(args: argparse.Namespace) -> int:
    if args.set:
        raise ValueError("--set sets keys of the quick protocol, which --toy does not run; the toy takes --eps, --beta1, --beta2 and --seed")
    if args.seed < 0:
        raise ValueError(f"--seed must be a non-negative integer, got {args.seed}")
    _check_risk_args(args)
    g, waypoints, floor = demo_scene(args.seed)
    obstacles = obstacle_mask(g, floor)
    rows, union = _risk_table(waypoints, g.means, g.sigmas, obstacles, args.eps, args.beta1, args.beta2)
    print(f"raem demo: {g.capacity} Gaussians ({int(np.sum(obstacles))} obstacles above the floor), {len(waypoints)} waypoints, eps = {args.eps}, beta1 = {args.beta1}, beta2 = {args.beta2}")
    _print_risk_rows(rows)
    print(f"masked environment M(p): {union} of {int(np.sum(obstacles))} obstacle Gaussians")
    return 0


DEMO_POLICIES = ("fisherrf", "raem_fisherrf")


def _demo(args: argparse.Namespace) -> int:
    if args.toy:
        return _toy_demo(args)
    from .experiment import run_experiment
    from .policies import BETA1 as PAPER_BETA1  # noqa: N811 (the paper's value, beside the config's)

    if not QUICK_CONFIG.is_file():
        raise ValueError(f"the demo's config is missing: {QUICK_CONFIG} (run from a checkout of raem_jax)")
    if args.out:
        out = Path(args.out)
        _check_out(out)
        if out.is_dir() and any(out.iterdir()) and not (out / DEMO_POLICIES[0] / "config.toml").is_file():
            raise ValueError(f"--out {out}: directory exists and is not empty (and holds no earlier demo); choose another")
    else:
        out = Path(tempfile.mkdtemp(prefix="raem-demo-"))
    configs = {name: _load(str(QUICK_CONFIG), [f'policy.name="{name}"', *(args.set or [])]) for name in DEMO_POLICIES}
    base = configs[DEMO_POLICIES[0]]
    print(
        f"raem demo: the quick protocol ({QUICK_CONFIG.name}) on scene {base.scene.name!r}: "
        f"{base.capture.width} x {base.capture.height} views, 1 initial + {base.protocol.stage1_views} stage-1 "
        f"+ {base.protocol.stage2_views} stage-2 views, {base.protocol.stage1_candidates} candidates per step, "
        f"{base.mapping.iterations} mapping iterations per view"
    )
    beta1 = configs["raem_fisherrf"].policy.policy().beta1
    if beta1 != PAPER_BETA1:
        print(
            f"note: beta1 = {beta1}, not the paper's {PAPER_BETA1} (quick.toml says why): r_mask = beta1 exp(-alpha_k) "
            f"holds Gaussians only near waypoints with small alpha_k (< about 0.17 m for 0.2, docs/method.md#raem-mask); on a map of a "
            f"few small views that is one waypoint or none. The table below shows the mask both radii give."
        )
    metrics, dirs = {}, {}
    for name in DEMO_POLICIES:
        dirs[name] = out / name
        bar = Progress(label=f"{name}")
        try:
            stage1 = dirs[DEMO_POLICIES[0]] if name != DEMO_POLICIES[0] else None
            metrics[name] = run_experiment(configs[name], dirs[name], force=True, stage1_from=stage1, progress=bar).metrics
        finally:
            bar.close()
    m0 = metrics[DEMO_POLICIES[0]]
    print(f"W2 per waypoint [m] after all {m0.views} views (stage 2 of raem_fisherrf started from fisherrf's stage 1):")
    _print_w2_table(metrics, m0.d_hat)
    mr = metrics["raem_fisherrf"]
    print(f"RaEM mask M(p) at each stage-2 step of raem_fisherrf (beta1 = {beta1}; with the paper's {PAPER_BETA1}):")
    stage2_steps = list(range(base.protocol.stage1_views + 1, base.protocol.num_steps))
    for step, size, paper in zip(stage2_steps, mr.mask_sizes_stage2, mr.raem_mask_sizes_paper_stage2):
        note = "  (empty: fell back to the unmasked FisherRF score)" if step in mr.mask_empty_steps else ""
        print(f"  step {step}: {size} Gaussians (beta1 = {PAPER_BETA1}: {paper}){note}")
    for name in DEMO_POLICIES:
        print(f"run directory ({name}): {dirs[name]}")
    return 0


# ------------------------------------------------------------------------------------ raem risk
def _risk(args: argparse.Namespace) -> int:
    from .ply import load_ply
    from .risk._validate import opacity_filter
    from .scenes import load_path, up_rotation

    _check_risk_args(args)
    if not (np.isfinite(args.scale) and args.scale > 0):
        raise ValueError(f"--scale must be positive, got {args.scale}")
    if not 0 <= args.min_opacity <= 1:
        raise ValueError(f"--min-opacity must lie in [0, 1] (0: off), got {args.min_opacity}")
    if not args.floor_margin >= 0:
        raise ValueError(f"--floor-margin must be non-negative, got {args.floor_margin}")
    rot = up_rotation(args.up)
    waypoints = load_path(args.path, scale=args.scale, up=args.up)
    g = load_ply(args.map)
    t = args.scale * rot  # the map's frame and units to world meters, z up (as the path)
    means = np.asarray(g.means, np.float64) @ t.T
    if g.is_anisotropic:
        spread = t @ np.asarray(g.covariances(), np.float64) @ t.T
        kind = "anisotropic covariances"
    else:
        spread = args.scale * np.asarray(g.sigmas, np.float64)
        kind = "isotropic"
    obstacles = obstacle_mask(means, args.floor_height, margin=args.floor_margin)
    obstacles = opacity_filter("raem risk", obstacles, g.opacities, args.min_opacity, g.capacity, g.dtype)
    rows, union = _risk_table(waypoints, means, spread, obstacles, args.eps, args.beta1, args.beta2)
    floor = "no floor rule" if args.floor_height is None else f"floor at {args.floor_height} m + {args.floor_margin} m left out"
    print(
        f"raem risk: {args.map}: {g.capacity} Gaussians ({kind}), {int(np.sum(obstacles))} obstacles ({floor}); "
        f"{len(waypoints)} waypoints from {args.path}; eps = {args.eps}, beta1 = {args.beta1}, beta2 = {args.beta2}"
    )
    _print_risk_rows(rows)
    print(f"masked environment M(p): {union} of {int(np.sum(obstacles))} obstacle Gaussians")
    return 0


# ------------------------------------------------------------------------------------ raem sweep
def _sweep(args: argparse.Namespace) -> int:
    from .sweep import load_sweep, run_sweep

    if args.jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {args.jobs}")
    if args.address is not None and args.backend != "ray":
        raise ValueError("--address applies to --backend ray only")
    if args.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ValueError("--backend ray needs ray: pip install 'raem_jax[ray]'") from None
    sweep = load_sweep(args.sweep)
    out = Path(args.out) if args.out else Path("results") / Path(args.sweep).stem
    if args.dry_run:
        return _sweep_plan(sweep, out, args.stage1_from)
    _check_out(out)
    bar = Progress(label=f"raem sweep {out}", unit="run")
    try:
        rows = run_sweep(sweep, out, backend=args.backend, jobs=args.jobs, address=args.address, force=args.force,
                         compile_cache=not args.no_compile_cache, stage1_from=args.stage1_from,
                         pin_cpus=not args.no_pin_cpus, host_sort=True if args.host_sort else None, progress=bar)
    finally:
        bar.close()
    width = max(len(r["run"]) for r in rows)
    print(f"{'run':<{width}} {'status':>8} {'W2 mean':>9} {'W2 joint':>9} {'wall [s]':>9}")
    for r in rows:
        w2m, w2j, wall = (r.get(k) for k in ("w2_mean", "w2_joint", "wall_s"))
        cells = [_num(x) if isinstance(x, (float, str)) else "-" for x in (w2m, w2j)]
        print(f"{r['run']:<{width}} {r['status']:>8} {cells[0]:>9} {cells[1]:>9} {'-' if wall is None else f'{wall:.0f}':>9}")
    failed = [r for r in rows if r["status"] == "failed"]
    for r in failed:
        print(f"failed: {r['run']}: {_cli_words(str(r['error']))}")
    print(f"{len(rows) - len(failed)} of {len(rows)} runs finished; summary: {out / 'sweep.csv'}, {out / 'sweep.json'}")
    return 1 if failed else 0


def _sweep_plan(sweep, out: Path, stage1_from) -> int:
    """``raem sweep --dry-run``: what the sweep would do into ``out``, one line per run, and the counts."""
    from .sweep import plan_sweep

    rows = plan_sweep(sweep, out, stage1_from=stage1_from)
    width = max(len(r["run"]) for r in rows)
    print(f"{'run':<{width}} {'action':>8}  source")
    for r in rows:
        print(f"{r['run']:<{width}} {r['action']:>8}  {r['source'] or '-'}")
    counts = {a: sum(r["action"] == a for r in rows) for a in ("finished", "reuse", "full", "stage 2")}
    print(f"{len(rows)} runs into {out}: {counts['finished']} finished, {counts['reuse']} to copy from another folder, "
          f"{counts['full']} to run in full (stage 1 for their group), {counts['stage 2']} to run stage 2 only; nothing was run or written")
    return 0


# ------------------------------------------------------------------------------------ raem report
def _report(args: argparse.Namespace) -> int:
    from .report import write_report, write_scale_report

    for d in args.dirs:
        if not Path(d).is_dir():
            raise ValueError(f"{d}: not a directory")
    if args.out:
        _check_out(Path(args.out))
    if args.scale:
        if not args.out:
            raise ValueError("report --scale: give --out DIR (the study spans several sweep directories)")
        report = write_scale_report(args.dirs, args.out)
        print(f"scale study: {report} (scale.csv and scale_views.png beside it)")
        return 0
    report = write_report(args.dirs, args.out)
    print(f"report: {report} (tables: table1.md, table2.md, CSV and plots beside it)")
    return 0


# ------------------------------------------------------------------------------------ raem view
def _view(args: argparse.Namespace) -> int:
    from .viewer import check_comparable, check_port, load_run, serve

    if len(args.runs) > 2:
        raise ValueError(f"raem view shows one run directory or compares two, got {len(args.runs)}")
    check_port(args.host, args.port)  # before reading the runs: a port in use is known at once
    runs = [load_run(d) for d in args.runs]
    if len(runs) == 2:
        check_comparable(*runs)
    viewer = serve(runs, host=args.host, port=args.port)
    host = "localhost" if args.host in ("localhost", "127.0.0.1", "::1") else args.host
    print(f"raem view: http://{host}:{viewer.port} ({', '.join(r.label for r in runs)}; Ctrl-C to stop)", flush=True)
    stop = threading.Event()
    main_thread = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, lambda *_: stop.set()) if main_thread else None  # `kill` ends it as Ctrl-C does
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
        if main_thread:
            signal.signal(signal.SIGTERM, old)
    print("raem view: stopped", file=sys.stderr)
    return 0


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number from 0 to 65535, got {v}")
    return v


# ------------------------------------------------------------------------------------ parser
def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not np.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="raem", description="Risk-aware active view acquisition (RaEM + FisherRF) on Gaussian maps.")
    parser.add_argument("--version", action="version", version=f"raem {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="{run,demo,risk,sweep,report,view}")

    run = sub.add_parser("run", help="run the staged experiment of a config into a run directory",
                         description="Run the staged risk-aware NBV experiment of CONFIG into a run directory; "
                         "a rerun on the same directory resumes after the last finished step.")
    run.add_argument("config", metavar="CONFIG", help="experiment config (TOML), e.g. experiments/configs/cpu.toml")
    run.add_argument("--out", metavar="DIR", help="run directory (default runs/<config name>)")
    run.add_argument("--set", metavar="KEY=VALUE", action="append", help="override a config key, e.g. --set policy.name=fisherrf (repeatable)")
    run.add_argument("--force", action="store_true", help="start afresh when DIR holds a run of another config")
    run.add_argument("--stage1-from", metavar="DIR", help="start from the finished stage 1 of this run directory (same stage-1 config)")
    run.set_defaults(func=_run)

    demo = sub.add_parser("demo", help="the main job: FisherRF vs RaEM-FisherRF on the default scene (quick protocol)",
                          description="Run the quick protocol on the default scene for fisherrf and raem_fisherrf "
                          "and print the W2 table and the RaEM mask sizes.")
    demo.add_argument("--out", metavar="DIR", help="write the two run directories here (default: a fresh temporary folder)")
    demo.add_argument("--set", metavar="KEY=VALUE", action="append", help="override a key of the quick config (repeatable)")
    demo.add_argument("--toy", action="store_true", help="only the risk table, on a few dozen hand-placed Gaussians")
    demo.add_argument("--eps", type=_finite_float, default=EPS, help=f"(--toy) AV@R confidence level in (0, 1) (default {EPS})")
    demo.add_argument("--beta1", type=_finite_float, default=BETA1, help=f"(--toy) masking radius scale beta_1 (default {BETA1})")
    demo.add_argument("--beta2", type=_finite_float, default=BETA2, help=f"(--toy) masking radius decay beta_2 (default {BETA2})")
    demo.add_argument("--seed", type=int, default=0, help="(--toy) seed of the built-in toy scene (default 0)")
    demo.set_defaults(func=_demo)

    risk = sub.add_parser("risk", help="the risk table of a 3DGS PLY along a path",
                          description="Per-waypoint risk (alpha_k, the AV@R-closest Gaussian, r_mask, the masked count) "
                          "of a 3DGS PLY map made by any tool, along the waypoints of a CSV or JSON path file.")
    risk.add_argument("map", metavar="MAP.ply", help="a 3DGS PLY (the reference layout; anisotropic covariances are used)")
    risk.add_argument("--path", required=True, metavar="PATH.csv", help="waypoints (CSV x,y,z per line, or JSON), in the map's frame")
    risk.add_argument("--eps", type=_finite_float, default=EPS, help=f"AV@R confidence level in (0, 1) (default {EPS})")
    risk.add_argument("--beta1", type=_finite_float, default=BETA1, help=f"masking radius scale beta_1 (default {BETA1})")
    risk.add_argument("--beta2", type=_finite_float, default=BETA2, help=f"masking radius decay beta_2 (default {BETA2})")
    risk.add_argument("--up", default="z", help="the map's up axis: x, y, z, -x, -y, -z (default z)")
    risk.add_argument("--scale", type=_finite_float, default=1.0, help="map and path units to meters (default 1)")
    risk.add_argument("--floor-height", type=_finite_float, default=None, help="world floor height in meters: Gaussians at or below it + margin are not obstacles (default: no floor rule)")
    risk.add_argument("--floor-margin", type=_finite_float, default=0.05, help="floor margin in meters (default 0.05)")
    risk.add_argument("--min-opacity", type=_finite_float, default=0.0, help="minimum opacity of an obstacle Gaussian (default 0: off)")
    risk.set_defaults(func=_risk)

    sweep = sub.add_parser("sweep", help="run a sweep file's runs (grid, zip, variants) on a local pool or on Ray",
                           description="Run every run of SWEEP into DIR/<run name>/: finished runs are skipped, runs "
                           "sharing a stage 1 compute it once, a failing run is recorded and the sweep goes on; "
                           "DIR/sweep.csv and DIR/sweep.json summarize. See docs/sweeps.md.")
    sweep.add_argument("sweep", metavar="SWEEP", help="sweep file (TOML), e.g. experiments/sweeps/table1.toml")
    sweep.add_argument("--out", metavar="DIR", help="output directory (default results/<sweep name>)")
    sweep.add_argument("--backend", choices=("local", "ray"), default="local", help="local: a process pool (default); ray: Ray tasks")
    sweep.add_argument("--address", metavar="ADDRESS", help="(ray) the cluster to connect to, e.g. ray://head:10001 (default: a local Ray instance)")
    sweep.add_argument("--jobs", type=int, default=1, metavar="N", help="runs at once (default 1)")
    sweep.add_argument("--force", action="store_true", help="start afresh a run directory that holds a run of another config")
    sweep.add_argument("--no-compile-cache", action="store_true",
                       help="compile every run afresh (default: the runs share JAX's persistent compilation cache in "
                            "DIR/.jax_cache, or in JAX_COMPILATION_CACHE_DIR where set)")
    sweep.add_argument("--stage1-from", action="append", default=[], metavar="DIR",
                       help="another sweep's output folder (repeatable): a stage-1 group with no stage 1 in --out "
                       "starts from a finished one there (same scene, capture, protocol, mapping, seed, stage-1 policy), and "
                       "a run whose config equals a finished run's there is copied from it instead of run")
    sweep.add_argument("--host-sort", action="store_true",
                       help="keep the CPU's host sort in the workers (default: the plain sort while they share a compilation "
                       "cache, whose programs the cache keeps; the same results)")
    sweep.add_argument("--dry-run", action="store_true",
                       help="print what each run would do (finished, reuse, full, stage 2) and from which source; run and write nothing")
    sweep.add_argument("--no-pin-cpus", action="store_true",
                       help="let the --jobs workers share all CPUs (default: each runs on its own share of them)")
    sweep.set_defaults(func=_sweep)

    report = sub.add_parser("report", help="Tables I and II with confidence intervals, and plots, from sweep or run directories",
                            description="Collect the runs under DIR ... and write Table I (FisherRF and ray entropy against "
                            "RaEM, paired over seeds), Table II (radius rules), CSV, Markdown, PNG plots and report.md. "
                            "See docs/sweeps.md.")
    report.add_argument("dirs", metavar="DIR", nargs="+", help="sweep output directories or run directories")
    report.add_argument("--out", metavar="DIR", help="where to write (default: the first DIR's report/)")
    report.add_argument("--scale", action="store_true",
                        help="the scale study instead: FisherRF against RaEM-FisherRF on the scene-seeds they share at every view "
                             "resolution of the runs (scale.md, scale.csv, scale_views.png in --out)")
    report.set_defaults(func=_report)

    view = sub.add_parser("view", help="a finished run (or two sharing stage 1) in 3D in a browser",
                          description="Serve a 3D view of a finished run directory: the map, the path and its risk, the mask, "
                          "and per step the candidates, their scores, the chosen and the captured views. With two run "
                          "directories that share stage 1, both side by side or one at a time. See docs/viewer.md.")
    view.add_argument("runs", metavar="RUN_DIR", nargs="+", help="a finished run directory; a second one to compare with it")
    view.add_argument("--port", type=_port, default=8080, help="the port to serve on (default 8080)")
    view.add_argument("--host", default="localhost", help="the interface to listen on (default localhost; 0.0.0.0 for every one)")
    view.set_defaults(func=_view)
    return parser


def _cli_words(message: str) -> str:
    """A library error in the command line's words: ``force=True`` is ``--force`` here, ``stage1_from`` ``--stage1-from``."""
    from .experiment.rundir import FORCE_HINT, OTHER_OUT

    message = message.replace(FORCE_HINT, "use --force to start it afresh").replace(OTHER_OUT, "choose another --out")
    return message.replace("stage1_from", "--stage1-from")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``raem`` console script; returns the exit status.

    **Arguments:**

    - ``argv``: the arguments (default ``sys.argv[1:]``).

    **Returns:** 0 on success, 2 for bad input (one line on stderr), 130 when interrupted (with ``argv``
    None, the process's own command line, a further Ctrl-C is then ignored while it exits).
    """
    args = _parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        if argv is None:  # this process's own command line: a further Ctrl-C while it exits is ignored
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        print("raem: interrupted; rerun the same command to resume after the last finished step", file=sys.stderr)
        return 130
    except (ValueError, OSError) as e:
        print(f"raem: error: {_cli_words(str(e))}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
