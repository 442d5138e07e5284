"""raem_jax: risk-aware active view acquisition (RaEM + FisherRF) on Gaussian splatting maps.

Modules, in the one-way order in which they import each other (each only imports modules before
it; the README gives the same list): ``_checks`` and ``_backend`` (internal: shared checks and error
types, backend-specific fast paths), ``camera``, ``gaussians``, ``risk``, ``_toml`` (the strict TOML
config loader), ``scenes``, ``ply``, ``rendering``, ``metrics``, ``groundtruth``, ``candidates``,
``frames``, ``fisher``, ``unseen``, ``mapping``, ``policies``, ``experiment``, ``report``, ``viewer``, ``sweep``, ``cli``. Data
flows scenes -> ground truth -> mapping -> risk / Fisher -> policies -> experiment -> report / viewer.

The stage modules are importable as ``raem_jax.<module>``, each with its public names in its
``__all__``; the names most used are re-exported here. A module whose name starts with ``_`` is
private. ``raem_jax.render`` is the renderer's function, ``raem_jax.rendering`` its package.
"""

from . import (
    camera,
    candidates,
    fisher,
    frames,
    gaussians,
    groundtruth,
    mapping,
    metrics,
    ply,
    policies,
    rendering,
    report,
    risk,
    scenes,
    sweep,
    unseen,
    viewer,
)
from ._checks import MissingFileError, checked_jit
from ._toml import ConfigError, dump_config, load_config, read_toml
from .camera import OPENGL_FROM_OPENCV, Camera, look_at, stack_cameras, unstack_cameras
from .candidates import sample_candidate_cameras
from .fisher import accumulate, eig_scores, uncertainty_image, view_fisher_diagonal
from .frames import Frame, read_frames, write_frames
from .gaussians import Gaussians, bucket_capacity
from .groundtruth import RGBDRenderer, free_space, surface_distance
from .mapping import Mapper, MappingConfig, MappingStep, fit_views
from .metrics import closest_distance, path_w2, w2_normal
from .ply import load_ply, save_ply
from .policies import Policy, PolicyConfig, Selection, TrainState, get_policy, policy_names, register_policy, select, train_state
from .rendering import RenderOutput, pair_capacity, render, render_features
from .report import ReportRun, collect_runs, write_report
from .risk import avar, environment_mask, masking_radius, obstacle_mask, path_risk, value_at_risk
from .scenes import Scene, load_scene
from .sweep import Sweep, SweepError, SweepRun, load_sweep, plan_sweep, run_sweep

__all__ = [
    # modules
    "camera",
    "candidates",
    "fisher",
    "frames",
    "gaussians",
    "groundtruth",
    "metrics",
    "mapping",
    "ply",
    "policies",
    "rendering",
    "report",
    "risk",
    "scenes",
    "sweep",
    "unseen",
    "viewer",
    # cameras and scenes
    "Camera",
    "OPENGL_FROM_OPENCV",
    "look_at",
    "stack_cameras",
    "unstack_cameras",
    "Scene",
    "load_scene",
    # ground truth
    "RGBDRenderer",
    "Frame",
    "read_frames",
    "write_frames",
    "free_space",
    "sample_candidate_cameras",
    "surface_distance",
    # Gaussian maps and rendering
    "Gaussians",
    "bucket_capacity",
    "load_ply",
    "save_ply",
    "RenderOutput",
    "pair_capacity",
    "render",
    "render_features",
    # mapping
    "Mapper",
    "MappingConfig",
    "MappingStep",
    "fit_views",
    # risk and evaluation
    "avar",
    "value_at_risk",
    "path_risk",
    "obstacle_mask",
    "masking_radius",
    "environment_mask",
    "closest_distance",
    "path_w2",
    "w2_normal",
    # Fisher information and next-best view
    "view_fisher_diagonal",
    "accumulate",
    "eig_scores",
    "uncertainty_image",
    "get_policy",
    "policy_names",
    "Policy",
    "PolicyConfig",
    "Selection",
    "TrainState",
    "register_policy",
    "select",
    "train_state",
    # sweeps and the report
    "Sweep",
    "SweepRun",
    "load_sweep",
    "plan_sweep",
    "run_sweep",
    "ReportRun",
    "collect_runs",
    "write_report",
    # configs
    "ConfigError",
    "dump_config",
    "load_config",
    "read_toml",
    # errors
    "MissingFileError",
    "SweepError",
    "checked_jit",
]
