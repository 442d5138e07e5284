"""``write_report``: the tables as CSV and Markdown, the plots and one ``report.md`` that links them (``raem report``)."""

from __future__ import annotations

import csv
import io
import json
import os
import tomllib
from collections.abc import Sequence
from pathlib import Path

from .._checks import atomic_write
from .plots import plot_points, plot_risk, plot_scale_views, plot_views
from .scale import scale_table
from .tables import (
    ABSENT,
    CRITICAL_CLEARANCE,
    FLOOR,
    METRICS,
    PAIRS,
    PHASES,
    TABLE2_REFERENCE,
    as_float,
    collect_runs,
    mean_ci,
    per_run_table,
    raem_column,
    scenes_of,
    stage1_disagreements,
    stage2_table,
    table1,
    table2,
    table2_columns,
    usable_runs,
    wall_table,
)

__all__ = ["write_report", "write_scale_report"]


# ------------------------------------------------------------------------------------ writing
def _cell(s: dict, digits: int = 4) -> str:
    if not s["n"]:
        return ABSENT
    ci = f" ± {s['ci']:.{digits}f}" if s["ci"] is not None else ""
    return f"{s['mean']:.{digits}f}{ci} ({s['n']})"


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
TABLE2_CSV = ("column", "scene", "n", "w2_mean", "w2_mean_ci", "w2_joint", "w2_joint_ci", "empty_steps", "stage2_steps", "runs_with_empty",
              "pairs_n", "diff_mean", "diff_ci", "p_value", "raem_wins", "reduction_pct")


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
        m, j, p = r["w2_mean"], r["w2_joint"], r["paired"] or {}
        out.append([r["column"], r["scene"], m["n"], m["mean"], m["ci"], j["mean"], j["ci"], r["empty_steps"], r["stage2_steps"], r["runs_with_empty"],
                    p.get("n", 0), p.get("diff"), p.get("diff_ci"), p.get("p"), p.get("wins"), p.get("reduction_pct")])
    return _csv(TABLE2_CSV, out)


def _paired_cells(p) -> tuple[str, str, str, str]:
    """Markdown cells of a :func:`paired_comparison`: reduction, Δ with its interval, p, wins."""
    if not p:
        return ABSENT, ABSENT, ABSENT, ABSENT
    ci = f" ± {p['diff_ci']:.4f}" if p["diff_ci"] is not None else ""
    red = ABSENT if p["reduction_pct"] is None else f"{p['reduction_pct']:+.1f} %"
    pv = ABSENT if p["p"] is None else f"{p['p']:.3g}"
    return red, f"{p['diff']:+.4f}{ci}", pv, f"{p['wins']} / {p['n']}"


