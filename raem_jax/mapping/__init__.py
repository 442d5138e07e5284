"""Scene fitting (SPEC 5), SplaTAM-style: initialization, densification, optimistix fitting, the ``Mapper``.

- :mod:`~raem_jax.mapping.initialize`: new Gaussians from an RGB-D view (:func:`unproject`) and the
  pixels a new view adds them at (:func:`densify_mask`);
- :mod:`~raem_jax.mapping.fitting`: the window loss and the optimistix/Adam fit (:func:`fit`);
- :mod:`~raem_jax.mapping.mapper`: :class:`Mapper`, one view at a time, saved and restored whole.
"""

from .config import MappingConfig
from .fitting import Evaluation, FitResult, View, WindowLoss, fit, make_solver, view_terms, window_value_and_grad, window_views
from .initialize import densify_mask, unproject
from .mapper import Mapper, MappingError, MappingStep, fit_views

__all__ = [
    "Evaluation",
    "FitResult",
    "Mapper",
    "MappingConfig",
    "MappingError",
    "MappingStep",
    "View",
    "WindowLoss",
    "densify_mask",
    "fit",
    "fit_views",
    "make_solver",
    "unproject",
    "view_terms",
    "window_value_and_grad",
    "window_views",
]
