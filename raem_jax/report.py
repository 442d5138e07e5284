"""The report of a sweep (SPEC 9, 11): Tables I and II with confidence intervals, CSV, Markdown and plots.

:func:`collect_runs` reads run directories (``config.toml`` + ``metrics.json``; a sweep's
``sweep.json`` for the runs that failed before writing one) from any number of sweep or run
directories; :func:`write_report` writes the tables and plots and one ``report.md`` linking them.
Nothing here runs an experiment.

A run's **column** is its policy, with the parameter that the ablation varies: ``fisherrf``,
``ray_entropy``, ``random``, ``expected_distance``; ``uniform_radius r=R``; ``raem_fisherrf b1=B``
and ``raem_ray_entropy b1=B`` (``,b2=C`` added when beta2 is not 1).

Statistics, for the values ``x_1 .. x_n`` of one column on one scene (one per seed), or on all
scenes (``overall``: every scene and seed):

- mean ``m = (1/n) sum x_i`` and the 95 % confidence interval ``m +- t_{0.975, n-1} s / sqrt(n)``,
  with ``s`` the sample standard deviation (``n - 1`` in its denominator) and ``t`` Student's
  quantile; no interval for ``n = 1``.
- Table I's paired comparison of a baseline ``b`` and its RaEM variant ``r``: pairs are the runs
  of the same scene and seed (they share stage 1), ``d_i = b_i - r_i`` (positive: RaEM lower),
  the mean ``d`` with its 95 % t-interval, the two-sided paired t-test's p-value
  (``scipy.stats.ttest_rel``), the count of pairs with ``r_i < b_i`` and the relative reduction
  ``100 mean(d) / mean(b)`` % over the pairs.
- Table II: per column the mean W2 with its interval and how often the mask was empty: the
  stage-2 steps whose mask held no Gaussian (``mask_empty_steps``) over all stage-2 steps.

A column with no runs is shown as absent (``–`` in Markdown, an empty CSV cell), never as 0;
runs that failed, did not finish or have a non-finite W2 are listed and left out of the tables.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import tomllib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ._checks import atomic_write

__all__ = ["ReportRun", "collect_runs", "mean_ci", "paired_comparison", "table1", "table2", "write_report"]

#: Table I: (baseline policy, RaEM policy) pairs, and the floor.
PAIRS = (("fisherrf", "raem_fisherrf"), ("ray_entropy", "raem_ray_entropy"))
FLOOR = "random"
PAPER_BETA1 = 0.2
#: Table II's columns, in order.
TABLE2 = (
    *(f"uniform_radius r={r:g}" for r in (3, 2, 1, 0.5, 0.1)),
    *(f"raem_fisherrf b1={b:g}" for b in (0.2, 0.5, 1, 2, 3)),
    "expected_distance",
)
METRICS = ("w2_mean", "w2_joint")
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
    metrics: dict | None = None
    error: str | None = None
    config_text: str | None = None


def column_of(policy: str, beta1: float = 0.2, beta2: float = 1.0, radius: float = 1.0) -> str:
    """The report's column of a run of ``policy`` with these parameters (module docstring)."""
    if policy == "uniform_radius":
        return f"uniform_radius r={radius:g}"
    if policy.startswith("raem_"):
        return f"{policy} b1={beta1:g}" + ("" if beta2 == 1.0 else f",b2={beta2:g}")
    return policy


def _float(x) -> float:
    if isinstance(x, str):  # run directories write non-finite floats as strings
        return float(x)
    return float(x) if x is not None else math.nan