def _table1_md(rows, metric) -> str:
    lines = [
        "| scene | baseline | RaEM | reduction | paired Δ (baseline − RaEM) [95 % CI] | p | RaEM lower | random (floor) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["metric"] != metric:
            continue
        red, diff, pv, wins = _paired_cells(r["paired"])
        lines.append(f"| {r['scene']} | {r['baseline']}: {_cell(r['baseline_stats'])} | {r['raem']}: {_cell(r['raem_stats'])} "
                     f"| {red} | {diff} | {pv} | {wins} | {_cell(r['random_stats'])} |")
    return "\n".join(lines)


def _stage2_md(rows) -> str:
    lines = [
        "| column | heading rule (stage 1 / 2) | W2 after stage 1 | final W2 | stage-2 gain | share of the oracle's gain (pairs) "
        "| fallbacks: empty / unseen mask (stage-2 steps) | floor splats scored | coverage |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        name = f"{r['column']} (diagnostic ceiling)" if r["diagnostic"] else r["column"]
        share = ABSENT if r["oracle_share"] is None else f"{100 * r['oracle_share']:.0f} % ({r['oracle_pairs']})"
        lines.append(f"| {name} | {r['aim']} | {_cell(r['after_stage1'])} | {_cell(r['final'])} | {_cell(r['gain'])} | {share} "
                     f"| {r['empty_steps']} / {r['unseen_steps']} ({r['stage2_steps']}) | {r['floor_scored']} | {_cell(r['coverage'])} |")
    return "\n".join(lines)


def _against_md(rows) -> str:
    """Each column's final W2 paired against each of the baselines that ran (same scene and seed)."""
    lines = [
        "| column | against | reduction | paired Δ (baseline − column) [95 % CI] | p | column lower |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        for base, p in r["against"].items():
            red, diff, pv, wins = _paired_cells(p)
            lines.append(f"| {r['column']} | {base} | {red} | {diff} | {pv} | {wins} |")
    return "\n".join(lines) if len(lines) > 2 else "No column shares scene-seeds with a baseline (FisherRF, RaEM-FisherRF, random, risk_eig)."


def _classes_md(rows) -> str:
    """The final W2 of each stage-2 column at critical waypoints and at the rest."""
    if not rows:
        return "No run with a stage 2."
    lines = ["| waypoints | " + " | ".join(r["column"] for r in rows) + " |", "|---|" + "---|" * len(rows)]
    for key, name in (("critical", "critical"), ("rest", "the rest")):
        lines.append(f"| {name} | " + " | ".join(_cell(r[key]) for r in rows) + " |")
    return "\n".join(lines)


def _wall_md(rows) -> str:
    """Wall time per column: the run's own process time and the mean time per phase over its steps."""
    if not rows:
        return "No run recorded its wall time."
    lines = ["| column | run [s] | " + " | ".join(f"{p} [s]" for p in PHASES) + " |", "|---|---|" + "---|" * len(PHASES)]
    for r in rows:
        lines.append(f"| {r['column']} | {_cell(r['run'], 1)} | " + " | ".join(f"{r[p]:.1f}" for p in PHASES) + " |")
    return "\n".join(lines)


def _by_scene_md(rows, scenes) -> str:
    """The final W2 of each stage-2 column per scene."""
    if not rows:
        return "No run with a stage 2."
    lines = ["| scene | " + " | ".join(r["column"] for r in rows) + " |", "|---|" + "---|" * len(rows)]
    for scene in scenes:
        lines.append(f"| {scene} | " + " | ".join(_cell(r["by_scene"].get(scene, mean_ci([]))) for r in rows) + " |")
    return "\n".join(lines)


def _per_run_md(table) -> str:
    """Every scene-seed's final W2 per column, with RaEM-FisherRF's mask and how many candidates saw it."""
    if not table["rows"]:
        return "No run with a stage 2."
    cols = table["columns"]
    lines = ["| scene | seed | after stage 1 | " + " | ".join(cols) + " | RaEM mask (paper, stage 2) | RaEM: candidates seeing it |",
             "|---|---|---|" + "---|" * (len(cols) + 2)]
    for r in table["rows"]:
        cells = [f"{r['final'][c]:.4f}" if c in r["final"] else ABSENT for c in cols]
        mask = ABSENT if r["mask"] is None else f"{list(r['mask'])}"
        seen = ABSENT if r["seen"] is None else f"{list(r['seen'])}"
        lines.append(f"| {r['scene']} | {r['seed']} | {r['after_stage1']:.4f} | " + " | ".join(cells) + f" | {mask} | {seen} |")
    return "\n".join(lines)


def _per_run_csv(table) -> str:
    cols = table["columns"]
    return _csv(("scene", "seed", "after_stage1", *cols, "raem_mask_paper", "raem_mask_seen"), [
        [r["scene"], r["seed"], r["after_stage1"], *(r["final"].get(c) for c in cols),
         None if r["mask"] is None else ";".join(map(str, r["mask"])),
         None if r["seen"] is None else ";".join("" if x is None else str(x) for x in r["seen"])]
        for r in table["rows"]])  # fmt: skip


def _per_view_md(rows) -> str:
    """The W2 mean after each step, averaged over every scene and seed of a column."""
    rows = [r for r in rows if r["per_view"] is not None]
    if not rows:
        return "No column whose runs have equal step counts."
    steps = max(len(r["per_view"]) for r in rows)
    lines = ["| column | " + " | ".join(f"after {k}" for k in range(steps)) + " |", "|---|" + "---|" * steps]
    for r in rows:
        cells = [f"{x:.4f}" for x in r["per_view"]] + [ABSENT] * (steps - len(r["per_view"]))
        lines.append(f"| {r['column']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _table2_md(rows, scenes) -> str:
    head = ["column", "W2 mean, all scenes", "empty mask (stage-2 steps)", *scenes,
            f"paired Δ (column − {TABLE2_REFERENCE}) [95 % CI]", "p", "RaEM lower"]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    by = {(r["column"], r["scene"]): r for r in rows}
    for column in dict.fromkeys(r["column"] for r in rows):
        o = by[(column, "overall")]
        if o["stage2_steps"]:
            empty = f"{o['empty_steps']} / {o['stage2_steps']} ({100 * o['empty_steps'] / o['stage2_steps']:.0f} %)"
        else:
            empty = ABSENT
        cells = [_cell(by[(column, s)]["w2_mean"]) for s in scenes]
        _, diff, pv, wins = _paired_cells(o["paired"])
        lines.append("| " + " | ".join([column, _cell(o["w2_mean"]), empty, *cells, diff, pv, wins]) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ the report
def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in name)


def write_report(dirs: Sequence, out_dir=None) -> Path:
    """Write Tables I and II (CSV, Markdown), the plots and ``report.md`` for the runs under ``dirs``.

    **Arguments:**

    - ``dirs``: sweep or run directories (:func:`collect_runs`).
    - ``out_dir``: where to write (default: ``report/`` in the first of ``dirs``).

    **Returns:** The path of ``report.md``. Files: ``table1.csv``, ``table1.md``, ``table2.csv``,
    ``table2.md``, ``per_run.csv`` (:func:`~raem_jax.report.per_run_table`), ``runs.csv`` (every run with its status), ``w2_table1.png``,
    ``w2_table2.png``, ``risk_<scene>.png``, ``w2_views.png`` and ``environment/<run>.png`` (a
    copy of the first seed's masked-environment plot per scene and column). Raises ``ValueError`` for a
    directory that holds no run; a failed run is listed, never an error.
    """
    if not dirs:
        raise ValueError("report: give at least one directory")
    runs = collect_runs(dirs)
    out = Path(out_dir) if out_dir is not None else Path(dirs[0]) / "report"
    if out.exists() and not out.is_dir():
        raise ValueError(f"report output {out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    ok, notes = usable_runs(runs)
    notes += stage1_disagreements(ok)
    scenes = scenes_of(ok)
    tables = _write_tables(out, runs, scenes)
    plots = _write_plots(out, ok, scenes)
    md = _markdown(dirs, runs, ok, notes, scenes, tables, plots)
    md += _environment_md(out, ok)
    md += _left_out_md(out, runs)
    report = out / "report.md"
    _write_text(report, "\n".join(md) + "\n")
    return report


def _write_tables(out: Path, runs, scenes) -> dict:
    """Write ``table1``/``table2`` (CSV, Markdown) and ``runs.csv``; returns the Markdown tables and the stage-2 rows."""
    t1, t2, s2, per_run = table1(runs), table2(runs), stage2_table(runs), per_run_table(runs)
    _write_text(out / "table1.csv", _table1_csv(t1))
    _write_text(out / "per_run.csv", _per_run_csv(per_run))
    _write_text(out / "table2.csv", _table2_csv(t2))
    t1_md = "\n\n".join(f"**{m}**\n\n{_table1_md(t1, m)}" for m in METRICS)
    t2_md = _table2_md(t2, scenes)
    _write_text(out / "table1.md", t1_md + "\n")
    _write_text(out / "table2.md", t2_md + "\n")
    _write_text(out / "runs.csv", _csv(("run", "status", "scene", "column", "seed", "w2_mean", "w2_joint", "error"), [
        [os.path.relpath(r.path, out), r.status, r.scene, r.column, r.seed,
         as_float(r.metrics.w2_mean) if r.metrics else None, as_float(r.metrics.w2_joint) if r.metrics else None, r.error]
        for r in runs]))  # fmt: skip
    return {"table1": t1_md, "table2": t2_md, "stage2": s2, "per_run": _per_run_md(per_run)}


def _write_plots(out: Path, ok, scenes) -> list[tuple[str, str]]:
    """Draw the report's plots; returns (title, file) of each."""
    t1_cols = [c for c in (FLOOR, *(x for b, p in PAIRS for x in (b, raem_column(ok, p)))) if any(r.column == c for r in ok)]
    t2_cols = [c for c in table2_columns(ok) if any(r.column == c for r in ok)]
    plots = []
    if scenes and t1_cols:
        plot_points(out / "w2_table1.png", ok, scenes, t1_cols, "Table I: W2 mean per policy (grey: seeds; blue: mean, 95 % CI)")
        plots.append(("W2 per policy and scene (Table I)", "w2_table1.png"))
    if scenes and t2_cols:
        plot_points(out / "w2_table2.png", ok, scenes, t2_cols, "Table II: W2 mean per radius rule (grey: seeds; blue: mean, 95 % CI)")
        plots.append(("W2 per radius rule and scene (Table II)", "w2_table2.png"))
    all_cols = list(dict.fromkeys([*t1_cols, *t2_cols, *(r.column for r in ok)]))
    if scenes and all_cols:
        plot_views(out / "w2_views.png", ok, scenes, all_cols)
        plots.append(("W2 against the number of views", "w2_views.png"))
        for s in scenes:
            plot_risk(out / f"risk_{_safe(s)}.png", ok, s, all_cols)
            plots.append((f"risk along the path against the true clearance: {s}", f"risk_{_safe(s)}.png"))
    return plots


def _markdown(dirs, runs, ok, notes, scenes, tables: dict, plots) -> list[str]:
    """``report.md`` up to its plots: inputs, warnings, Table I, stage 2, Table II, the plots."""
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
        tables["table1"],
        "",
        "CSV: [table1.csv](table1.csv).",
        "",
        "## Stage 2: what its views changed, and the headroom",
        "",
        "Every scene pooled. Stage-2 gain: W2 after stage 1 − final W2 (positive: stage 2 lowered it). The oracle "
        "(a diagnostic with the ground truth, never a method) keeps, among a subset of each step's candidates, the one whose "
        "capture and fit give the lowest true W2; a column's share of its gain pools the runs with an oracle run of the same "
        "scene and seed. Fallbacks: stage-2 steps where the masked policy used its unmasked score because the mask was "
        "empty or no candidate saw it. Floor splats scored: final waypoints whose AV@R-closest Gaussian lies within 0.15 m "
        "of the floor and over 0.2 m from every obstacle.",
        "",
        _stage2_md(tables["stage2"]),
        "",
        "Each column's final W2 paired against FisherRF's, RaEM-FisherRF's, random's and risk_eig's (those that ran) on the same scene and seed (one shared "
        "stage 1); Δ = baseline − column (positive: the column lower), every scene pooled:",
        "",
        _against_md(tables["stage2"]),
        "",
        f"Final W2 by waypoint class (critical: a true clearance of at most {CRITICAL_CLEARANCE:g} m; a run's mean over its "
        "waypoints of the class, then mean ± 95 % half-width over the runs that have any):",
        "",
        _classes_md(tables["stage2"]),
        "",
        "Final W2 per scene (mean ± 95 % half-width over seeds, runs):",
        "",
        _by_scene_md(tables["stage2"], scenes),
        "",
        "Final W2 mean per scene and seed (`–`: the column did not run there); RaEM mask: |M(p)| with the paper's "
        "beta1 = 0.2 on the map each of RaEM-FisherRF's stage-2 steps selected on, and how many of that step's candidates see "
        "it (`None`: an empty mask, the step used FisherRF's score). CSV: [per_run.csv](per_run.csv).",
        "",
        tables["per_run"],
        "",
        "W2 mean after each step (step 0: the initial view), averaged over every scene and seed of the column:",
        "",
        _per_view_md(tables["stage2"]),
        "",
        "## Table II: radius rules (RaEM-FisherRF stage 2)",
        "",
        "W2 mean per column; empty mask: stage-2 steps whose mask held no Gaussian (the policy fell back to the unmasked score). "
        f"Paired: each column against {TABLE2_REFERENCE} (the paper's radius) on the same scene and seed (one shared stage 1), "
        "Δ = column − RaEM (positive: RaEM lower), every scene pooled.",
        "",
        tables["table2"],
        "",
        "CSV: [table2.csv](table2.csv) (W2 joint too).",
        "",
        "## Wall time",
        "",
        "Per column, mean over its runs: the run's own process time (mean ± 95 % half-width, runs) and each phase summed over "
        "the run's steps (a stage 1 shared from another run counts with the time it took there), as `metrics.json` records them. "
        "Runs that shared the cores with others are slower than one alone.",
        "",
        _wall_md(wall_table(ok)),
        "",
        "## Plots",
        "",
    ]
    for title, f in plots:
        md += [f"### {title}", "", f"![{title}]({f})", ""]
    return md


def _environment_md(out: Path, ok) -> list[str]:
    """Copy each scene and column's first masked-environment plot into the report; its Markdown list."""
    md = ["## The masked environment from above (per run, first seed)", ""]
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
    return md


def _left_out_md(out: Path, runs) -> list[str]:
    """The runs the tables leave out (failed, unfinished, non-finite), with why."""
    bad = [r for r in runs if r.status != "ok"]
    md = ["", "## Runs left out", ""]
    if bad:
        for r in bad:
            md.append(f"- `{os.path.relpath(r.path, out)}`: {r.status}" + (f": {r.error}" if r.error else ""))
    else:
        md.append("None.")
    md += ["", "Every run with its status: [runs.csv](runs.csv)."]
    return md


# ------------------------------------------------------------------------------------ the scale study
SCALE_CSV = ("width", "height", "column", "n", "candidates", "after_stage1", "after_stage1_ci", "final", "final_ci", "gain", "gain_ci",
             "mask_paper", "mask_paper_ci", "seen_share", "seen_share_ci", "pairs", "diff_mean", "diff_ci", "p_value", "raem_wins")


def _res(res) -> str:
    return f"{res[0]} x {res[1]}"


def write_scale_report(dirs: Sequence, out_dir) -> Path:
    """Write the scale study (:func:`~raem_jax.report.scale.scale_table`) for the runs under ``dirs``.

    **Arguments:**

    - ``dirs``: sweep or run directories, typically one per resolution.
    - ``out_dir``: where to write ``scale.md``, ``scale.csv`` and ``scale_views.png``.

    **Returns:** The path of ``scale.md``. Raises ``ValueError`` when no scene-seed has FisherRF and
    RaEM-FisherRF runs at two or more resolutions.
    """
    if not dirs:
        raise ValueError("report: give at least one directory")
    runs = collect_runs(dirs)
    t = scale_table(runs)
    resolutions = sorted({r["resolution"] for r in t["rows"]})
    if len(resolutions) < 2 or not t["scene_seeds"]:
        raise ValueError(f"scale report: need FisherRF and RaEM-FisherRF runs of the same scene-seeds at two or more resolutions; "
                         f"found resolutions {[_res(r) for r in resolutions]} with {len(t['scene_seeds'])} common scene-seeds")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_rows = []
    for r in t["rows"]:
        p = t["paired"].get(r["resolution"], {}) if r["column"] != "fisherrf" else {}
        csv_rows.append([*r["resolution"], r["column"], r["n"], ";".join(map(str, r["candidates"])),
                         *(r[k][f] for k in ("after_stage1", "final", "gain", "mask_paper", "seen_share") for f in ("mean", "ci")),
                         p.get("n"), p.get("diff"), p.get("diff_ci"), p.get("p"), p.get("wins")])
    _write_text(out / "scale.csv", _csv(SCALE_CSV, csv_rows))
    plot_scale_views(out / "scale_views.png", t["rows"])
    lines = [
        "# Scale study: FisherRF against RaEM-FisherRF at several view resolutions",
        "",
        f"Inputs: {', '.join(f'`{d}`' for d in dirs)}. Scene-seeds where both ran at every resolution: "
        + ", ".join(f"{s} seed {k}" for s, k in t["scene_seeds"]) + ".",
        "",
        *(f"Note: {n}" for n in stage1_disagreements(usable_runs(runs)[0])),
        "",
        "Each cell: mean ± 95 % Student-t half-width (n). Mask: |M(p)| with the paper's beta1 = 0.2, beta2 = 1 on the map each "
        "stage-2 step selected on (every stage-2 step of the column's runs). Seen: the share of a stage-2 step's candidates that "
        "see RaEM's mask (RaEM's runs only). Paired: Δ = FisherRF − RaEM final W2 (positive: RaEM lower).",
        "",
        "| resolution | column | candidates | W2 after stage 1 | final W2 | stage-2 gain | mask size | candidates seeing the mask |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in t["rows"]:
        seen = r["seen_share"]
        seen_cell = ABSENT if not seen["n"] else f"{100 * seen['mean']:.0f} %" + (f" ± {100 * seen['ci']:.0f}" if seen["ci"] is not None else "")
        mask = r["mask_paper"]
        mask_cell = ABSENT if not mask["n"] else f"{mask['mean']:.1f}" + (f" ± {mask['ci']:.1f}" if mask["ci"] is not None else "")
        lines.append(f"| {_res(r['resolution'])} | {r['column']} | {', '.join(map(str, r['candidates']))} | {_cell(r['after_stage1'])} "
                     f"| {_cell(r['final'])} | {_cell(r['gain'])} | {mask_cell} | {seen_cell} |")
    lines += ["", "| resolution | reduction | paired Δ (FisherRF − RaEM) [95 % CI] | p | RaEM lower |", "|---|---|---|---|---|"]
    for res in resolutions:
        red, diff, pv, wins = _paired_cells(t["paired"].get(res))
        lines.append(f"| {_res(res)} | {red} | {diff} | {pv} | {wins} |")
    lines += ["", "W2 mean after each step (step 0: the initial view):", ""]
    steps = max((len(r["per_view"]) for r in t["rows"] if r["per_view"]), default=0)
    lines += ["| resolution | column | " + " | ".join(f"after {k}" for k in range(steps)) + " |", "|---|---|" + "---|" * steps]
    for r in t["rows"]:
        cells = [f"{x:.4f}" for x in (r["per_view"] or [])]
        lines.append(f"| {_res(r['resolution'])} | {r['column']} | " + " | ".join(cells + [ABSENT] * (steps - len(cells))) + " |")
    lines += ["", "CSV: [scale.csv](scale.csv). Plot: ![W2 after each view](scale_views.png)", ""]
    report = out / "scale.md"
    _write_text(report, "\n".join(lines))
    return report
