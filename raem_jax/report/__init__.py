"""The report of a sweep (docs/method.md#evaluation): Tables I and II with confidence intervals, CSV, Markdown and plots.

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
  stage-2 steps whose mask held no Gaussian (``mask_empty_steps``) over all stage-2 steps; and the
  same paired comparison of every column (as ``b``) against RaEM at the paper's beta1 = 0.2 (as
  ``r``), whose runs share stage 1 with it.

- Stage 2 (:func:`stage2_table`): per column, the W2 after stage 1 and at the end, the stage-2
  gain (their difference), the fallbacks (empty and unseen masks), and the share of the oracle
  ceiling's gain, ``sum(gain) / sum(oracle gain)`` over the scene-seeds where the oracle ran; the
  oracle (a diagnostic) is listed apart, last; each column's final W2 paired against FisherRF's,
  RaEM-FisherRF's, random's and ``risk_eig``'s (those that ran), and per scene; and per scene and
  seed (:func:`per_run_table`), with RaEM-FisherRF's mask sizes and how many candidates saw them.
- Stage-1 agreement (:func:`stage1_disagreements`): runs that share a stage-1 config should share
  its W2 after stage 1; a group where it differs (its stage 1 ran again, on another machine) is
  noted in the report, since its pairs then mix two stage-1 maps.
- The scale study (:func:`scale_table`, ``raem report --scale``): FisherRF and RaEM-FisherRF on the
  scene-seeds they share at every view resolution, with the mask sizes and the share of
  candidates that see the mask.

A column with no runs is shown as absent (``–`` in Markdown, an empty CSV cell), never as 0;
runs that failed, did not finish or have a non-finite W2 are listed and left out of the tables.
"""

from .scale import resolution_of, scale_table
from .tables import ReportRun, collect_runs, column_of, mean_ci, paired_comparison, per_run_table, stage1_disagreements, stage2_table, table1, table2
from .write import write_report, write_scale_report

__all__ = [
    "ReportRun", "collect_runs", "column_of", "mean_ci", "paired_comparison", "per_run_table", "resolution_of", "scale_table", "stage1_disagreements",
    "stage2_table", "table1", "table2", "write_report", "write_scale_report",
]
