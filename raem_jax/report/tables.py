"""Collecting run directories, the statistics and Tables I and II as rows (``raem_jax.report``)."""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..experiment import load_run_config, stage1_key
from ..experiment.records import RunMetrics
from ..policies import BETA1, get_policy, policy_names

__all__ = [
    "ABSENT", "CRITICAL_CLEARANCE", "FLOOR", "METRICS", "PAIRS", "STAGE2_BASELINES", "ReportRun", "as_float", "collect_runs", "column_of", "mean_ci",
    "paired_comparison", "per_run_table", "raem_column", "scenes_of", "stage2_table", "table1", "table2", "table2_columns", "TABLE2_REFERENCE", "PHASES", "wall_table",
    "stage1_disagreements", "usable_runs",
]

#: Table I: (baseline policy, RaEM policy) pairs, and the floor.
PAIRS = (("fisherrf", "raem_fisherrf"), ("ray_entropy", "raem_ray_entropy"))
FLOOR = "random"
#: Table II's columns, in order.
TABLE2 = (
    *(f"uniform_radius r={r:g}" for r in (3, 2, 1, 0.5, 0.1)),
    *(f"raem_fisherrf b1={b:g}" for b in (0.2, 0.5, 1, 2, 3)),
    "expected_distance",
)
#: Table II's paired reference: RaEM-FisherRF with the paper's beta1 (and beta2 = 1).
TABLE2_REFERENCE = f"raem_fisherrf b1={BETA1:g}"
METRICS = ("w2_mean", "w2_joint")
#: A waypoint is critical when its true clearance d_hat_k is at most this (m): the stage-2 table's waypoint classes.
CRITICAL_CLEARANCE = 0.3
#: The stage-2 table's paired baselines: every column's final W2 against the paper's pair, random and
#: this project's ``risk_eig`` (those that ran).
STAGE2_BASELINES = ("fisherrf", "raem_fisherrf", "random", "risk_eig")
ABSENT = "–"


@dataclasses.dataclass(frozen=True)
class ReportRun:
    """One run directory as the report sees it: where, what ran (scene, column, seed), how it ended."""

    path: Path
    scene: str | None
    policy: str | None
    column: str | None
    seed: int | None
    status: str  # "ok", "failed", "unfinished", "non-finite"
    metrics: RunMetrics | None = None
    error: str | None = None
    config_text: str | None = None


def column_of(config_table: dict) -> str:
    """The report's column of a run from its parsed ``config.toml``: the configured policy's
    :attr:`~raem_jax.policies.Policy.column` (its name, then its parameters); the bare name for a
    policy this process has not registered."""
    name = config_table.get("policy", {}).get("name", "raem_fisherrf")
    if name not in policy_names():
        return name
    try:
        return load_run_config(config_table).policy.policy().column
    except ValueError:
        return name


def as_float(x) -> float:
    if isinstance(x, str):  # run directories write non-finite floats as strings
        return float(x)
    return float(x) if x is not None else math.nan


def _run_from_dir(d: Path) -> ReportRun:
    text = (d / "config.toml").read_text()
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        return ReportRun(d, None, None, None, None, "failed", error=f"config.toml is not valid TOML: {e}")
    scene = doc.get("scene", {})
    policy = doc.get("policy", {}).get("name", "raem_fisherrf")
    column = column_of(doc)
    scene_name = scene.get("name") or (Path(scene["mesh"]).stem if "mesh" in scene else "default")
    seed = doc.get("seed", 0)
    mfile = d / "metrics.json"
    if not mfile.is_file():
        return ReportRun(d, scene_name, policy, column, seed, "unfinished", config_text=text)
    try:
        m = RunMetrics.from_dict(json.loads(mfile.read_text()))
    except json.JSONDecodeError as e:
        return ReportRun(d, scene_name, policy, column, seed, "failed", error=f"metrics.json is not valid JSON: {e}", config_text=text)
    except (TypeError, ValueError) as e:
        return ReportRun(d, scene_name, policy, column, seed, "failed", error=f"metrics.json: {e}", config_text=text)
    scene_name = m.scene or scene_name
    if not all(math.isfinite(as_float(getattr(m, k))) for k in METRICS):
        return ReportRun(d, scene_name, policy, column, seed, "non-finite", m, config_text=text)
    return ReportRun(d, scene_name, policy, column, seed, "ok", m, config_text=text)


