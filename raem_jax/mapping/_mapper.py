"""The incremental mapper (docs/method.md#mapping): one captured view at a time, densify, fit, prune; saved and restored whole.

:meth:`Mapper.add_frame` takes view ``k``:

0. *refine* (``k > 0``): remove the coarse Gaussians the view supersedes
   (:func:`~raem_jax.mapping.superseded_by`, ``config.refine``), so that step 1 refills their
   surface at the view's own footprint;
1. *densify*: the first view unprojects every valid depth pixel (every ``stride``-th);
   a later one adds Gaussians at the pixels of :func:`~raem_jax.mapping.densify_mask`
   (silhouette below 0.5 or the map's depth far behind the observation, the threshold capped at
   ``config.depth_error_cap``) of the current map's render; with a floor height, each new
   Gaussian is labelled floor or not from its pixel (:func:`~raem_jax.mapping.floor_pixels`);
2. *fit*: ``config.iterations`` Adam steps from a fresh Adam state (as SplaTAM), iteration ``i``'s
   loss over the keyframe window :func:`~raem_jax.mapping.window_views` ``(seed, k, i)``;
3. *prune*: deactivate Gaussians with opacity below ``config.min_opacity``.

Capacities grow in power-of-two buckets (:meth:`Gaussians.append`), at least
``config.capacity_headroom`` times the Gaussians when the map outgrows one, and every view of a window
is evaluated by the same compiled call, so one compiled gradient serves a bucket over several views. The renders' pair table
is sized per bucket from every captured view with ``config.pair_headroom`` and resized only when
the views come to need more than it holds; a fit that still reports truncated tiles (its
Gaussians moved or grew past the headroom) is redone from the map before it with a doubled table.
Nothing of the mapper changes until a view
has been fitted: a bad frame or a non-finite loss raises and leaves the state as it was.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .._checks import MissingFileError, atomic_write, check_number
from .._toml import dump_config, load_config, read_toml
from ..camera import Camera
from ..frames import Frame, FrameLike, camera_from_dict, camera_to_dict
from ..gaussians import MIN_CAPACITY, Gaussians
from ..rendering import pair_capacity, render
from ._config import MappingConfig
from ._fitting import NonFiniteLoss, View, fit, window_views
from ._floor import floor_pixels
from ._initialize import densify_mask, unproject
from ._refine import superseded_by

__all__ = ["Mapper", "MappingError", "MappingStep", "fit_views"]

FORMAT = "raem_jax.mapper"
VERSION = 2
#: Version 1 files (before floor labels and refinement) ran SplaTAM's plain, uncapped rule: the
#: settings their config text leaves out are read so that they continue as they ran.
_VERSION_1_RULES = {"depth_error_cap": "off", "refine": "off"}
#: The map's fields a saved mapper holds (``floor`` only when the map is labelled).
_SAVED = ("means", "log_scales", "logit_opacities", "rgb", "active", "floor")
#: Refits with a doubled pair table before a truncating fit is an error.
MAX_REFITS = 4


class MappingError(ValueError):
    """A view that cannot be mapped (a bad frame, a non-finite loss) or a mapper file that cannot be read."""


@dataclasses.dataclass(frozen=True)
class MappingStep:
    """What adding one view did: the loss of every iteration, the result code, Gaussians added and removed.

    ``superseded`` counts the coarse Gaussians the view's refinement removed before it densified
    (``docs/mapping.md``, "Refinement"), ``pruned`` those the prune after the fit removed.
    """

    view: int
    losses: tuple[float, ...]
    result: str
    added: int
    pruned: int
    num_gaussians: int
    capacity: int
    pair_capacity: int
    wall_s: float
    superseded: int = 0

    def to_dict(self) -> dict:
        """JSON-ready fields."""
        d = dataclasses.asdict(self)
        d["losses"] = list(self.losses)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "MappingStep":
        return cls(**{**d, "losses": tuple(float(x) for x in d["losses"])})


def _check_frame(frame, view: int, first: Frame | None) -> Frame:
    """``frame`` as a :class:`Frame`, or a :class:`MappingError` naming the view and the problem."""
    where = f"Mapper.add_frame: frame {view}"
    try:
        rgb, depth, camera = frame.rgb, frame.depth, frame.camera
    except AttributeError:
        raise MappingError(f"{where}: expected a Frame (rgb, depth, camera), got {type(frame).__name__}") from None
    if not isinstance(camera, Camera) or camera.batch_shape != ():
        raise MappingError(f"{where}: camera must be a single Camera")
    if not np.all(np.isfinite(np.asarray(camera.w2c))):
        raise MappingError(f"{where}: camera pose contains NaN or inf")
    rgb, depth = np.asarray(rgb), np.asarray(depth)
    hw = (camera.height, camera.width)
    if rgb.dtype != np.uint8 or rgb.shape != hw + (3,):
        raise MappingError(f"{where}: rgb must be uint8 of shape {hw + (3,)} (the camera's H, W, 3), got {rgb.dtype} {rgb.shape}")
    if depth.shape != hw:
        raise MappingError(f"{where}: depth must have shape {hw} (the camera's H, W), got {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise MappingError(f"{where}: depth must be floating point meters, got {depth.dtype}")
    if np.any(np.isnan(depth)):
        raise MappingError(f"{where}: depth contains NaN (use 0 for no hit)")
    if np.any(depth < 0) or np.any(np.isinf(depth)):
        raise MappingError(f"{where}: depth must be finite and non-negative (0 = no hit)")
    if first is not None and hw != (first.camera.height, first.camera.width):
        raise MappingError(f"{where}: image size {hw} differs from frame 0's {(first.camera.height, first.camera.width)}")
    try:
        return frame if isinstance(frame, Frame) else Frame(rgb, depth.astype(np.float32), camera)
    except ValueError as e:
        raise MappingError(f"{where}: {e}") from None


class Mapper:
    """An incrementally fitted Gaussian map (docs/method.md#mapping): ``add_frame`` per captured view, ``save`` / ``restore``.

    **Arguments:**

    - ``config``: a :class:`MappingConfig` (defaults when None).
    - ``seed``: seeds the keyframe windows; the same frames, config and seed give bitwise the same
      map on the CPU.
    - ``dtype``: the map's floating dtype (JAX's default float when None).
    - ``floor_height``: the floor's z in the world frame (m), as the scene gives it. Each new
      Gaussian is then labelled floor or not from the surface its pixel saw
      (:func:`~raem_jax.mapping.floor_pixels` with ``config.floor_tolerance`` and
      ``config.floor_max_tilt_deg``; :attr:`Gaussians.floor`), and the risk leaves the labelled ones
      out (:func:`raem_jax.risk.obstacle_mask`). None (the default), or ``config.floor_labels =
      False``: no labels, for maps without a floor rule (aerial paths).
    """

    def __init__(self, config: MappingConfig | None = None, seed: int = 0, *, dtype=None, floor_height: float | None = None):
        config = MappingConfig() if config is None else config
        if not isinstance(config, MappingConfig):
            raise TypeError(f"Mapper: config must be a MappingConfig, got {type(config).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"Mapper: seed must be a non-negative integer, got {seed!r}")
        if floor_height is not None:
            floor_height = check_number("Mapper", "floor_height", floor_height)
        self.config = config
        self.seed = int(seed)
        self.floor_height = floor_height if config.floor_labels else None
        self.dtype = jnp.dtype(dtype or jnp.result_type(float))
        self._gaussians = Gaussians.empty(MIN_CAPACITY, dtype=self.dtype)
        self._frames: list[Frame] = []
        self._views: list[View] = []
        self._steps: list[MappingStep] = []
        self._pair_capacity: dict[int, int] = {}

    # ------------------------------------------------------------------ state
    @property
    def gaussians(self) -> Gaussians:
        """The current map (a capacity bucket with its active mask)."""
        return self._gaussians

    @property
    def frames(self) -> tuple[Frame, ...]:
        """The captured frames, in the order they were added."""
        return tuple(self._frames)

    @property
    def steps(self) -> tuple[MappingStep, ...]:
        """One :class:`MappingStep` per added frame."""
        return tuple(self._steps)

    def _view(self, frame: Frame) -> View:
        depth = jnp.asarray(frame.depth, self.dtype)
        return View(frame.camera, jnp.asarray(frame.rgb, self.dtype) / 255.0, depth, (depth > 0).astype(self.dtype))

    # ------------------------------------------------------------------ one view
    def _densify(self, frame: Frame) -> tuple[Gaussians, int, int]:
        """The map with this view's new Gaussians (after refinement's removals), and how many of each."""
        cfg, g = self.config, self._gaussians
        superseded = 0
        if not self._frames:
            mask = None
        else:
            if cfg.refine != "off":
                drop = superseded_by(g, frame, rule=cfg.refine, factor=cfg.refine_factor)
                superseded = int(drop.sum())
                if superseded:
                    g = g.prune(~drop)
            # the bucket's pair table when it holds this view's pairs (one compiled render per
            # bucket; a complete render does not depend on the table's size), else the view's own
            cap = max(self._pair_capacity.get(g.capacity, 0), pair_capacity(g, frame.camera))
            out = render(g, frame.camera, pair_capacity=cap)
            mask = densify_mask(np.asarray(out.silhouette), np.asarray(out.depth), frame.depth,
                                silhouette_threshold=cfg.silhouette_threshold, depth_error_factor=cfg.depth_error_factor,
                                depth_error_cap=cfg.densify_cap)
        floor = None
        if self.floor_height is not None:
            floor = floor_pixels(frame, self.floor_height, tolerance=cfg.floor_tolerance, max_tilt_deg=cfg.floor_max_tilt_deg)
        new = unproject(frame.rgb, frame.depth, frame.camera, stride=cfg.stride, mask=mask, dtype=self.dtype, floor=floor)
        if new.capacity == 0:
            return g, 0, superseded
        total = int(np.asarray(g.active_bool).sum()) + new.capacity
        grow = total > g.capacity  # a new bucket: leave room for the next views (one compile fewer)
        return g.append(new, min_capacity=math.ceil(total * cfg.capacity_headroom) if grow else MIN_CAPACITY), new.capacity, superseded

    def add_frame(self, frame: FrameLike, *, on_iteration: Callable[[int, float], None] | None = None) -> MappingStep:
        """Densify from ``frame``, fit the map for ``config.iterations`` steps, prune; the step's record.

        ``on_iteration(i, loss)`` is called after every iteration (for progress reports). Raises
        :class:`MappingError` for a bad frame or a non-finite loss, with the mapper unchanged.
        """
        t0 = time.perf_counter()
        k = len(self._frames)
        frame = _check_frame(frame, k, self._frames[0] if self._frames else None)
        cfg = self.config
        g, added, superseded = self._densify(frame)
        after_densify = int(np.asarray(g.active_bool).sum())
        views = self._views + [self._view(frame)]
        # counted view by view: one compiled count per bucket, whatever the number of views
        cap = self._pair_capacity.get(g.capacity, 0)
        if max(pair_capacity(g, v.camera) for v in views) > cap:  # the bucket's table is too small for the views now
            cap = max(pair_capacity(g, v.camera, headroom=cfg.pair_headroom) for v in views)

        def window_at(i: int) -> list[View]:
            return [views[j] for j in window_views(self.seed, k, i, cfg.window)]

        for _ in range(MAX_REFITS):
            try:
                result = fit(g, window_at, cfg, cap, on_iteration=on_iteration)
            except NonFiniteLoss as e:
                raise MappingError(f"Mapper.add_frame: frame {k}: {e}; the map before this view is kept") from None
            if result.overflow == 0:
                break
            cap *= 2  # the Gaussians moved or grew beyond the headroom: a bigger table, the same fit
        else:
            raise MappingError(f"Mapper.add_frame: frame {k}: renders still truncated with a pair table of {cap}")
        fitted = result.gaussians.prune_transparent(cfg.min_opacity)
        active = int(np.asarray(fitted.active_bool).sum())
        step = MappingStep(
            view=k,
            losses=result.losses,
            result=result.result,
            added=added,
            pruned=after_densify - active,
            num_gaussians=active,
            capacity=fitted.capacity,
            pair_capacity=cap,
            wall_s=time.perf_counter() - t0,
            superseded=superseded,
        )
        self._gaussians = fitted
        self._frames.append(frame)
        self._views = views
        self._pair_capacity[g.capacity] = cap
        self._steps.append(step)
        return step

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> None:
        """Write the whole state (map, frames, config, seed, records, pair tables) to one ``.npz``, atomically."""
        path = Path(path)
        g = self._gaussians
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "config": dump_config(self.config),
            "seed": self.seed,
            "dtype": self.dtype.name,
            "floor_height": self.floor_height,
            "cameras": [camera_to_dict(f.camera) for f in self._frames],
            "steps": [s.to_dict() for s in self._steps],
            "pair_capacity": {str(c): p for c, p in self._pair_capacity.items()},
        }
        arrays = {"meta": np.array(json.dumps(meta))}
        for name in _SAVED:
            if getattr(g, name) is not None:
                arrays[f"g_{name}"] = np.asarray(getattr(g, name))
        for i, f in enumerate(self._frames):
            arrays[f"rgb_{i}"], arrays[f"depth_{i}"] = f.rgb, f.depth
        try:
            atomic_write(path, lambda tmp: _savez(tmp, arrays), make_parents=False)
        except MissingFileError as e:
            raise MappingError(f"Mapper.save: {e}") from None

    @classmethod
    def restore(cls, path: str | os.PathLike) -> "Mapper":
        """The mapper :meth:`save` wrote; continuing it equals an uninterrupted run (bitwise on the CPU)."""
        path = Path(path)
        if not path.is_file():
            raise MappingError(f"Mapper.restore: file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
            meta = json.loads(str(arrays["meta"]))
        except (OSError, ValueError, KeyError) as e:
            raise MappingError(f"Mapper.restore: {path} is not a saved mapper ({e})") from None
        version = meta.get("version")
        if meta.get("format") != FORMAT or version not in (1, VERSION):
            raise MappingError(f"Mapper.restore: {path} is not a {FORMAT} file of version 1 or {VERSION}")
        config = read_toml(meta["config"])
        if version == 1:
            config = {**_VERSION_1_RULES, **config}
        mapper = cls(load_config(MappingConfig, config), meta["seed"], dtype=meta["dtype"], floor_height=meta.get("floor_height"))
        mapper._gaussians = Gaussians(**{n: jnp.asarray(arrays[f"g_{n}"]) for n in _SAVED if f"g_{n}" in arrays})
        for i, cam in enumerate(meta["cameras"]):
            frame = Frame(arrays[f"rgb_{i}"], arrays[f"depth_{i}"], camera_from_dict(cam, source=str(path)))
            mapper._frames.append(frame)
            mapper._views.append(mapper._view(frame))
        mapper._steps = [MappingStep.from_dict(s) for s in meta["steps"]]
        mapper._pair_capacity = {int(c): int(p) for c, p in meta["pair_capacity"].items()}
        return mapper


def _savez(path: str, arrays: dict) -> None:
    with open(path, "wb") as fh:  # a file object: np.savez would add ".npz" to a path
        np.savez(fh, **arrays)


def fit_views(frames: Iterable[Frame], config: MappingConfig | None = None, seed: int = 0) -> Gaussians:
    """The map fitted to ``frames`` in order (batch use of :class:`Mapper`)."""
    mapper = Mapper(config, seed)
    for frame in frames:
        mapper.add_frame(frame)
    return mapper.gaussians
