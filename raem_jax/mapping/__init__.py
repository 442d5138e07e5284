"""Scene fitting (SPEC 5), SplaTAM-style: initialization, densification, optimistix fitting, the ``Mapper``.

- :mod:`~raem_jax.mapping.initialize`: new Gaussians from an RGB-D view (:func:`unproject`) and the
  pixels a new view adds them at (:func:`densify_mask`);
- :mod:`~raem_jax.mapping.fitting`: the window loss and the optimistix/Adam fit (:func:`fit`);
- :mod:`~raem_jax.mapping.mapper`: :class:`Mapper`, one view at a time, saved and restored whole.
"""

from .config import MappingConfig
from .fitting import FitResult, Objective, View, Window, fit, loss_terms, make_solver, window_views
from .initialize import densify_mask, unproject
from .mapper import Mapper, MappingError, MappingStep, fit_views

__all__ = [
    "FitResult",
    "Mapper",
    "MappingConfig",
    "MappingError",
    "MappingStep",
    "Objective",
    "View",
    "Window",
    "densify_mask",
    "fit",
    "fit_views",
    "loss_terms",
    "make_solver",
    "unproject",
    "window_views",
]