def collect_runs(dirs: Sequence) -> list[ReportRun]:
    """Every run under ``dirs`` (run directories, or folders holding them at any depth), in path order.

    **Arguments:**

    - ``dirs``: sweep output directories or run directories.

    **Returns:** One :class:`ReportRun` per run directory (a folder with ``config.toml``), plus one per run
    that a ``sweep.json`` lists as failed without a run directory. Raises ``ValueError`` for a
    path that is not a directory or holds no run.
    """
    runs: list[ReportRun] = []
    seen: set[Path] = set()
    for top in map(Path, dirs):
        if not top.is_dir():
            raise ValueError(f"{top}: not a directory")
        found = [top / "config.toml"] if (top / "config.toml").is_file() else sorted(top.rglob("config.toml"))
        errors = {}
        for sj in [top / "sweep.json", *sorted(top.rglob("sweep.json"))]:
            if sj.is_file() and sj not in seen:
                seen.add(sj)
                try:
                    for row in json.loads(sj.read_text()).get("runs", []):
                        errors[(sj.parent / row["run"]).resolve()] = row
                except (json.JSONDecodeError, KeyError, AttributeError, TypeError):
                    pass
        dirs_found = {c.parent.resolve() for c in found}
        if not found and not errors:
            raise ValueError(f"{top}: holds no run directory (no config.toml) and no sweep.json")
        for c in found:
            d = c.parent
            if d.resolve() in seen:
                continue
            seen.add(d.resolve())
            run = _run_from_dir(d)
            row = errors.get(d.resolve())
            if run.status == "unfinished" and row and row.get("status") == "failed":
                run = dataclasses.replace(run, status="failed", error=row.get("error"))
            runs.append(run)
        for d, row in errors.items():
            if d not in dirs_found and row.get("status") == "failed" and d not in seen:
                seen.add(d)
                runs.append(ReportRun(d, row.get("scene"), row.get("policy"), None, row.get("seed"), "failed", error=row.get("error")))
    return runs


# ------------------------------------------------------------------------------------ statistics
def mean_ci(x) -> dict:
    """``n``, ``mean`` and the 95 % Student-t half-width ``ci`` (None for n < 2) of the values ``x``."""
    from scipy import stats

    x = np.asarray(x, np.float64)
    n = len(x)
    if n == 0:
        return {"n": 0, "mean": None, "ci": None}
    mean = float(x.mean())
    ci = float(stats.t.ppf(0.975, n - 1) * x.std(ddof=1) / math.sqrt(n)) if n > 1 else None
    return {"n": n, "mean": mean, "ci": ci}


def paired_comparison(base, raem) -> dict:
    """The paired comparison of equal-length ``base`` and ``raem`` values (module docstring).

    **Returns:** ``n``, ``diff`` (mean of ``base - raem``), ``diff_ci`` (95 % half-width), ``p`` (two-sided
    paired t-test; None for n < 2 or zero spread), ``wins`` (pairs with ``raem < base``),
    ``reduction_pct`` (``100 diff / mean(base)``).
    """
    from scipy import stats

    b, r = np.asarray(base, np.float64), np.asarray(raem, np.float64)
    d = mean_ci(b - r)
    p = None
    if len(b) > 1:
        with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # scipy's note on (nearly) equal differences
            pv = float(stats.ttest_rel(b, r).pvalue)
        p = pv if math.isfinite(pv) else None
    red = 100.0 * d["mean"] / float(b.mean()) if len(b) and b.mean() != 0 else None
    return {"n": d["n"], "diff": d["mean"], "diff_ci": d["ci"], "p": p, "wins": int(np.sum(r < b)), "reduction_pct": red}


