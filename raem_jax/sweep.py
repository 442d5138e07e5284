"""Sweeps (docs/sweeps.md): many experiment runs from one base config, on a local pool or on Ray.

A sweep file names a base config and the axes that vary::

    base = "../configs/cpu.toml"            # relative to the sweep file, or absolute
    [set]                                    # optional: one value for every run (not in run names)
    "protocol.stage2_views" = 3
    [grid]                                   # every combination
    "scene.name" = ["default", "office"]
    seed = [0, 1, 2]
    [zip]                                    # optional: advanced together, crossed with the grid
    "policy.raem_fisherrf.beta1" = [0.5, 1.0]
    "policy.raem_fisherrf.beta2" = [1.0, 0.5]
    [[variants]]                             # optional: alternatives, crossed with grid and zip
    "policy.name" = "uniform_radius"
    "policy.uniform_radius.radius" = 0.5
    [[variants]]
    "policy.name" = "expected_distance"

With grid axes ``G_1 .. G_a`` (lengths ``g_i``), zip axes of common length ``z`` and ``v``
variants the sweep has ``g_1 ... g_a * z * v`` runs (a missing block counts as 1). Each run is
the base config with ``[set]`` and its values set (``--set key=value`` of ``raem run``); every run's config is
loaded strictly by :func:`load_sweep`, so an unknown key or a bad value is an error naming it
before any run starts. A run's name lists its values, e.g. ``scene=office,policy=fisherrf,seed=1``
(a key is shortened to its last part, ``x.name`` to ``x``, where that stays unambiguous).

:func:`run_sweep` runs them into ``out_dir/<run name>/`` (one run directory each, docs/method.md#outputs):

- a run whose directory holds its finished run (same ``config.toml``, a ``metrics.json``) is
  skipped; an unfinished one resumes after its last finished step;
- runs with equal :func:`~raem_jax.experiment.stage1_key` compute stage 1 once: the first runs
  fully and the others start from its saved stage 1 (``stage1_from``), which
  :func:`~raem_jax.experiment.run_experiment` guarantees equals running it again. Groups run in
  parallel, the runs of a group in parallel once the first has finished (and before the first
  runs of later groups, so that a sweep stopped part way holds whole groups); when the first
  fails before finishing stage 1, the others run stage 1 themselves; a group with no stage 1 in
  ``out_dir`` starts from a finished one in another sweep's folder where one is named
  (``stage1_from``: the same scene-seeds of another table share their stage 1), and a run whose
  config equals a finished run's there is not run again: its record is copied (``reused``, its
  source named in ``reused_from.txt``);
- a run that fails is recorded (its error in the summary, its traceback in
  ``out_dir/errors/<run>.txt``) and the sweep goes on;
- the summary, ``out_dir/sweep.json`` and ``out_dir/sweep.csv`` (one row per run: status, W2
  mean and joint, wall time, empty-mask steps, error), is rewritten atomically after every run.

Backends: ``"local"``, a process pool of ``jobs`` workers (``spawn``: JAX is not fork-safe), and
``"ray"``, ``ray.remote`` tasks on the cluster at ``address`` or on a local Ray instance (the
optional extra ``raem_jax[ray]``). Workers run with the caller's ``jax_enable_x64``; runs are
deterministic on the CPU, so both backends give bitwise the same metrics. While the local pool is
full, each of its workers runs on its own share of the CPUs (``pin_cpus``), which changes where a
run runs, never what it computes.

The runs of a sweep share their array shapes, so they share compiled code: the sweep's own workers
(the local pool's processes, Ray's tasks) keep JAX's persistent compilation cache in
``out_dir/.jax_cache`` (``compile_cache``; off with ``False``), or in the caller's own cache folder
where it has set one (``JAX_COMPILATION_CACHE_DIR`` or ``jax_compilation_cache_dir``), so that a run
compiles only what no earlier run of the sweep, or of an earlier sweep into the same folder, has
compiled. A cached
executable is the one the compiler made, so the metrics stay bitwise the same. On the CPU the
workers then take the plain sort (``host_sort``): the host sort's callback would keep the large
programs out of the cache.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import dataclasses
import io
import itertools
import math
import multiprocessing
import os
import re
import shutil
import signal
import sys
import threading
import time
import tomllib
import traceback
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from . import _toml as _config
from .experiment import ExperimentConfig, dump_experiment_config, load_experiment_config, run_experiment, stage1_key
from .experiment.config import upgrade_record
from .experiment.records import RunMetrics
from .experiment.rundir import atomic_write_text, dumps

__all__ = ["Sweep", "SweepError", "SweepRun", "load_sweep", "plan_sweep", "run_sweep"]

#: The summary files a sweep writes into its output directory.
SUMMARY_JSON, SUMMARY_CSV, ERRORS_DIR = "sweep.json", "sweep.csv", "errors"
#: the sweep's persistent compilation cache, under its output directory
COMPILE_CACHE_DIR = ".jax_cache"
#: compiles shorter than this [s] are not cached (JAX's default, 1 s, would leave out most of a run's)
COMPILE_CACHE_MIN_S = 0.2
BACKENDS = ("local", "ray")
#: Columns of ``sweep.csv``.
CSV_COLUMNS = (
    "run", "status", "scene", "policy", "seed", "w2_mean", "w2_joint", "wall_s",
    "mask_empty_steps", "stage2_steps", "stage1_from", "error",
)


class SweepError(ValueError):
    """A sweep that cannot run: a malformed sweep file, a bad axis, an unknown config key, a bad backend."""


@dataclasses.dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: its name (its directory's), its values, its ``--set`` overrides and its config."""

    name: str
    values: tuple[tuple[str, object], ...]
    overrides: tuple[str, ...]
    config: ExperimentConfig


