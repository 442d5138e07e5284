"""The mapping's settings as a frozen dataclass that :func:`raem_jax.load_config` reads."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from .._checks import check_number, check_positive_int

__all__ = ["MappingConfig"]


@dataclasses.dataclass(frozen=True)
class MappingConfig:
    """SplaTAM-style fitting: iterations, loss weights, Adam rates, keyframe window, densify and prune rules.

    The learning rates are per parameter (Adam, ``eps = 1e-15``). SplaTAM's mapping rates are
    means 1e-4, rgb 2.5e-3, logit opacity 0.05, log sigma 1e-3; the defaults here take 3x on means
    and rgb, which fitted the procedural rooms better at 60 iterations per view
    (``docs/mapping.md`` has the calibration).

    SplaTAM's own densify rule is ``depth_error_cap = "off"`` with ``refine = "off"``; in TOML::

        [mapping]
        depth_error_cap = "off"   # uncapped: 50 x the median depth error, however large
        refine = "off"            # a Gaussian keeps the size of the first view that saw it
    """

    #: Adam steps per captured view (0: densify only, the unfitted unprojection).
    iterations: int = 60
    #: gamma in ``L = sum |rgb - rgb_obs| + gamma sum_valid |depth - depth_obs|``.
    depth_weight: float = 0.5
    lr_means: float = 3e-4
    lr_rgb: float = 7.5e-3
    lr_logit_opacities: float = 0.05
    lr_log_scales: float = 1e-3
    adam_eps: float = 1e-15
    #: Earlier views beside the newest one in every iteration's loss (drawn anew each iteration).
    window: int = 3
    #: Densify where the rendered silhouette is below this.
    silhouette_threshold: float = 0.5
    #: ... or where the rendered depth is behind the observed one by more than this x the median error.
    depth_error_factor: float = 50.0
    #: ... with that threshold capped at this many meters; ``"off"`` (or None, or inf, read as
    #: ``"off"``) leaves it uncapped, SplaTAM's rule (``docs/mapping.md``).
    depth_error_cap: float | Literal["off"] | None = 0.1
    #: Refinement, where a new view resolves a surface much finer than the map's Gaussians there:
    #: ``"supersede"`` (the default) replaces the coarse Gaussians that the view sees whole on its
    #: surface by Gaussians at its own footprint, ``"naive"`` drops every coarse Gaussian on the
    #: surface it sees (for comparison: it fails, ``docs/mapping.md``), ``"off"`` is SplaTAM's plain rule
    #: (``docs/mapping.md``, "Refinement").
    refine: Literal["off", "naive", "supersede"] = "supersede"
    #: A Gaussian is coarse for a view when its sigma exceeds this x the view's pixel footprint z / f.
    refine_factor: float = 2.0
    #: A new Gaussian is floor when its pixel's surface lies within this many meters of the floor
    #: height (given to the :class:`~raem_jax.mapping.Mapper`) ...
    floor_tolerance: float = 0.05
    #: ... and its normal within this many degrees of straight up.
    floor_max_tilt_deg: float = 30.0
    #: Label floor Gaussians at all (false: no labels, whatever floor height the Mapper is given, so
    #: the risk's height rule alone decides, as before labels existed).
    floor_labels: bool = True
    #: Prune Gaussians whose opacity falls below this after a view's fit.
    min_opacity: float = 0.005
    #: Densify from every ``stride``-th pixel in each axis (sigma scales with it); 1 = every pixel.
    stride: int = 1
    #: Headroom of the pair table over the pairs the window's views need when it is sized.
    pair_headroom: float = 1.5
    #: When the map outgrows its capacity, the new bucket holds at least this x its Gaussians.
    capacity_headroom: float = 1.5

    def __post_init__(self):
        fn = "MappingConfig"
        for name in ("iterations", "window"):
            check_positive_int(fn, name, getattr(self, name), minimum=0)
        check_positive_int(fn, "stride", self.stride)
        for name in ("lr_means", "lr_rgb", "lr_logit_opacities", "lr_log_scales", "adam_eps"):
            check_number(fn, name, getattr(self, name), lo=0.0, lo_open=True)
        for name in ("depth_weight", "silhouette_threshold", "depth_error_factor"):
            check_number(fn, name, getattr(self, name), lo=0.0)
        cap = self.depth_error_cap
        if cap is None or (isinstance(cap, float) and cap == math.inf):
            object.__setattr__(self, "depth_error_cap", "off")  # one spelling, which TOML can write
        elif cap != "off":
            check_number(fn, "depth_error_cap", cap, lo=0.0, lo_open=True)
        if self.refine not in ("off", "naive", "supersede"):
            raise ValueError(f"{fn}: refine must be one of 'off', 'naive', 'supersede', got {self.refine!r}")
        check_number(fn, "refine_factor", self.refine_factor, lo=1.0, lo_open=True)
        check_number(fn, "floor_tolerance", self.floor_tolerance, lo=0.0, lo_open=True)
        check_number(fn, "floor_max_tilt_deg", self.floor_max_tilt_deg, lo=0.0, hi=90.0, lo_open=True, hi_open=True)
        check_number(fn, "min_opacity", self.min_opacity, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
        for name in ("pair_headroom", "capacity_headroom"):
            check_number(fn, name, getattr(self, name), lo=1.0)

    @property
    def densify_cap(self) -> float | None:
        """The cap on the densify threshold in meters, None when uncapped."""
        return None if self.depth_error_cap == "off" else float(self.depth_error_cap)

    def learning_rates(self) -> dict[str, float]:
        """Adam's learning rate per trainable field of :class:`~raem_jax.Gaussians`."""
        return {
            "means": self.lr_means,
            "rgb": self.lr_rgb,
            "logit_opacities": self.lr_logit_opacities,
            "log_scales": self.lr_log_scales,
        }