def usable_runs(runs: Sequence[ReportRun]) -> tuple[list[ReportRun], list[str]]:
    """The ok runs with one per (scene, column, seed) (the first), and notes on conflicting duplicates."""
    keep, notes, by_key = [], [], {}
    for r in runs:
        if r.status != "ok":
            continue
        key = (r.scene, r.column, r.seed)
        if key in by_key:
            if by_key[key].config_text != r.config_text:
                notes.append(f"{r.path} repeats scene {r.scene}, {r.column}, seed {r.seed} with another config; "
                             f"{by_key[key].path} is used")
            continue
        by_key[key] = r
        keep.append(r)
    return keep, notes


def stage1_disagreements(runs: Sequence[ReportRun]) -> list[str]:
    """Notes on the runs that share a stage-1 config but not its result: their W2 after stage 1 differs.

    Runs whose configs differ only in stage 2 run the same stage 1 (a sweep runs it once and the
    others start from it), and the tables pair them as one map. A stage 1 run again (on another
    machine, or with other code: XLA's CPU code is not bitwise the same across machines) gives a
    close but not bitwise equal map, and such pairs then mix two maps. They stay in the tables;
    each group is noted with its spread.
    """
    groups: dict[str, list[ReportRun]] = {}
    for r in runs:
        if r.status != "ok" or r.metrics.w2_mean_after_stage1 is None:
            continue
        try:
            key = stage1_key(load_run_config(r.config_text))
        except ValueError:  # a policy this process has not registered: its stage 1 is not known here
            continue
        groups.setdefault(key, []).append(r)
    notes = []
    for rs in groups.values():
        after = {as_float(r.metrics.w2_mean_after_stage1) for r in rs}
        if len(after) > 1:
            notes.append(f"{len(rs)} runs of scene {rs[0].scene}, seed {rs[0].seed} share a stage-1 config but not its W2 "
                         f"({min(after):.6g} to {max(after):.6g} after stage 1: the stage 1 ran more than once); their pairs mix "
                         f"{len(after)} stage-1 maps: " + ", ".join(f"`{r.path.name}`" for r in rs))
    return notes


def scenes_of(runs) -> list[str]:
    return list(dict.fromkeys(r.scene for r in runs))


def _values(runs, scene, column, metric) -> dict:
    """seed -> value of ``metric`` for the runs of ``column`` on ``scene`` (None: every scene)."""
    return {(r.scene, r.seed): as_float(getattr(r.metrics, metric)) for r in runs if r.column == column and (scene is None or r.scene == scene)}


def raem_column(runs, policy: str) -> str | None:
    """Table I's RaEM column: the paper's beta1 = 0.2 (beta2 = 1) when it ran, else the one with most runs."""
    counts: dict[str, int] = {}
    for r in runs:
        if r.policy == policy:
            counts[r.column] = counts.get(r.column, 0) + 1
    paper = get_policy(policy).column if policy in policy_names() else policy  # the defaults are the paper's
    if paper in counts or not counts:
        return paper
    return max(sorted(counts), key=lambda c: counts[c])


def table1(runs: Sequence[ReportRun]) -> list[dict]:
    """Table I's rows: per metric, scene (then ``overall``) and pair, the baseline, RaEM and floor statistics.

    **Arguments:**

    - ``runs``: from :func:`collect_runs` (only ``ok`` runs count; one per scene, column and seed).

    **Returns:** Dicts with ``metric``, ``scene``, ``baseline``, ``raem`` (column names), ``baseline_stats``
    and ``raem_stats`` and ``random_stats`` (:func:`mean_ci`), ``paired``
    (:func:`paired_comparison`, or None without pairs).
    """
    ok, _ = usable_runs(runs)
    rows = []
    for metric in METRICS:
        for scene in [*scenes_of(ok), None]:
            for base, raem_policy in PAIRS:
                raem = raem_column(ok, raem_policy)
                b, r = _values(ok, scene, base, metric), _values(ok, scene, raem, metric)
                keys = [k for k in b if k in r]
                rows.append({
                    "metric": metric,
                    "scene": scene or "overall",
                    "baseline": base,
                    "raem": raem,
                    "baseline_stats": mean_ci(list(b.values())),
                    "raem_stats": mean_ci(list(r.values())),
                    "random_stats": mean_ci(list(_values(ok, scene, FLOOR, metric).values())),
                    "paired": paired_comparison([b[k] for k in keys], [r[k] for k in keys]) if keys else None,
                })
    return rows