def _run_from_dir(d: Path) -> ReportRun:
    text = (d / "config.toml").read_text()
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        return ReportRun(d, None, None, None, None, "failed", error=f"config.toml is not valid TOML: {e}")
    pol, scene = doc.get("policy", {}), doc.get("scene", {})
    policy = pol.get("name", "raem_fisherrf")
    column = column_of(policy, pol.get("beta1", 0.2), pol.get("beta2", 1.0), pol.get("radius", 1.0))
    scene_name = scene.get("name") or (Path(scene["mesh"]).stem if "mesh" in scene else "default")
    seed = doc.get("seed", 0)
    mfile = d / "metrics.json"
    if not mfile.is_file():
        return ReportRun(d, scene_name, policy, column, seed, "unfinished", config_text=text)
    try:
        m = json.loads(mfile.read_text())
    except json.JSONDecodeError as e:
        return ReportRun(d, scene_name, policy, column, seed, "failed", error=f"metrics.json is not valid JSON: {e}", config_text=text)
    scene_name = m.get("scene", scene_name)
    if not all(math.isfinite(_float(m.get(k))) for k in METRICS):
        return ReportRun(d, scene_name, policy, column, seed, "non-finite", m, config_text=text)
    return ReportRun(d, scene_name, policy, column, seed, "ok", m, config_text=text)


def collect_runs(dirs: Sequence) -> list[ReportRun]:
    """Every run under ``dirs`` (run directories, or folders holding them at any depth), in path order.

    Arguments:
        dirs: sweep output directories or run directories.

    Returns:
        One :class:`ReportRun` per run directory (a folder with ``config.toml``), plus one per run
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

    Returns:
        ``n``, ``diff`` (mean of ``base - raem``), ``diff_ci`` (95 % half-width), ``p`` (two-sided
        paired t-test; None for n < 2 or zero spread), ``wins`` (pairs with ``raem < base``),
        ``reduction_pct`` (``100 diff / mean(base)``).
    """
    from scipy import stats

    b, r = np.asarray(base, np.float64), np.asarray(raem, np.float64)
    d = mean_ci(b - r)
    p = None
    if len(b) > 1:
        with np.errstate(invalid="ignore", divide="ignore"):
            pv = float(stats.ttest_rel(b, r).pvalue)
        p = pv if math.isfinite(pv) else None
    red = 100.0 * d["mean"] / float(b.mean()) if len(b) and b.mean() != 0 else None
    return {"n": d["n"], "diff": d["mean"], "diff_ci": d["ci"], "p": p, "wins": int(np.sum(r < b)), "reduction_pct": red}


def _usable(runs: Sequence[ReportRun]) -> tuple[list[ReportRun], list[str]]:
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


def _scenes(runs) -> list[str]:
    return list(dict.fromkeys(r.scene for r in runs))


def _values(runs, scene, column, metric) -> dict:
    """seed -> value of ``metric`` for the runs of ``column`` on ``scene`` (None: every scene)."""
    return {(r.scene, r.seed): _float(r.metrics[metric]) for r in runs if r.column == column and (scene is None or r.scene == scene)}


def _raem_column(runs, policy: str) -> str | None:
    """Table I's RaEM column: the paper's beta1 = 0.2 (beta2 = 1) when it ran, else the one with most runs."""
    counts: dict[str, int] = {}
    for r in runs:
        if r.policy == policy:
            counts[r.column] = counts.get(r.column, 0) + 1
    paper = column_of(policy, PAPER_BETA1)
    if paper in counts or not counts:
        return paper
    return max(sorted(counts), key=lambda c: counts[c])


def table1(runs: Sequence[ReportRun]) -> list[dict]:
    """Table I's rows: per metric, scene (then ``overall``) and pair, the baseline, RaEM and floor statistics.

    Arguments:
        runs: from :func:`collect_runs` (only ``ok`` runs count; one per scene, column and seed).

    Returns:
        Dicts with ``metric``, ``scene``, ``baseline``, ``raem`` (column names), ``baseline_stats``
        and ``raem_stats`` and ``random_stats`` (:func:`mean_ci`), ``paired``
        (:func:`paired_comparison`, or None without pairs).
    """
    ok, _ = _usable(runs)
    rows = []
    for metric in METRICS:
        for scene in [*_scenes(ok), None]:
            for base, raem_policy in PAIRS:
                raem = _raem_column(ok, raem_policy)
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


