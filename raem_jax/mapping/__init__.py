"""Scene fitting (docs/method.md#mapping), SplaTAM-style: initialization, densification, optimistix fitting, the ``Mapper``.

- ``_initialize``: new Gaussians from an RGB-D view (:func:`unproject`) and the
  pixels a new view adds them at (:func:`densify_mask`);
- ``_fitting``: the window loss and the optimistix/Adam fit (:func:`fit`);
- ``_mapper``: :class:`Mapper`, one view at a time, saved and restored whole;
- ``_floor``: which pixels of a view see the floor (:func:`floor_pixels`),
  the labels new Gaussians are born with;
- ``_refine``: the coarse Gaussians a finer view supersedes
  (:func:`superseded_by`);
- ``_quality``: a fitted map against a view (:func:`view_quality`) and how
  frontally the training views saw each pixel's surface (:func:`surface_sampling`).

The public names are those of ``__all__``; the modules behind them are private.
"""

from ._config import MappingConfig
from ._fitting import Evaluation, FitResult, View, WindowLoss, fit, make_solver, view_terms, window_value_and_grad, window_views
from ._floor import floor_pixels
from ._initialize import back_project, densify_mask, unproject
from ._mapper import Mapper, MappingError, MappingStep, fit_views
from ._quality import ViewQuality, surface_normals, surface_points, surface_sampling, view_quality
from ._refine import superseded_by

__all__ = [
    "Evaluation",
    "FitResult",
    "Mapper",
    "MappingConfig",
    "MappingError",
    "MappingStep",
    "View",
    "ViewQuality",
    "WindowLoss",
    "back_project",
    "densify_mask",
    "fit",
    "fit_views",
    "floor_pixels",
    "make_solver",
    "surface_normals",
    "surface_points",
    "superseded_by",
    "surface_sampling",
    "unproject",
    "view_quality",
    "view_terms",
    "window_value_and_grad",
    "window_views",
]