def table2_columns(runs) -> list[str]:
    extra = sorted({r.column for r in runs if r.policy in ("uniform_radius", "raem_fisherrf", "expected_distance")} - set(TABLE2))
    return [*TABLE2, *extra]


def table2(runs: Sequence[ReportRun]) -> list[dict]:
    """Table II's rows: per column (:data:`TABLE2`, then any other radius or beta1 that ran) and scene (then ``overall``).

    Every column is also compared, paired by scene and seed, with RaEM at the paper's beta1
    (:data:`TABLE2_REFERENCE`): the runs of one scene and seed share their stage 1, so the pairs
    differ only in the stage-2 radius.

    **Returns:** Dicts with ``column``, ``scene``, ``w2_mean`` and ``w2_joint`` (:func:`mean_ci`),
    ``empty_steps`` and ``stage2_steps`` (summed over the runs; None without runs),
    ``runs_with_empty`` (runs with at least one empty mask) and ``paired``
    (:func:`paired_comparison` of the column's W2 mean as the baseline against the reference
    column's; None for the reference itself or without pairs).
    """
    ok, _ = usable_runs(runs)
    rows = []
    for column in table2_columns(ok):
        for scene in [*scenes_of(ok), None]:
            sel = [r for r in ok if r.column == column and (scene is None or r.scene == scene)]
            b, r = _values(ok, scene, column, "w2_mean"), _values(ok, scene, TABLE2_REFERENCE, "w2_mean")
            keys = [k for k in b if k in r] if column != TABLE2_REFERENCE else []
            rows.append({
                "column": column,
                "scene": scene or "overall",
                **{m: mean_ci([as_float(getattr(r.metrics, m)) for r in sel]) for m in METRICS},
                "empty_steps": sum(len(r.metrics.mask_empty_steps or []) for r in sel) if sel else None,
                "stage2_steps": sum(len(r.metrics.mask_sizes_stage2 or []) for r in sel) if sel else None,
                "runs_with_empty": sum(bool(r.metrics.mask_empty_steps) for r in sel) if sel else None,
                "paired": paired_comparison([b[k] for k in keys], [r[k] for k in keys]) if keys else None,
            })
    return rows


def _diagnostic(policy: str | None) -> bool:
    """Whether ``policy`` is a registered diagnostic (the oracle ceiling), reported apart."""
    return policy in policy_names() and get_policy(policy).diagnostic


def _aim(run: ReportRun) -> str:
    """The candidate heading rules of a run, ``stage 1 / stage 2`` (runs before the option: aimed)."""
    aim = run.metrics.aim or {"stage1": "anchor", "stage2": "anchor"}
    return f"{aim['stage1']} / {aim['stage2']}"


def _stage2_runs(runs: Sequence[ReportRun]) -> tuple[list[ReportRun], list[str]]:
    """The usable runs that recorded a stage 1 (a W2 after it), and their columns in order (diagnostics last)."""
    ok, _ = usable_runs(runs)
    ok = [r for r in ok if r.metrics.w2_mean_after_stage1 is not None]
    columns = sorted(dict.fromkeys(r.column for r in ok), key=lambda c: _diagnostic(next(r.policy for r in ok if r.column == c)))
    return ok, columns


