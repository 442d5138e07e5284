"""raem_jax: risk-aware active view acquisition (RaEM + FisherRF) on Gaussian splatting maps.

Modules, in the one-way order in which they import each other (each only imports modules before
it; the README gives the same list): ``_checks`` and ``_backend`` (internal: shared checks and error
types, backend-specific fast paths), ``camera``, ``gaussians``, ``risk``, ``config``, ``scenes``,
``ply``, ``render``, ``metrics``, ``groundtruth``, ``candidates``, ``frames``, ``fisher``, ``mapping``,
``policies``, ``experiment``, ``report``, ``sweep``, ``cli``. Data flows scenes -> ground truth -> mapping -> risk / Fisher ->
policies -> experiment.

The stage modules are importable as ``raem_jax.<module>``; the names most used are re-exported
here. ``raem_jax.render`` is the function; its package is ``raem_jax.render`` in ``sys.modules``
(``from raem_jax.render import bin_tiles`` works as usual).
"""

from . import camera, candidates, config, fisher, frames, gaussians, groundtruth, mapping, metrics, ply, policies, report, risk, scenes, sweep
from ._checks import MissingFileError, checked_jit
from .camera import OPENGL_FROM_OPENCV, Camera, look_at, stack_cameras, unstack_cameras
from .candidates import sample_candidate_cameras
from .fisher import accumulate, eig_scores, uncertainty_image, view_fisher_diagonal
from .frames import Frame, read_frames, write_frames
from .gaussians import MIN_CAPACITY, Gaussians, bucket_capacity
from .groundtruth import RGBDRenderer, free_space, surface_distance
from .mapping import Mapper, MappingConfig, MappingStep, fit_views
from .metrics import closest_distance, path_w2, w2_normal
from .ply import load_ply, save_ply
from .policies import Policy, PolicyConfig, Selection, TrainState, get_policy, policy_names, register_policy, select, train_state
from .render import RenderOutput, pair_capacity, render, render_features
from .report import ReportRun, collect_runs, write_report
from .risk import avar, environment_mask, masking_radius, obstacle_mask, path_risk, value_at_risk
from .scenes import Scene, load_scene
from .sweep import Sweep, SweepError, SweepRun, load_sweep, run_sweep

__all__ = [
    # modules
    "camera",
    "candidates",
    "config",
    "fisher",
    "frames",
    "gaussians",
    "groundtruth",
    "metrics",
    "mapping",
    "ply",
    "policies",
    "report",
    "risk",
    "scenes",
    "sweep",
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
    "MIN_CAPACITY",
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
    "run_sweep",
    "ReportRun",
    "collect_runs",
    "write_report",
    # errors
    "MissingFileError",
    "SweepError",
    "checked_jit",
]