def _table2_columns(runs) -> list[str]:
    extra = sorted({r.column for r in runs if r.policy in ("uniform_radius", "raem_fisherrf", "expected_distance")} - set(TABLE2))
    return [*TABLE2, *extra]


def table2(runs: Sequence[ReportRun]) -> list[dict]:
    """Table II's rows: per column (:data:`TABLE2`, then any other radius or beta1 that ran) and scene (then ``overall``).

    Returns:
        Dicts with ``column``, ``scene``, ``w2_mean`` and ``w2_joint`` (:func:`mean_ci`),
        ``empty_steps`` and ``stage2_steps`` (summed over the runs; None without runs) and
        ``runs_with_empty`` (runs with at least one empty mask).
    """
    ok, _ = _usable(runs)
    rows = []
    for column in _table2_columns(ok):
        for scene in [*_scenes(ok), None]:
            sel = [r for r in ok if r.column == column and (scene is None or r.scene == scene)]
            rows.append({
                "column": column,
                "scene": scene or "overall",
                **{m: mean_ci([_float(r.metrics[m]) for r in sel]) for m in METRICS},
                "empty_steps": sum(len(r.metrics.get("mask_empty_steps", [])) for r in sel) if sel else None,
                "stage2_steps": sum(len(r.metrics.get("mask_sizes_stage2", [])) for r in sel) if sel else None,
                "runs_with_empty": sum(bool(r.metrics.get("mask_empty_steps")) for r in sel) if sel else None,
            })
    return rows


# ------------------------------------------------------------------------------------ writing
def _fmt(x, digits=4) -> str:
    return ABSENT if x is None else f"{x:.{digits}f}"


def _cell(s: dict) -> str:
    if not s["n"]:
        return ABSENT
    ci = f" ± {s['ci']:.4f}" if s["ci"] is not None else ""
    return f"{s['mean']:.4f}{ci} ({s['n']})"


def _csv(header, rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        w.writerow(["" if v is None else (repr(v) if isinstance(v, float) else v) for v in row])
    return buf.getvalue()


#: The report's subfolder holding a copy of each linked run's ``plots/environment.png``.
ENVIRONMENT_DIR = "environment"


def _write_bytes(path: Path, data: bytes) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


def _write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


TABLE1_CSV = ("metric", "scene", "baseline", "raem", "baseline_n", "baseline_mean", "baseline_ci", "raem_n", "raem_mean", "raem_ci",
              "pairs", "diff_mean", "diff_ci", "p_value", "raem_wins", "reduction_pct", "random_n", "random_mean", "random_ci")
TABLE2_CSV = ("column", "scene", "n", "w2_mean", "w2_mean_ci", "w2_joint", "w2_joint_ci", "empty_steps", "stage2_steps", "runs_with_empty")


def _table1_csv(rows) -> str:
    out = []
    for r in rows:
        b, x, f, p = r["baseline_stats"], r["raem_stats"], r["random_stats"], r["paired"] or {}
        out.append([r["metric"], r["scene"], r["baseline"], r["raem"], b["n"], b["mean"], b["ci"], x["n"], x["mean"], x["ci"],
                    p.get("n", 0), p.get("diff"), p.get("diff_ci"), p.get("p"), p.get("wins"), p.get("reduction_pct"),
                    f["n"], f["mean"], f["ci"]])
    return _csv(TABLE1_CSV, out)


def _table2_csv(rows) -> str:
    out = []
    for r in rows:
        m, j = r["w2_mean"], r["w2_joint"]
        out.append([r["column"], r["scene"], m["n"], m["mean"], m["ci"], j["mean"], j["ci"], r["empty_steps"], r["stage2_steps"], r["runs_with_empty"]])
    return _csv(TABLE2_CSV, out)


def _table1_md(rows, metric) -> str:
    lines = [
        "| scene | baseline | RaEM | reduction | paired Δ (baseline − RaEM) [95 % CI] | p | RaEM lower | random (floor) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["metric"] != metric:
            continue
        p = r["paired"]
        if p:
            ci = f" ± {p['diff_ci']:.4f}" if p["diff_ci"] is not None else ""
            diff = f"{p['diff']:+.4f}{ci}"
            red = ABSENT if p["reduction_pct"] is None else f"{p['reduction_pct']:+.1f} %"
            pv = ABSENT if p["p"] is None else f"{p['p']:.3g}"
            wins = f"{p['wins']} / {p['n']}"
        else:
            diff = red = pv = wins = ABSENT
        lines.append(f"| {r['scene']} | {r['baseline']}: {_cell(r['baseline_stats'])} | {r['raem']}: {_cell(r['raem_stats'])} "
                     f"| {red} | {diff} | {pv} | {wins} | {_cell(r['random_stats'])} |")
    return "\n".join(lines)


def _table2_md(rows, scenes) -> str:
    head = "| column | W2 mean, all scenes | empty mask (stage-2 steps) | " + " | ".join(f"{s}" for s in scenes) + " |"
    lines = [head, "|---" * (3 + len(scenes)) + "|"]
    by = {(r["column"], r["scene"]): r for r in rows}
    for column in dict.fromkeys(r["column"] for r in rows):
        o = by[(column, "overall")]
        if o["stage2_steps"]:
            empty = f"{o['empty_steps']} / {o['stage2_steps']} ({100 * o['empty_steps'] / o['stage2_steps']:.0f} %)"
        else:
            empty = ABSENT
        cells = " | ".join(_cell(by[(column, s)]["w2_mean"]) for s in scenes)
        lines.append(f"| {column} | {_cell(o['w2_mean'])} | {empty} | {cells} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ plots
def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path) -> None:
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100, bbox_inches="tight"))
    plt.close(fig)