def stage2_table(runs: Sequence[ReportRun]) -> list[dict]:
    """What stage 2 did per column, every scene pooled, with the share of the oracle's gain.

    For a run, the stage-2 gain is ``W2 after stage 1 - final W2`` (positive: stage 2 lowered it).
    A column's share of the oracle's gain pools the runs that have an oracle run of the same scene
    and seed (one shared stage 1): ``sum(gain) / sum(oracle gain)``.

    **Returns:** One dict per column (diagnostics last): ``column``, ``diagnostic``, ``aim`` (the heading
    rules that ran, ``stage 1 / stage 2``), ``after_stage1`` and ``final`` (:func:`mean_ci` of
    the W2 mean), ``gain`` (:func:`mean_ci` of the per-run gain), ``oracle_share`` (None without
    oracle pairs) and ``oracle_pairs``, ``empty_steps``, ``unseen_steps`` and ``stage2_steps``
    (summed), ``floor_scored`` (waypoints whose final AV@R-closest Gaussian is a floor splat, summed),
    ``per_view`` (the mean over the runs of the W2 mean after each step; None when they differ in steps),
    ``coverage`` (:func:`mean_ci` of the final coverage of the obstacle surface near the path), and
    ``critical`` and ``rest`` (:func:`mean_ci` over the runs of a run's mean final W2 over its waypoints
    with a true clearance of at most :data:`CRITICAL_CLEARANCE`, and over the others; runs without
    such waypoints are left out of that class), ``by_scene`` (scene -> :func:`mean_ci` of the final W2), ``against``: for each of :data:`STAGE2_BASELINES` that ran, the :func:`paired_comparison` of its
    final W2 with this column's over their common scene-seeds (positive: this column lower).
    """
    ok, columns = _stage2_runs(runs)
    oracle = {}
    for r in ok:
        if _diagnostic(r.policy):
            oracle[(r.scene, r.seed)] = as_float(r.metrics.w2_mean_after_stage1) - as_float(r.metrics.w2_mean)
    finals = {c: {(r.scene, r.seed): as_float(r.metrics.w2_mean) for r in ok if r.column == c} for c in columns}
    baselines = [c for c in (raem_column(ok, p) if p.startswith("raem_") else p for p in STAGE2_BASELINES) if c in finals]
    rows = []
    for column in columns:
        sel = [r for r in ok if r.column == column]
        against = {}
        for b in baselines:
            keys = [k for k in finals[column] if k in finals[b]]
            if b != column and keys:
                against[b] = paired_comparison([finals[b][k] for k in keys], [finals[column][k] for k in keys])
        s1 = [as_float(r.metrics.w2_mean_after_stage1) for r in sel]
        final = [as_float(r.metrics.w2_mean) for r in sel]
        gains = {(r.scene, r.seed): a - b for r, a, b in zip(sel, s1, final)}
        pairs = [k for k in gains if k in oracle]
        total = sum(oracle[k] for k in pairs)
        rows.append({
            "column": column,
            "diagnostic": _diagnostic(sel[0].policy),
            "aim": ", ".join(sorted({_aim(r) for r in sel})),
            "after_stage1": mean_ci(s1),
            "final": mean_ci(final),
            "gain": mean_ci(list(gains.values())),
            "oracle_share": sum(gains[k] for k in pairs) / total if pairs and total != 0 else None,
            "oracle_pairs": len(pairs),
            "empty_steps": sum(len(r.metrics.mask_empty_steps or []) for r in sel),
            "unseen_steps": sum(len(r.metrics.mask_unseen_steps or []) for r in sel),
            "stage2_steps": sum(len(r.metrics.mask_sizes_stage2 or []) for r in sel),
            "floor_scored": sum(len(r.metrics.floor_scored or []) for r in sel),
            "per_view": _per_view(sel),
            "coverage": mean_ci([as_float(r.metrics.coverage) for r in sel if r.metrics.coverage is not None]),
            **_waypoint_classes(sel),
            "by_scene": {sc: mean_ci([v for (s_, _), v in finals[column].items() if s_ == sc]) for sc in scenes_of(sel)},
            "against": against,
        })
    return rows