@dataclasses.dataclass(frozen=True)
class Sweep:
    """An expanded sweep: where it came from, its base config file and its runs in file order."""

    path: Path | None
    base: Path
    runs: tuple[SweepRun, ...]

    def run(self, name: str) -> SweepRun:
        """The run called ``name``."""
        for r in self.runs:
            if r.name == name:
                return r
        raise KeyError(name)


# ------------------------------------------------------------------------------------ expansion
def _literal(v) -> str:
    """``v`` as a TOML value (what ``--set key=value`` reads back); an unsupported type is a SweepError."""
    try:
        return _config.toml_value(v)
    except _config.ConfigError as e:
        raise SweepError(str(e)) from None


def _text(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "-".join(_text(x) for x in v)
    return str(v)


def _flatten(table: Mapping, where: str, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` as ``{"a.b": 1}`` (unquoted dotted keys in TOML nest)."""
    out = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, where, f"{key}."))
        else:
            out[key] = v
    return out


def _axis_lists(table, block: str) -> dict:
    if not isinstance(table, Mapping):
        raise SweepError(f"[{block}]: expected a table of key = [values]")
    axes = _flatten(table, block)
    for key, values in axes.items():
        if not isinstance(values, list) or not values:
            raise SweepError(f"{block}.{key}: expected a non-empty list of values, got {values!r}")
    return axes


def _short_names(keys: Sequence[str]) -> dict[str, str]:
    """Each dotted key's short form in run names: its last part (``x.name``: ``x``), unless two keys share it."""
    short = {}
    for k in keys:
        parts = k.split(".")
        short[k] = parts[-2] if parts[-1] == "name" and len(parts) > 1 else parts[-1]
    counts: dict[str, int] = {}
    for s in short.values():
        counts[s] = counts.get(s, 0) + 1
    return {k: (s if counts[s] == 1 else k) for k, s in short.items()}


def _run_name(values, short) -> str:
    name = ",".join(f"{short[k]}={_text(v)}" for k, v in values) or "base"
    return re.sub(r"[^A-Za-z0-9._=,+-]", "_", name)


def load_sweep(source) -> Sweep:
    """Expand a sweep file into its runs, each with its config loaded strictly.

    **Arguments:**

    - ``source``: the sweep file (TOML, see the module docstring).

    **Returns:** The :class:`Sweep`. Raises :class:`SweepError` naming the problem: a top-level key other
    than ``base``, ``set``, ``grid``, ``zip`` and ``variants``; an axis that is not a non-empty list;
    zip lists of unequal lengths; a key set twice; an unknown config key or a bad value in any
    run (with the run's name); an unknown procedural scene; two runs of the same config.
    """
    path = Path(source)
    if path.is_dir():
        raise SweepError(f"sweep file {path} is a directory; give a TOML file, e.g. experiments/sweeps/smoke.toml")
    if not path.is_file():
        raise SweepError(f"sweep file not found: {path}")
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"{path}: not valid TOML: {e}") from None
    unknown = sorted(set(doc) - {"base", "set", "grid", "zip", "variants"})
    if unknown:
        raise SweepError(f"{path}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
                         "a sweep file holds base, [set], [grid], [zip] and [[variants]]")
    if not isinstance(doc.get("base"), str):
        raise SweepError(f"{path}: base must name the base config file (base = \"../configs/cpu.toml\")")
    base = Path(doc["base"])
    base = (base if base.is_absolute() else path.parent / base).resolve()
    if not base.is_file():
        raise SweepError(f"{path}: base config not found: {base}")

    fixed = doc.get("set", {})
    if not isinstance(fixed, Mapping):
        raise SweepError(f"{path}: [set] must be a table of key = value")
    fixed = _flatten(fixed, "set")
    grid = _axis_lists(doc.get("grid", {}), "grid")
    zipped = _axis_lists(doc.get("zip", {}), "zip")
    lengths = {k: len(v) for k, v in zipped.items()}
    if len(set(lengths.values())) > 1:
        raise SweepError(f"{path}: [zip] lists must have equal lengths, got {', '.join(f'{k}: {n}' for k, n in lengths.items())}")
    variants = doc.get("variants", [])
    if not isinstance(variants, list) or not all(isinstance(v, Mapping) for v in variants):
        raise SweepError(f"{path}: variants must be an array of tables ([[variants]])")
    variants = [_flatten(v, "variants") for v in variants]
    seen = {}
    for block, keys in (("set", list(fixed)), ("grid", list(grid)), ("zip", list(zipped)), *((f"variants[{i}]", list(v)) for i, v in enumerate(variants))):
        for k in keys:
            if k in seen and not (block.startswith("variants") and seen[k].startswith("variants")):
                raise SweepError(f"{path}: key {k!r} is set in both {seen[k]} and {block}")
            seen.setdefault(k, block)
    all_keys = list(dict.fromkeys([*grid, *zipped, *(k for v in variants for k in v)]))
    short = _short_names(all_keys)
    zip_rows = [list(zip(zipped, row)) for row in zip(*zipped.values())] if zipped else [[]]
    grid_rows = [list(zip(grid, row)) for row in itertools.product(*grid.values())]
    variant_rows = [list(v.items()) for v in variants] or [[]]

    from .scenes import scene_names

    runs, names, texts = [], {}, {}
    for g, z, v in itertools.product(grid_rows, zip_rows, variant_rows):
        values = tuple(g + z + v)
        name = _run_name(values, short)
        overrides = tuple(f"{k}={_literal(x)}" for k, x in (*fixed.items(), *values))
        try:
            config = load_experiment_config(base, overrides)
        except ValueError as e:
            raise SweepError(f"{path}: run {name}: {e}") from None
        if config.scene.mesh is None and config.scene.name not in scene_names():
            raise SweepError(f"{path}: run {name}: scene.name: unknown procedural scene {config.scene.name!r}; choose one of {', '.join(scene_names())}")
        if name in names:
            raise SweepError(f"{path}: two runs are both named {name!r}; give the values distinct spellings")
        text = dump_experiment_config(config)
        if text in texts:
            raise SweepError(f"{path}: runs {texts[text]} and {name} have the same config")
        names[name], texts[text] = True, name
        runs.append(SweepRun(name, values, overrides, config))
    return Sweep(path.resolve(), base, tuple(runs))


# ------------------------------------------------------------------------------------ the worker
def _execute(task: dict, progress: Callable[..., None] | None = None) -> dict:
    """Run one task in a worker (process pool or Ray); never raises for a failing run.

    ``task``: ``name``, ``config`` (TOML text), ``out``, ``stage1_from`` (a path or None), ``force``,
    ``x64`` (the caller's ``jax_enable_x64``, or None), ``compile_cache`` (the persistent compilation
    cache's folder, or None: this process's own setting), ``host_sort`` (the CPU sort,
    :func:`~raem_jax._backend.use_host_sort`, or None: this process's own); ``progress``: the run's progress callback.
    Returns the summary row's run fields, or ``status = "failed"`` with ``error`` (one line) and
    ``traceback``.
    """
    t0 = time.perf_counter()
    try:
        if task.get("x64") is not None:
            import jax

            jax.config.update("jax_enable_x64", bool(task["x64"]))
        if task.get("compile_cache"):
            _use_compile_cache(task["compile_cache"])
        if task.get("host_sort") is not None:
            from . import _backend

            _backend.use_host_sort(task["host_sort"])
        config = load_experiment_config(tomllib.loads(task["config"]))
        results = run_experiment(config, task["out"], force=task["force"], stage1_from=task["stage1_from"], progress=progress)
        return {"status": "ok", **_metrics_fields(results.metrics), "wall_s": time.perf_counter() - t0}
    except Exception as e:  # the sweep records it and goes on
        return {
            "status": "failed",
            "error": f"{type(e).__name__}: {e}".splitlines()[0] if str(e) else type(e).__name__,
            "traceback": traceback.format_exc(),
            "wall_s": time.perf_counter() - t0,
        }


def _cache_folder(compile_cache: bool | str | os.PathLike, out_dir, configured: str | None) -> Path:
    """The folder of a sweep's compilation cache for ``compile_cache`` (True or a folder).

    True: ``configured`` (the caller's own cache folder, or None) if given, else
    ``out_dir/.jax_cache``; a folder: that folder.
    """
    if compile_cache is True:
        return Path(configured) if configured else Path(out_dir) / COMPILE_CACHE_DIR
    return Path(compile_cache)


def _workers_sort(host_sort: bool | None, cache: str | None) -> bool | None:
    """The ``host_sort`` a sweep's tasks carry: as given, else the plain sort (False) where the workers
    keep a compilation cache (``cache``), else None (each worker's own setting)."""
    if host_sort is not None:
        return bool(host_sort)
    return False if cache is not None else None


def _configured_cache() -> str | None:
    """This process's own JAX compilation cache folder (its config, which reads ``JAX_COMPILATION_CACHE_DIR``), or None."""
    import jax

    return jax.config.jax_compilation_cache_dir or None


def _use_compile_cache(folder: str) -> None:
    """Keep this process's compiled executables in ``folder`` (JAX's persistent compilation cache).

    It takes effect where the process has not compiled yet (a fresh pool worker or Ray worker):
    JAX opens its cache once, at the first compile.
    """
    import jax

    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", COMPILE_CACHE_MIN_S)


def _execute_in_pool(task: dict) -> dict:
    """:func:`_execute` in a pool worker of the local backend, which the sweep stops with SIGTERM.

    The worker never sees Ctrl-C (SIGINT is blocked in it, :meth:`_LocalBackend.submit`): the
    sweep decides. SIGTERM asks the run to stop: at its next progress report (between phases and
    after every mapping iteration, never inside a write) it unwinds, and the worker ends; the run
    resumes after its last finished step on a rerun.
    """
    stopping, done = threading.Event(), threading.Event()

    def progress(*args, **kwargs):
        if stopping.is_set():
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, lambda signum, frame: stopping.set())
    _watch_parent(stopping, done)
    try:
        return _execute(task, progress)
    except KeyboardInterrupt:
        os._exit(130)
    finally:
        done.set()
        signal.signal(signal.SIGTERM, previous)


def _watch_parent(stopping: threading.Event, done: threading.Event, poll_s: float = 0.5) -> threading.Thread:
    """Stop this worker's run if the sweep's process dies while it runs (killed: it could not stop it).

    A daemon thread polls the parent process until ``done``; once the worker is orphaned it sets
    ``stopping`` (the run unwinds at its next progress report) and ends the process after
    :data:`STOP_GRACE_S` if the run has not, as the sweep itself would have (:meth:`_LocalBackend.abort`).
    """
    parent = os.getppid()

    def watch():
        while not done.wait(poll_s):
            if os.getppid() != parent:
                stopping.set()
                if not done.wait(STOP_GRACE_S):
                    os._exit(137)
                return

    thread = threading.Thread(target=watch, name="raem-sweep-parent-watch", daemon=True)
    thread.start()
    return thread


def _metrics_fields(m: RunMetrics) -> dict:
    """The summary row's fields of a finished run's metrics."""
    return {
        "scene": m.scene,
        "policy": m.policy,
        "seed": m.seed,
        "w2_mean": m.w2_mean,
        "w2_joint": m.w2_joint,
        "mask_empty_steps": list(m.mask_empty_steps or []),
        "stage2_steps": len(m.mask_sizes_stage2 or []),
    }


# ------------------------------------------------------------------------------------ backends
#: Seconds the local pool's workers get to unwind their runs when a sweep stops, before they are killed.
STOP_GRACE_S = 5.0


def _cpu_shares(jobs: int, cpus: Sequence[int] | None = None) -> list[tuple[int, ...]] | None:
    """The CPUs this process may run on (``cpus``; default its affinity) split into ``jobs``
    contiguous shares of near-equal size, one per local worker.

    None where nothing is to split: one job, fewer CPUs than jobs, or a platform that cannot pin a
    process (no ``os.sched_setaffinity``).
    """
    if cpus is None:
        if not hasattr(os, "sched_setaffinity"):
            return None
        cpus = os.sched_getaffinity(0)
    cpus = sorted(cpus)
    if jobs < 2 or len(cpus) < jobs:
        return None
    size, extra = divmod(len(cpus), jobs)
    bounds = list(itertools.accumulate([0] + [size + (k < extra) for k in range(jobs)]))
    return [tuple(cpus[a:b]) for a, b in itertools.pairwise(bounds)]


def _set_affinity(pid: int, cpus: Sequence[int]) -> None:
    """Run every thread of process ``pid`` (``/proc/PID/task``) on ``cpus``; threads it starts later inherit it."""
    tasks = Path(f"/proc/{pid}/task")
    try:
        tids = [int(t) for t in os.listdir(tasks)]
    except OSError:  # no /proc (or the process has ended): its main thread alone
        tids = [pid]
    for tid in tids:
        with contextlib.suppress(OSError):  # a thread or process that has ended since
            os.sched_setaffinity(tid, cpus)


class _LocalBackend:
    """A process pool (spawn) of ``jobs`` workers, or a given executor.

    With ``pin_cpus``, while every worker of the pool runs a run each one runs on its own share of
    the CPUs (:func:`_cpu_shares`, :meth:`balance`), and while fewer run they all may use every
    CPU: two runs on two cores then do not take turns on both (more runs per hour on a 2-core
    machine, ``docs/benchmarks.md``, "The staged experiment"), and a run alone still has them all.
    """

    def __init__(self, jobs: int, executor=None, pin_cpus: bool = False):
        self.jobs, self.own = jobs, executor is None
        self.shares = _cpu_shares(jobs) if pin_cpus and self.own else None
        self.executor = executor or self._pool()

    def _pool(self):
        return concurrent.futures.ProcessPoolExecutor(max_workers=self.jobs, mp_context=multiprocessing.get_context("spawn"))

    def balance(self, running: int) -> None:
        """Pin the workers to their shares of the CPUs when ``running`` runs fill the pool, else unpin them."""
        if self.shares is None:
            return
        pids = sorted(p.pid for p in (getattr(self.executor, "_processes", None) or {}).values() if p.pid)
        split = running >= self.jobs and len(pids) == len(self.shares)
        every = sorted(itertools.chain.from_iterable(self.shares))
        for pid, share in zip(pids, self.shares if split else [every] * len(pids)):
            _set_affinity(pid, share)

    def _submit(self, task):
        if not self.own:
            return self.executor.submit(_execute, task)
        # the pool starts its workers here: they inherit a blocked SIGINT, so that a Ctrl-C to the
        # terminal's process group reaches the sweep alone, which stops them (abort)
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            return self.executor.submit(_execute_in_pool, task)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)

    def submit(self, task):
        try:
            return self._submit(task)
        except concurrent.futures.process.BrokenProcessPool:
            if not self.own:
                raise
            self.executor = self._pool()  # a worker died (a crash, out of memory): start a fresh pool
            return self._submit(task)

    def wait(self, handles):
        done, _ = concurrent.futures.wait(handles, return_when=concurrent.futures.FIRST_COMPLETED)
        return list(done)

    def result(self, handle) -> dict:
        try:
            return handle.result()
        except Exception as e:  # the worker process died
            return {"status": "failed", "error": f"worker failed: {type(e).__name__}: {e}", "traceback": traceback.format_exc()}

    def close(self, wait: bool = True):
        if self.own:
            self.executor.shutdown(wait=wait, cancel_futures=True)

    def abort(self, handles) -> None:
        """Stop now: cancel the queued runs, stop the running ones (SIGTERM, then SIGKILL after
        :data:`STOP_GRACE_S`, at once on a further Ctrl-C) and wait for the workers to end."""
        for h in handles:
            h.cancel()
        if not self.own:
            return
        procs = [p for p in (getattr(self.executor, "_processes", None) or {}).values()]
        hurry = threading.Event()
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, lambda signum, frame: hurry.set()) if main else None
        try:
            for p in procs:
                if p.is_alive():
                    p.terminate()
            deadline = time.monotonic() + STOP_GRACE_S
            while any(p.is_alive() for p in procs) and time.monotonic() < deadline and not hurry.is_set():
                time.sleep(0.05)
            for p in procs:
                if p.is_alive():
                    p.kill()
                p.join()
            self.executor.shutdown(wait=True, cancel_futures=True)
        finally:
            if main:
                signal.signal(signal.SIGINT, previous)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise SweepError("the ray backend needs ray: pip install 'raem_jax[ray]'") from None
    return ray


class _RayBackend:
    """``ray.remote`` tasks on the cluster at ``address``, or on a local Ray instance."""

    def __init__(self, address: str | None):
        ray = _import_ray()
        self.ray = ray
        self.own = not ray.is_initialized()
        if self.own:
            ray.init(address=address, include_dashboard=False) if address else ray.init(include_dashboard=False)
        self.remote = ray.remote(num_cpus=1, max_retries=0)(_execute)

    def balance(self, running: int) -> None:
        """Ray places its tasks itself."""

    def submit(self, task):
        return self.remote.remote(task)

    def wait(self, handles):
        done, _ = self.ray.wait(list(handles), num_returns=1)
        return done

    def result(self, handle) -> dict:
        try:
            return self.ray.get(handle)
        except Exception as e:  # the task's worker died
            return {"status": "failed", "error": f"ray task failed: {type(e).__name__}: {e}".splitlines()[0], "traceback": traceback.format_exc()}

    def close(self, wait: bool = True):
        if self.own:
            self.ray.shutdown()

    def abort(self, handles) -> None:
        """Stop now: cancel the running tasks, then close."""
        for h in handles:
            self.ray.cancel(h, force=True)
        self.close(wait=False)


# ------------------------------------------------------------------------------------ the sweep
def _records(run_dir: Path, config: ExperimentConfig, config_text: str, upgrade: bool = True) -> bool:
    """Whether ``run_dir``'s ``config.toml`` records ``config_text``: an older form of the same config
    counts, and with ``upgrade`` is rewritten in today's form (:func:`~raem_jax.experiment.config.upgrade_record`)."""
    from .experiment import load_run_config, rundir

    if upgrade:
        upgrade_record(run_dir, config)
    try:
        recorded = (run_dir / rundir.CONFIG_FILE).read_text()
        return recorded == config_text or (not upgrade and dump_experiment_config(load_run_config(recorded)) == config_text)
    except (OSError, ValueError):
        return False


def _finished(run_dir: Path, config: ExperimentConfig, config_text: str, upgrade: bool = True) -> RunMetrics | None:
    """The metrics of a finished run of ``config_text`` in ``run_dir``, else None (:func:`_records`)."""
    from .experiment import rundir

    if not _records(run_dir, config, config_text, upgrade):
        return None
    try:
        return rundir.read_metrics(run_dir)
    except (OSError, rundir.RunDirError):
        return None


def _has_stage1(run_dir: Path, config: ExperimentConfig, config_text: str, upgrade: bool = True) -> bool:
    """Whether ``run_dir`` holds a run of ``config_text`` whose stage 1 is finished (a stage-1 source)."""
    return _records(run_dir, config, config_text, upgrade) and _stage1_done(run_dir, config)


def _stage1_done(run_dir: Path, config: ExperimentConfig) -> bool:
    """Whether the run in ``run_dir`` (of ``config``) has saved its stage-1 state and finished its steps."""
    from .experiment import rundir

    try:
        return rundir.stage1_finished(run_dir, config.protocol.stage1_views)
    except (OSError, ValueError):
        return False


def _csv_text(rows: Sequence[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        out = []
        for c in CSV_COLUMNS:
            v = r.get(c)
            if c == "mask_empty_steps" and v is not None:
                v = ";".join(str(s) for s in v)
            elif isinstance(v, float):
                v = repr(v) if math.isfinite(v) else str(v)
            out.append("" if v is None else v)
        w.writerow(out)
    return buf.getvalue()


def run_sweep(
    sweep: Sweep | str | os.PathLike,
    out_dir,
    *,
    backend: str = "local",
    jobs: int = 1,
    address: str | None = None,
    force: bool = False,
    executor: concurrent.futures.Executor | None = None,
    compile_cache: bool | str | os.PathLike = True,
    stage1_from: str | os.PathLike | Sequence[str | os.PathLike] = (),
    pin_cpus: bool = True,
    host_sort: bool | None = None,
    progress: Callable[..., None] | None = None,
) -> list[dict]:
    """Run every run of ``sweep`` into ``out_dir/<run name>/``, skipping finished runs.

    **Arguments:**

    - ``sweep``: a :class:`Sweep` or a sweep file (:func:`load_sweep`).
    - ``out_dir``: the sweep's output directory (run directories, ``sweep.json``, ``sweep.csv``, ``errors/``).
    - ``backend``: ``"local"`` (a spawn process pool) or ``"ray"``.
    - ``jobs``: at most this many runs at once (the local pool's size).
    - ``address``: the Ray cluster to connect to (``ray`` only; None: a local instance, or the one
      this process has already started with ``ray.init``).
    - ``force``: passed to :func:`~raem_jax.experiment.run_experiment`: a run directory holding a
      run of another config is started afresh instead of failing.
    - ``executor``: a ``concurrent.futures`` executor to submit to instead of a fresh pool
      (``local`` only; e.g. to keep compiled workers warm across sweeps). Its processes keep their
      own compilation settings: ``compile_cache`` applies to the sweep's own workers.
    - ``compile_cache``: where the sweep's workers keep JAX's persistent compilation cache: True
      (the default) the caller's own cache folder if it has set one, else ``out_dir/.jax_cache``
      (:func:`_cache_folder`); a folder; or False (off).
    - ``stage1_from``: other sweeps' output folders (one or several) to take a finished stage 1
      from, for a group that has none in ``out_dir``: any run directory there whose recorded
      config has the group's :func:`~raem_jax.experiment.stage1_key` and whose stage 1 is done.
      A run not started in ``out_dir`` whose config equals a finished run's there (Table II's
      paper-radius column is Table I's RaEM-FisherRF) is that run: its record (:data:`REUSED_ENTRIES`)
      is copied into its directory and it is not run again (status ``reused``).
    - ``pin_cpus``: (``local``, the sweep's own pool) while ``jobs`` runs are in flight, each
      worker runs on its own share of the CPUs this process may use, and on all of them while
      fewer are (``os.sched_setaffinity``, where the platform has it and there are at least
      ``jobs`` CPUs; :class:`_LocalBackend`). It changes no result, only how the runs share the cores.
    - ``host_sort``: the sweep's own workers' sort on the CPU (:mod:`raem_jax._backend`): True the
      host sort, False the plain sort; None (the default) the plain sort where the workers keep a
      compilation cache, else their own setting. The host sort runs faster but keeps the large
      programs out of the cache, so every run compiles them again; a sweep's stage-2 runs finish
      sooner with the plain sort and a warm cache (``benchmarks/bench_sweep_sort.py``). Either
      gives the same results.
    - ``progress``: called as ``progress(done, total, phase)`` once before the first run and after each run.

    **Returns:** One row per run, in the sweep's order, as in ``sweep.json``: ``run``, ``status`` (``ok``,
    ``skipped`` = finished earlier, ``reused`` = copied from another folder's finished run, ``failed``),
    ``scene``, ``policy``, ``seed``, ``w2_mean``, ``w2_joint``, ``wall_s``, ``mask_empty_steps``,
    ``stage2_steps``, ``stage1_from`` (the run whose stage 1 it started from: a run name of this
    sweep, or the path of another sweep's run; for a reused run, the run it was copied from), ``error``. Raises :class:`SweepError` for bad arguments,
    before any run.
    """
    sweep = _checked(sweep, backend, jobs, address, executor)
    if not isinstance(compile_cache, (bool, str, os.PathLike)):
        raise SweepError(f"compile_cache must be True, False or a folder, got {compile_cache!r}")
    if executor is not None and not isinstance(compile_cache, bool):
        raise SweepError("compile_cache applies to the sweep's own workers, not to a given executor")
    if executor is not None and host_sort is not None:
        raise SweepError("host_sort applies to the sweep's own workers, not to a given executor")
    if not isinstance(compile_cache, bool) and Path(compile_cache).exists() and not Path(compile_cache).is_dir():
        raise SweepError(f"compile_cache {compile_cache} exists and is not a directory")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SweepError(f"output {out} exists and is not a directory")
    sources = _stage1_folders(stage1_from, out)
    progress = progress or (lambda done, total, phase: None)
    reused = _finished_twins(sweep, out, sources) if sources else {}
    for name, twin in reused.items():
        _reuse(twin, out / name, dump_experiment_config(sweep.run(name).config))
    plan = _Plan(sweep, out, sources)
    total, done = len(sweep.runs), plan.finished_earlier
    plan.write_summary()
    foreign = f", {plan.foreign_sources} from {'another folder' if len(sources) == 1 else 'other folders'}" if sources else ""
    foreign += f", {len(reused)} reused from {'it' if len(sources) == 1 else 'them'}" if reused else ""
    progress(done, total, f"{total} runs, {done} finished earlier, {len(plan.groups)} stage-1 groups{foreign} ({backend}, {jobs} at once)")
    if done == total:
        return plan.ordered_rows()
    x64 = None
    if "jax" in sys.modules:
        x64 = bool(sys.modules["jax"].config.jax_enable_x64)
    cache = None
    if compile_cache is not False and executor is None:
        cache = str(_cache_folder(compile_cache, out, _configured_cache()).resolve())
    be = _LocalBackend(jobs, executor, pin_cpus) if backend == "local" else _RayBackend(address)
    settings = {"x64": x64, "compile_cache": cache, "host_sort": _workers_sort(host_sort, cache)}
    with _terminate_as_interrupt():
        _schedule(plan, be, jobs, force, settings, progress)
    plan.write_summary()
    return plan.ordered_rows()


@contextlib.contextmanager
def _terminate_as_interrupt():
    """While the sweep runs, SIGTERM (``kill``, a scheduler's time limit) stops it as Ctrl-C does.

    Without it the sweep's process would end at once and leave its workers running, writing to
    run directories that a rerun would write to as well. In the main thread only (signals).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _stage1_folders(stage1_from, out: Path) -> list[Path]:
    """The other sweeps' folders that ``stage1_from`` names, checked to be existing folders other than ``out``."""
    folders = [stage1_from] if isinstance(stage1_from, (str, os.PathLike)) else list(stage1_from)
    checked = []
    for f in map(Path, folders):
        if not f.is_dir():
            raise SweepError(f"stage1_from {f}: not a folder")
        if f.resolve() == out.resolve():
            raise SweepError(f"stage1_from {f}: this sweep's own output folder (its stage 1 is shared anyway)")
        checked.append(f.absolute())  # absolute: a task's source is ``out / source``
    return checked


def _foreign_stage1(folders: Sequence[Path]) -> dict[str, Path]:
    """Run directories in ``folders`` with a finished stage 1, by their :func:`stage1_key` (the first found)."""
    from .experiment import load_run_config, rundir

    found: dict[str, Path] = {}
    for folder in folders:
        for run_dir in sorted(p for p in folder.iterdir() if (p / rundir.CONFIG_FILE).is_file()):
            try:  # read as recorded: another sweep's files are not rewritten (upgrade_record)
                config = load_run_config(run_dir / rundir.CONFIG_FILE)
            except (OSError, ValueError):  # a record this code cannot read is no source
                continue
            if _stage1_done(run_dir, config):
                found.setdefault(stage1_key(config), run_dir)
    return found


#: What a reused run's directory receives from its twin beside its ``config.toml`` (the small record; never maps, frames or state).
REUSED_ENTRIES = ("metrics.json", "steps.jsonl", "plots")
#: The file in a reused run's directory that names the run it was copied from.
REUSED_FILE = "reused_from.txt"


def _finished_twins(sweep: Sweep, out: Path, folders: Sequence[Path]) -> dict[str, Path]:
    """The runs not started in ``out`` whose config equals a finished run's in ``folders``: name -> that run.

    A twin is a run directory there with a ``metrics.json`` whose recorded config, read as this
    code reads it (:func:`~raem_jax.experiment.load_run_config`, its file left as it is), dumps to
    the run's config text; the first found, folders in the order given.
    """
    from .experiment import load_run_config, rundir

    pending = {dump_experiment_config(r.config): r.name for r in sweep.runs if not (out / r.name).exists()}
    twins: dict[str, Path] = {}
    for folder in folders if pending else ():
        for run_dir in sorted(p for p in folder.iterdir() if (p / rundir.METRICS_FILE).is_file()):
            try:
                text = dump_experiment_config(load_run_config(run_dir / rundir.CONFIG_FILE))
                rundir.read_metrics(run_dir)
            except (OSError, ValueError, rundir.RunDirError):  # a record this code cannot read is no twin
                continue
            if text in pending:
                twins[pending.pop(text)] = run_dir
    return twins


def _reuse(twin: Path, run_dir: Path, config_text: str) -> None:
    """Copy ``twin``'s record (:data:`REUSED_ENTRIES`) into ``run_dir`` with ``config_text`` as its ``config.toml``
    (today's form, as the run would write it), made beside it and renamed into place so that a run directory is whole or absent."""
    from .experiment import rundir

    tmp = run_dir.with_name(f".{run_dir.name}.reuse")
    shutil.rmtree(tmp, ignore_errors=True)  # left by a copy that was killed: the run directory was never made
    tmp.mkdir(parents=True)
    try:
        for entry in REUSED_ENTRIES:
            src = twin / entry
            if src.is_dir():
                shutil.copytree(src, tmp / entry)
            elif src.is_file():
                shutil.copy2(src, tmp / entry)
        atomic_write_text(tmp / rundir.CONFIG_FILE, config_text)
        atomic_write_text(tmp / REUSED_FILE, f"{twin}\n")
        tmp.rename(run_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def plan_sweep(sweep: Sweep | str | os.PathLike, out_dir, *, stage1_from: str | os.PathLike | Sequence[str | os.PathLike] = ()) -> list[dict]:
    """What :func:`run_sweep` would do with these arguments now, without running or writing anything.

    **Arguments:** as :func:`run_sweep`'s.

    **Returns:** One row per run, in the sweep's order: ``run``, ``scene``, ``policy``, ``seed``,
    ``action`` and ``source``. Actions: ``finished`` (finished earlier: skipped), ``reuse`` (copied
    from ``source``, another folder's finished run of the same config), ``stage 2`` (starts stage 2
    from ``source``'s stage 1: a run name of this sweep, or another folder's run directory) and
    ``full`` (runs stage 1 too, for its group). As planned: should a ``full`` run fail before its
    stage 1 is done, the sweep runs the group's next run in full instead.
    """
    sweep = load_sweep(sweep) if not isinstance(sweep, Sweep) else sweep
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise SweepError(f"output {out} exists and is not a directory")
    folders = _stage1_folders(stage1_from, out)
    twins = _finished_twins(sweep, out, folders) if folders else {}
    plan = _Plan(sweep, out, folders, upgrade=False)
    action: dict[str, tuple[str, str | None]] = {}
    for key, members in plan.groups.items():
        src = plan.source[key]
        pending = [m for m in plan.pending(members) if m.name not in twins]
        if src is None and pending:
            src = pending[0].name
            action[src] = ("full", None)
        for m in pending:
            action.setdefault(m.name, ("stage 2", str(src)))
    rows = []
    for r in sweep.runs:
        row = plan.rows[r.name]
        if r.name in twins:
            what = ("reuse", str(twins[r.name]))
        elif row["status"] in ("skipped", "reused"):
            what = ("finished", row["stage1_from"])
        else:
            what = action[r.name]
        rows.append({k: row[k] for k in ("run", "scene", "policy", "seed")} | {"action": what[0], "source": what[1]})
    return rows


def _checked(sweep, backend: str, jobs, address, executor) -> Sweep:
    """The sweep (loaded from its file when a path is given), after checking the run arguments."""
    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep)
    if backend not in BACKENDS:
        raise SweepError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise SweepError(f"jobs must be a positive integer, got {jobs!r}")
    if address is not None and backend != "ray":
        raise SweepError("address applies to the ray backend only")
    if executor is not None and backend != "local":
        raise SweepError("executor applies to the local backend only")
    if backend == "ray":
        _import_ray()
    return sweep


class _Plan:
    """What a sweep has to do: each run's config text and summary row, the finished runs, the stage-1 groups."""

    def __init__(self, sweep: Sweep, out: Path, stage1_folders: Sequence[Path] = (), upgrade: bool = True):
        self.sweep, self.out, self.t0, self.upgrade = sweep, out, time.perf_counter(), upgrade
        self.texts = {r.name: dump_experiment_config(r.config) for r in sweep.runs}
        self.rows = {
            r.name: {"run": r.name, "status": "pending", "scene": r.config.scene.name or Path(r.config.scene.mesh).stem,
                     "policy": r.config.policy.name, "seed": r.config.seed, "stage1_from": None, "error": None}
            for r in sweep.runs
        }  # fmt: skip
        for r in sweep.runs:
            m = _finished(out / r.name, r.config, self.texts[r.name], upgrade)
            if m is not None:
                self.rows[r.name].update(status="skipped", **_metrics_fields(m), wall_s=(m.wall_s or {}).get("run"))
                with contextlib.suppress(OSError):  # a record copied from another folder's run says which
                    twin = (out / r.name / REUSED_FILE).read_text().strip()
                    self.rows[r.name].update(status="reused", stage1_from=twin)
        # groups of one stage 1, in order of first appearance; each group's stage-1 source (a run that has it)
        self.groups: dict[str, list[SweepRun]] = {}
        for r in sweep.runs:
            self.groups.setdefault(stage1_key(r.config), []).append(r)
        # a source is a run name of this sweep, or another sweep's run directory (a Path)
        self.source: dict[str, str | Path | None] = {
            key: next((m.name for m in members if self.has_stage1(m)), None) for key, members in self.groups.items()
        }
        if stage1_folders and None in self.source.values():
            foreign = _foreign_stage1(stage1_folders)
            self.source = {key: src if src is not None else foreign.get(key) for key, src in self.source.items()}

    @property
    def foreign_sources(self) -> int:
        """Stage-1 groups that start from another sweep's run."""
        return sum(isinstance(src, Path) for src in self.source.values())

    @property
    def finished_earlier(self) -> int:
        return sum(row["status"] in ("skipped", "reused") for row in self.rows.values())

    def has_stage1(self, run: SweepRun) -> bool:
        return _has_stage1(self.out / run.name, run.config, self.texts[run.name], self.upgrade)

    def pending(self, members: Sequence[SweepRun]) -> list[SweepRun]:
        return [m for m in members if self.rows[m.name]["status"] == "pending"]

    def ordered_rows(self) -> list[dict]:
        return [self.rows[r.name] for r in self.sweep.runs]

    def write_summary(self) -> None:
        """Rewrite ``sweep.json`` and ``sweep.csv`` atomically."""
        ordered = self.ordered_rows()
        doc = {"sweep": str(self.sweep.path) if self.sweep.path else None, "base": str(self.sweep.base),
               "wall_s": time.perf_counter() - self.t0, "runs": ordered}  # fmt: skip
        self.out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.out / SUMMARY_JSON, dumps(doc, indent=1) + "\n")  # non-finite W2 as "inf" / "nan"
        atomic_write_text(self.out / SUMMARY_CSV, _csv_text(ordered))


def _schedule(plan: _Plan, be, jobs: int, force: bool, settings: dict, progress) -> None:
    """Run the plan's pending runs on the backend ``be``, at most ``jobs`` at once, a group's stage 1 first.

    The first run of a group without a stage-1 source runs alone; once it has finished stage 1 the
    group's other runs start from it, ahead of later groups' runs (so that a sweep stopped part
    way holds whole groups). Interrupted, it stops the running runs (they resume on a rerun).
    ``settings``: the workers' JAX settings (``x64``, ``compile_cache``, ``host_sort``) that every task carries.
    """
    out, rows, texts = plan.out, plan.rows, plan.texts
    total, done = len(plan.sweep.runs), plan.finished_earlier

    def task(run: SweepRun, stage1_from: str | Path | None) -> dict:
        return {"name": run.name, "config": texts[run.name], "out": str(out / run.name),
                "stage1_from": str(out / stage1_from) if stage1_from else None, "force": force, **settings}  # fmt: skip

    # (run, stage-1 source: a run name, or another sweep's run directory, which `out /` leaves as it is)
    ready: list[tuple[SweepRun, str | Path | None]] = []
    waiting: dict[str, list[SweepRun]] = {}  # a running leader's name -> its group's other runs
    for key, members in plan.groups.items():
        members = plan.pending(members)
        if not members:
            continue
        if plan.source[key] is not None:
            ready += [(m, plan.source[key] if m.name != plan.source[key] else None) for m in members]
        else:
            ready.append((members[0], None))
            waiting[members[0].name] = members[1:]

    running: dict[object, SweepRun] = {}
    try:
        while ready or running:
            while ready and len(running) < jobs:
                run, src = ready.pop(0)
                rows[run.name].update(status="running", stage1_from=str(src) if src else None)
                running[be.submit(task(run, src))] = run
            be.balance(len(running))
            for handle in be.wait(list(running)):
                run = running.pop(handle)
                res = be.result(handle)
                tb = res.pop("traceback", None)
                rows[run.name].update(res)
                if tb:
                    atomic_write_text(out / ERRORS_DIR / f"{run.name}.txt", tb)
                done += 1
                if run.name in waiting:
                    followers = waiting.pop(run.name)
                    src = run.name if plan.has_stage1(run) else None
                    # a finished group's runs go first: a sweep stopped part way holds whole groups
                    if src is None and followers:  # no stage 1 to share: the next runs it for the rest
                        ready.insert(0, (followers[0], None))
                        waiting[followers[0].name] = followers[1:]
                    else:
                        ready[:0] = [(f, src) for f in followers]
                plan.write_summary()
                what = res["status"] if res["status"] != "failed" else f"failed ({res.get('error')})"
                w2 = f", W2 mean {res['w2_mean']:.4f}" if isinstance(res.get("w2_mean"), float) else ""
                progress(done, total, f"{run.name}: {what}{w2} ({res.get('wall_s') or 0:.0f} s)")
    except BaseException as e:  # interrupted: stop the running runs (they resume on a rerun)
        be.abort(list(running))
        if isinstance(e, KeyboardInterrupt):  # the summary says where the sweep stopped
            for run in running.values():
                rows[run.name].update(status="interrupted")
            plan.write_summary()
        raise
    be.close()