def _grid(plt, n, w=4.2, h=3.2):
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(w * cols, h * rows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat[:n])


def _plot_points(path: Path, runs, scenes, columns, title: str) -> None:
    """W2 mean per column per scene: one point per seed, the mean with its 95 % interval."""
    plt = _plt()
    fig, axes = _grid(plt, len(scenes))
    for ax, scene in zip(axes, scenes):
        for i, col in enumerate(columns):
            v = [_float(r.metrics["w2_mean"]) for r in runs if r.scene == scene and r.column == col]
            if not v:
                continue
            ax.plot(np.full(len(v), i), v, "o", color="0.6", ms=4)
            s = mean_ci(v)
            ax.errorbar([i + 0.15], [s["mean"]], yerr=[[s["ci"] or 0], [s["ci"] or 0]], fmt="s", color="C0", ms=5, capsize=3)
        ax.set_xticks(range(len(columns)), columns, rotation=60, ha="right", fontsize=7)
        ax.set_title(scene, fontsize=9)
        ax.set_ylabel("W2 mean [m]")
    fig.suptitle(title, fontsize=10)
    _save(plt, fig, path)


def _plot_risk(path: Path, runs, scene, columns) -> None:
    """alpha_k along the path per column (mean over seeds) against the true clearance d_hat_k."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    d_hat = None
    for i, col in enumerate(columns):
        sel = [r for r in runs if r.scene == scene and r.column == col and "alpha" in r.metrics]
        if not sel:
            continue
        alpha = np.mean([[_float(a) for a in r.metrics["alpha"]] for r in sel], axis=0)
        ax.plot(range(len(alpha)), alpha, "o-", ms=3, color=f"C{i % 10}", label=f"{col} ({len(sel)} seeds)")
        d_hat = d_hat if d_hat is not None else [_float(d) for d in sel[0].metrics.get("d_hat", [])]
    if d_hat:
        ax.plot(range(len(d_hat)), d_hat, "k--", lw=2, label="true clearance d_hat")
    ax.set_xlabel("waypoint k")
    ax.set_ylabel("alpha_k (AV@R) [m]")
    ax.set_title(f"{scene}: risk along the path", fontsize=9)
    ax.legend(fontsize=7)
    _save(plt, fig, path)


def _plot_views(path: Path, runs, scenes, columns) -> None:
    """Mean W2 after each step against the number of captured views, per column (mean over seeds)."""
    plt = _plt()
    fig, axes = _grid(plt, len(scenes))
    for ax, scene in zip(axes, scenes):
        for i, col in enumerate(columns):
            sel = [r for r in runs if r.scene == scene and r.column == col and r.metrics.get("w2_mean_per_step")]
            if not sel:
                continue
            curves = {}
            for r in sel:
                steps = [_float(w) for w in r.metrics["w2_mean_per_step"]]
                first = int(r.metrics.get("views", len(steps))) - len(steps) + 1  # views after step 0
                for k, w in enumerate(steps):
                    curves.setdefault(first + k, []).append(w)
            xs = sorted(curves)
            ax.plot(xs, [np.mean(curves[x]) for x in xs], "o-", ms=3, color=f"C{i % 10}", label=col)
        ax.set_title(scene, fontsize=9)
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.set_xlabel("views")
        ax.set_ylabel("W2 mean [m]")
    if axes:
        axes[0].legend(fontsize=6)
    _save(plt, fig, path)


# ------------------------------------------------------------------------------------ the report
def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in name)


def write_report(dirs: Sequence, out_dir=None) -> Path:
    """Write Tables I and II (CSV, Markdown), the plots and ``report.md`` for the runs under ``dirs``.

    Arguments:
        dirs: sweep or run directories (:func:`collect_runs`).
        out_dir: where to write (default: ``report/`` in the first of ``dirs``).

    Returns:
        The path of ``report.md``. Files: ``table1.csv``, ``table1.md``, ``table2.csv``,
        ``table2.md``, ``runs.csv`` (every run with its status), ``w2_table1.png``,
        ``w2_table2.png``, ``risk_<scene>.png``, ``w2_views.png`` and ``environment/<run>.png`` (a
        copy of the first seed's masked-environment plot per scene and column). Raises ``ValueError`` for a
        directory that holds no run; a failed run is listed, never an error.
    """
    if not dirs:
        raise ValueError("report: give at least one directory")
    runs = collect_runs(dirs)
    out = Path(out_dir) if out_dir is not None else Path(dirs[0]) / "report"
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    ok, notes = _usable(runs)
    scenes = _scenes(ok)
    t1, t2 = table1(runs), table2(runs)
    _write_text(out / "table1.csv", _table1_csv(t1))
    _write_text(out / "table2.csv", _table2_csv(t2))
    t1_md = "\n\n".join(f"**{m}**\n\n{_table1_md(t1, m)}" for m in METRICS)
    t2_md = _table2_md(t2, scenes)
    _write_text(out / "table1.md", t1_md + "\n")
    _write_text(out / "table2.md", t2_md + "\n")
    _write_text(out / "runs.csv", _csv(("run", "status", "scene", "column", "seed", "w2_mean", "w2_joint", "error"), [
        [os.path.relpath(r.path, out), r.status, r.scene, r.column, r.seed,
         _float(r.metrics["w2_mean"]) if r.metrics else None, _float(r.metrics["w2_joint"]) if r.metrics else None, r.error]
        for r in runs]))

    t1_cols = [c for c in (FLOOR, *(x for b, p in PAIRS for x in (b, _raem_column(ok, p)))) if any(r.column == c for r in ok)]
    t2_cols = [c for c in _table2_columns(ok) if any(r.column == c for r in ok)]
    plots = []
    if scenes and t1_cols:
        _plot_points(out / "w2_table1.png", ok, scenes, t1_cols, "Table I: W2 mean per policy (grey: seeds; blue: mean, 95 % CI)")
        plots.append(("W2 per policy and scene (Table I)", "w2_table1.png"))
    if scenes and t2_cols:
        _plot_points(out / "w2_table2.png", ok, scenes, t2_cols, "Table II: W2 mean per radius rule (grey: seeds; blue: mean, 95 % CI)")
        plots.append(("W2 per radius rule and scene (Table II)", "w2_table2.png"))
    all_cols = list(dict.fromkeys([*t1_cols, *t2_cols]))
    if scenes and all_cols:
        _plot_views(out / "w2_views.png", ok, scenes, all_cols)
        plots.append(("W2 against the number of views", "w2_views.png"))
        for s in scenes:
            _plot_risk(out / f"risk_{_safe(s)}.png", ok, s, all_cols)
            plots.append((f"risk along the path against the true clearance: {s}", f"risk_{_safe(s)}.png"))

    protocols = set()
    for r in ok:
        doc = tomllib.loads(r.config_text)
        for k in ("policy", "seed", "scene"):
            doc.pop(k, None)
        protocols.add(json.dumps(doc, sort_keys=True))
    bad = [r for r in runs if r.status != "ok"]
    md = [
        "# Sweep report",
        "",
        f"Inputs: {', '.join(f'`{d}`' for d in dirs)}. {len(runs)} runs: {len(ok)} used, {len(bad)} failed, unfinished "
        f"or non-finite (listed below). Scenes: {', '.join(scenes) or 'none'}.",
        "",
    ]
    if len(protocols) > 1:
        md += [f"**Warning:** the runs use {len(protocols)} different protocols (config apart from scene, policy and seed); "
               "the tables mix them.", ""]
    md += [f"Note: {n}" for n in notes] + ([""] if notes else [])
    md += [
        "Each cell: mean ± 95 % Student-t half-width over seeds (n runs); `–`: no runs (or no interval for n = 1). "
        "Paired: runs of the same scene and seed; Δ = baseline − RaEM (positive: RaEM lower), p from the two-sided "
        "paired t-test, reduction = 100 Δ / baseline mean over the pairs. Overall: every scene and seed pooled.",
        "",
        "## Table I: W2 of the robot's risk, FisherRF and ray entropy against RaEM",
        "",
        t1_md,
        "",
        "CSV: [table1.csv](table1.csv).",
        "",
        "## Table II: radius rules (RaEM-FisherRF stage 2)",
        "",
        "W2 mean per column; empty mask: stage-2 steps whose mask held no Gaussian (the policy fell back to the unmasked score).",
        "",
        t2_md,
        "",
        "CSV: [table2.csv](table2.csv) (W2 joint too).",
        "",
        "## Plots",
        "",
    ]
    for title, f in plots:
        md += [f"### {title}", "", f"![{title}]({f})", ""]
    md += ["## The masked environment from above (per run, first seed)", ""]
    env = {}
    for r in ok:
        env.setdefault((r.scene, r.column), r)
    for (scene, column), r in env.items():
        p = r.path / "plots" / "environment.png"
        if p.is_file():  # copied, so that the report folder stands alone (run directories hold maps and frames)
            copy = Path(ENVIRONMENT_DIR) / f"{_safe(r.path.name)}.png"
            (out / ENVIRONMENT_DIR).mkdir(exist_ok=True)
            _write_bytes(out / copy, p.read_bytes())
            md.append(f"- [{scene}, {column}, seed {r.seed}]({copy.as_posix()})")
        else:
            md.append(f"- {scene}, {column}: no plot (plots = false)")
    md += ["", "## Runs left out", ""]
    if bad:
        for r in bad:
            md.append(f"- `{os.path.relpath(r.path, out)}`: {r.status}" + (f": {r.error}" if r.error else ""))
    else:
        md.append("None.")
    md += ["", "Every run with its status: [runs.csv](runs.csv)."]
    report = out / "report.md"
    _write_text(report, "\n".join(md) + "\n")
    return report