def per_run_table(runs: Sequence[ReportRun]) -> dict:
    """Every scene-seed's final W2 per stage-2 column, with RaEM-FisherRF's mask and its coverage.

    **Returns:** A dict with ``columns`` (in :func:`stage2_table`'s order) and ``rows``, one per
    ``(scene, seed)`` in scene order, then seed: ``scene``, ``seed``, ``after_stage1`` (the W2 mean
    after stage 1 of the first run of the scene-seed), ``final`` (column -> its final W2 mean, the
    columns that ran), ``mask`` (RaEM-FisherRF's paper mask size |M(p)| on each stage-2 step's map,
    None without that run) and ``seen`` (how many of each step's candidates saw its mask; None
    entries for an empty mask).
    """
    ok, columns = _stage2_runs(runs)
    raem = raem_column(ok, "raem_fisherrf")
    order = {s: i for i, s in enumerate(scenes_of(ok))}
    by: dict[tuple, list[ReportRun]] = {}
    for r in ok:
        by.setdefault((r.scene, r.seed), []).append(r)
    rows = []
    for (scene, seed), sel in sorted(by.items(), key=lambda kv: (order[kv[0][0]], kv[0][1])):
        masked = next((r for r in sel if r.column == raem), None)
        rows.append({
            "scene": scene,
            "seed": seed,
            "after_stage1": as_float(sel[0].metrics.w2_mean_after_stage1),
            "final": {r.column: as_float(r.metrics.w2_mean) for r in sel},
            "mask": masked.metrics.raem_mask_sizes_paper_stage2 if masked else None,
            "seen": masked.metrics.mask_seen_stage2 if masked else None,
        })
    return {"columns": columns, "rows": rows}


#: The phases of a run's ``wall_s`` that the wall-time table lists, in order.
PHASES = ("sample", "score", "oracle", "capture", "fit", "evaluate")


def wall_table(runs: Sequence[ReportRun]) -> list[dict]:
    """Wall time per column: ``column``, ``run`` (:func:`mean_ci` of ``wall_s["run"]``, the run's own
    process time, s) and, per phase of :data:`PHASES`, the mean over the runs of its time summed over
    the run's steps (a stage 1 shared from another run counts with the time it took there)."""
    ok, _ = usable_runs(runs)
    rows = []
    for column in dict.fromkeys(r.column for r in ok):
        walls = [r.metrics.wall_s for r in ok if r.column == column and r.metrics.wall_s]
        if not walls:
            continue
        rows.append({
            "column": column,
            "run": mean_ci([as_float(w["run"]) for w in walls if "run" in w]),
            **{p: float(np.mean([as_float(w.get(p, 0.0)) for w in walls])) for p in PHASES},
        })
    return rows


def _waypoint_classes(runs: Sequence[ReportRun]) -> dict:
    """``critical`` and ``rest``: :func:`mean_ci` over ``runs`` of each run's mean W2 over its waypoints of that class."""
    out = {"critical": [], "rest": []}
    for r in runs:
        w2 = np.asarray([as_float(x) for x in (r.metrics.w2_per_waypoint or [])], np.float64)
        d_hat = np.asarray([as_float(x) for x in (r.metrics.d_hat or [])], np.float64)
        if len(w2) == 0 or len(w2) != len(d_hat):
            continue
        critical = d_hat <= CRITICAL_CLEARANCE
        for key, sel in (("critical", critical), ("rest", ~critical)):
            if sel.any():
                out[key].append(float(w2[sel].mean()))
    return {k: mean_ci(v) for k, v in out.items()}


def _per_view(runs: Sequence[ReportRun]) -> list[float] | None:
    """The mean over ``runs`` of the W2 mean after each step (None when their step counts differ)."""
    steps = [[as_float(x) for x in (r.metrics.w2_mean_per_step or [])] for r in runs]
    if not steps or len({len(x) for x in steps}) != 1 or not steps[0]:
        return None
    return np.mean(np.asarray(steps, np.float64), axis=0).tolist()
