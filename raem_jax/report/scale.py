"""The scale study: FisherRF against RaEM-FisherRF on the same scene-seeds at several view resolutions.

Runs are grouped by the resolution of their views (``capture.width`` x ``capture.height``). Only
the scene-seeds where both columns ran at every resolution count, so that a row differs from the
next in the resolution alone. Per resolution and column: the W2 after stage 1 and at the end, the
stage-2 gain, the size of the paper's mask ``|M(p)|`` (beta1 = 0.2, beta2 = 1) on the map each
stage-2 step selected on, the share of a step's candidates that see the mask (RaEM's runs:
``mask_seen / candidates``), and the W2 after each view; per resolution, the paired comparison of
the final W2 (:func:`~raem_jax.report.paired_comparison`, positive: RaEM lower).
"""

from __future__ import annotations

import tomllib
from collections.abc import Sequence

from ..experiment import load_run_config
from .tables import ReportRun, _per_view, as_float, mean_ci, paired_comparison, raem_column

__all__ = ["resolution_of", "scale_table"]

BASELINE = "fisherrf"


def resolution_of(run: ReportRun) -> tuple[int, int]:
    """``(width, height)`` in pixels of a run's views, from its ``config.toml``."""
    capture = load_run_config(tomllib.loads(run.config_text)).capture
    return capture.width, capture.height


def _candidates(run: ReportRun) -> int:
    return load_run_config(tomllib.loads(run.config_text)).protocol.stage2_candidates


def _flat(lists) -> list[float]:
    return [as_float(x) for xs in lists for x in (xs or []) if x is not None]


def scale_table(runs: Sequence[ReportRun]) -> dict:
    """The scale study's rows from runs of several resolutions (module docstring).

    **Arguments:**

    - ``runs``: from :func:`~raem_jax.report.collect_runs`; only ``ok`` runs with a stage 2 count.

    **Returns:** A dict with ``scene_seeds`` (the common ``(scene, seed)`` pairs, sorted), ``rows``
    (per resolution, ascending, and column: ``resolution`` ``(w, h)``, ``column``, ``n``, ``candidates``,
    ``after_stage1``, ``final`` and ``gain`` (:func:`~raem_jax.report.mean_ci`), ``mask_paper``
    (:func:`~raem_jax.report.mean_ci` over every stage-2 step), ``seen_share`` (the same of
    ``mask_seen / candidates``; ``n == 0`` for FisherRF, which records no mask coverage),
    ``per_view`` (mean W2 after each step; None when the runs differ in steps)) and ``paired``
    (resolution -> the paired comparison of the final W2, FisherRF as the baseline).
    """
    ok = [r for r in runs if r.status == "ok" and r.metrics.w2_mean_after_stage1 is not None]
    raem = raem_column(ok, "raem_fisherrf")
    by: dict[tuple, dict] = {}
    for r in ok:
        if r.column in (BASELINE, raem):
            by.setdefault((resolution_of(r), r.column), {}).setdefault((r.scene, r.seed), r)  # the first of repeats
    resolutions = sorted({res for res, _ in by})
    groups = [by.get((res, col), {}) for res in resolutions for col in (BASELINE, raem)]
    common = sorted(set.intersection(*(set(g) for g in groups))) if groups else []
    rows, paired = [], {}
    for res in resolutions:
        finals = {}
        for col in (BASELINE, raem):
            sel = [by[(res, col)][k] for k in common]
            s1 = [as_float(r.metrics.w2_mean_after_stage1) for r in sel]
            final = [as_float(r.metrics.w2_mean) for r in sel]
            finals[col] = final
            seen = [as_float(s) / _candidates(r) for r in sel for s in (r.metrics.mask_seen_stage2 or []) if s is not None]
            rows.append({
                "resolution": res,
                "column": col,
                "n": len(sel),
                "candidates": sorted({_candidates(r) for r in sel}),
                "after_stage1": mean_ci(s1),
                "final": mean_ci(final),
                "gain": mean_ci([a - b for a, b in zip(s1, final)]),
                "mask_paper": mean_ci(_flat(r.metrics.raem_mask_sizes_paper_stage2 for r in sel)),
                "seen_share": mean_ci(seen),
                "per_view": _per_view(sel),
            })
        if common:
            paired[res] = paired_comparison(finals[BASELINE], finals[raem])
    return {"scene_seeds": common, "rows": rows, "paired": paired}
