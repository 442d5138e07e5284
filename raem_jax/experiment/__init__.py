"""The staged risk-aware NBV experiment (docs/method.md#protocol): config, protocol, run directories, plots.

- :mod:`~raem_jax.experiment.config`: :class:`ExperimentConfig` and its parts, strict TOML loading.
- :mod:`~raem_jax.experiment.protocol`: :func:`run_experiment` and :class:`Results`.
- :mod:`~raem_jax.experiment.evaluation`: risk, W2 and coverage after each step.
- :mod:`~raem_jax.experiment.rundir`: the run directory's layout, atomic writes, resume.
- :mod:`~raem_jax.experiment.plots`: the run's plots (matplotlib, Agg).

See ``docs/experiment.md``.
"""

from .config import (
    CaptureConfig,
    EvaluationConfig,
    ExperimentConfig,
    PolicySection,
    ProtocolConfig,
    SceneConfig,
    dump_experiment_config,
    load_experiment_config,
    load_run_config,
    stage1_policy,
)
from .protocol import Results, run_experiment, stage1_key
from .rundir import RunDirError

__all__ = [
    "CaptureConfig",
    "EvaluationConfig",
    "ExperimentConfig",
    "PolicySection",
    "ProtocolConfig",
    "Results",
    "RunDirError",
    "SceneConfig",
    "dump_experiment_config",
    "load_experiment_config",
    "load_run_config",
    "run_experiment",
    "stage1_key",
    "stage1_policy",
]
