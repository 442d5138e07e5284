"""``raem view``: a finished run, or two sharing stage 1, in 3D in a browser (viser).

What a view policy saw, from any angle: the map's Gaussians (splats, or points sized by sigma),
the path with each waypoint colored by its estimated risk alpha_k and its true clearance beside
it, the mask M(p)'s balls and Gaussians, and per step (a slider) the candidates colored by score,
the chosen view, the views captured so far and the map after the step. ``docs/viewer.md``.

- :func:`load_run` reads a run directory into a :class:`RunView` of plain arrays (no viser): the
  pure part, tested against the run's own records.
- :func:`serve` draws one or two of them with viser and serves them on a port.
"""

from ._scene import (
    RISK_RANGE,
    Frusta,
    MapView,
    RunView,
    StepView,
    ViewerError,
    check_comparable,
    colormap,
    home_camera,
    load_run,
    score_colors,
    side_by_side_offset,
    wxyz_from_matrix,
)
from ._server import ViewerServer, check_port, serve

__all__ = [
    "Frusta",
    "MapView",
    "RISK_RANGE",
    "RunView",
    "StepView",
    "ViewerError",
    "ViewerServer",
    "check_comparable",
    "check_port",
    "colormap",
    "home_camera",
    "load_run",
    "score_colors",
    "serve",
    "side_by_side_offset",
    "wxyz_from_matrix",
]
