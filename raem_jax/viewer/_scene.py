"""What the viewer draws, as arrays: a finished run directory read into a :class:`RunView` (no viser here).

Everything comes from the run directory alone (``config.toml``, ``steps.jsonl``, ``metrics.json``,
``maps/``, ``frames/``), so a finished, resumed or copied run reads the same. Per step it gives
the map after the step, the waypoints' estimated risk alpha_k and their colors, the candidates as
camera poses with colors from their scores, the chosen view, the views captured so far and the
mask M(p) the step selected with.

Colors: the risk scale maps a distance d (m) to ``RdYlGn((d - lo) / (hi - lo))`` clipped to
[0, 1] (red: close, green: clear; :data:`RISK_RANGE`), the same for alpha_k and the true
clearance d_hat_k, and the same in every run, so two runs compare by color. A step's scores map
to ``viridis((s - min) / (max - min))`` over its finite scores (the oracle's untried candidates
score -inf and are gray).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from jaxtyping import Bool, Float, Int, UInt8

from ..experiment import rundir, snapshots
from ..experiment.config import load_run_config
from ..experiment.protocol import stage1_key
from ..experiment.records import StepRecord

__all__ = ["Frusta", "MapView", "RISK_RANGE", "RunView", "StepView", "ViewerError", "check_comparable", "colormap", "home_camera",
           "load_run", "score_colors", "side_by_side_offset", "wxyz_from_matrix"]  # fmt: skip

#: The distances (m) at the two ends of the risk colors: red at or below 0, green at or above 1.
RISK_RANGE = (0.0, 1.0)
#: The color of a value the scale cannot place (NaN, an untried candidate's -inf).
GRAY = np.array([128, 128, 128], np.uint8)
#: The captured views' colors by stage (0: the initial views, 1, 2).
STAGE_RGB = np.array([[255, 255, 255], [60, 140, 255], [255, 140, 30]], np.uint8)


class ViewerError(ValueError):
    """A run directory the viewer cannot show (not a run, unfinished, without per-step maps), or two runs it cannot compare."""


def colormap(values: Float[np.ndarray, " n"], lo: float, hi: float, name: str) -> UInt8[np.ndarray, "n 3"]:
    """Colors of ``values`` on matplotlib's colormap ``name``: ``cmap(clip((v - lo) / (hi - lo), 0, 1))``.

    **Arguments:**

    - ``values``: the numbers; +inf and -inf take the scale's ends, NaN is gray.
    - ``lo``, ``hi``: the values at the scale's two ends (``hi > lo``).
    - ``name``: a matplotlib colormap, e.g. ``"RdYlGn"``.

    **Returns:** uint8 RGB, one row per value.
    """
    from matplotlib import colormaps

    if not hi > lo:
        raise ValueError(f"colormap: need hi > lo, got lo={lo}, hi={hi}")
    v = np.asarray(values, np.float64).reshape(-1)
    t = np.clip((np.nan_to_num(v, nan=0.0, posinf=hi, neginf=lo) - lo) / (hi - lo), 0.0, 1.0)
    rgb = np.round(colormaps[name](t)[:, :3] * 255.0).astype(np.uint8)
    rgb[np.isnan(v)] = GRAY
    return rgb


def wxyz_from_matrix(r: Float[np.ndarray, "n 3 3"]) -> Float[np.ndarray, "n 4"]:
    """Unit quaternions (w, x, y, z), w >= 0, of rotation matrices (viser's order; scipy's is x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(r, np.float64).reshape(-1, 3, 3)).as_quat()[:, [3, 0, 1, 2]]
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


@dataclasses.dataclass(frozen=True, eq=False)
class Frusta:
    """Cameras to draw: their centers (m), orientations (camera to world, OpenCV axes: +z forward,
    +y down, as (w, x, y, z)), colors, and one field of view (vertical, rad) and aspect (width / height)."""

    positions: Float[np.ndarray, "c 3"]
    wxyz: Float[np.ndarray, "c 4"]
    rgb: UInt8[np.ndarray, "c 3"]
    fov: float
    aspect: float

    @classmethod
    def of_w2c(cls, w2c, rgb, fov: float, aspect: float) -> Frusta:
        """Frusta of world-to-camera matrices (C, 4, 4); ``rgb`` one color or one per camera."""
        w2c = np.asarray(w2c, np.float64).reshape(-1, 4, 4)
        c2w = np.linalg.inv(w2c)
        colors = np.broadcast_to(np.asarray(rgb, np.uint8), (len(w2c), 3)).copy()
        return cls(c2w[:, :3, 3], wxyz_from_matrix(c2w[:, :3, :3]), colors, float(fov), float(aspect))

    def __len__(self) -> int:
        return len(self.positions)


@dataclasses.dataclass(frozen=True, eq=False)
class MapView:
    """A map to draw: the active Gaussians' centers and standard deviations (m), colors, opacities in
    [0, 1], and which ones the risk counts as obstacles (the rest is floor)."""

    means: Float[np.ndarray, "n 3"]
    sigma: Float[np.ndarray, " n"]
    rgb: UInt8[np.ndarray, "n 3"]
    opacity: Float[np.ndarray, " n"]
    obstacle: Bool[np.ndarray, " n"]

    @classmethod
    def of_snapshot(cls, s: snapshots.MapSnapshot) -> MapView:
        return cls(s.means.astype(np.float32), s.sigma.astype(np.float32), s.rgb, s.opacity.astype(np.float32) / 255.0, s.obstacle)


@dataclasses.dataclass(frozen=True, eq=False)
class StepView:
    """One step of a run, as the viewer shows it.

    ``candidates`` (colored by ``scores``), ``choice`` and the mask fields are None at step 0;
    ``chosen`` are the views this step captured, ``captured`` every view captured up to it (colored by
    stage), ``captured_frames`` their indices in ``frames/``. ``mask_radii`` are M(p)'s radii per
    waypoint and ``mask_means`` the Gaussians it held, on the map before the step (``before``).
    """

    step: int
    stage: int
    policy: str | None
    map: MapView
    before: MapView | None
    alpha: Float[np.ndarray, " k"]
    alpha_rgb: UInt8[np.ndarray, "k 3"]
    w2_mean: float
    candidates: Frusta | None
    scores: Float[np.ndarray, " c"] | None
    choice: int | None
    chosen: Frusta
    captured: Frusta
    captured_frames: Int[np.ndarray, " v"]
    mask_policy: str | None
    mask_radii: Float[np.ndarray, " k"] | None
    mask_means: Float[np.ndarray, "m 3"] | None
    fallback: str | None


@dataclasses.dataclass(frozen=True, eq=False)
class RunView:
    """A finished run: its directory, label (policy and parameters), path (K, 3) m, true clearance
    d_hat_k (m) and its colors, and one :class:`StepView` per step."""

    run_dir: Path
    label: str
    scene: str
    path: Float[np.ndarray, "k 3"]
    d_hat: Float[np.ndarray, " k"]
    d_hat_rgb: UInt8[np.ndarray, "k 3"]
    floor_height: float
    steps: tuple[StepView, ...]
    stage1_key: str

    def frame_image(self, index: int) -> Path | None:
        """The captured view ``index``'s color image in ``frames/rgb/`` (None when the copy lacks it)."""
        p = self.run_dir / "frames" / "rgb" / f"{index:06d}.png"
        return p if p.is_file() else None


def _fov_aspect(pose: dict) -> tuple[float, float]:
    """Vertical field of view (rad) and aspect of a recorded camera (``frames.camera_to_dict``)."""
    return 2.0 * float(np.arctan(0.5 * pose["height"] / pose["fy"])), pose["width"] / pose["height"]


def score_colors(scores: Float[np.ndarray, " c"]) -> UInt8[np.ndarray, "c 3"]:
    """viridis over a step's finite scores (lowest dark blue, highest yellow); non-finite scores gray."""
    s = np.asarray(scores, np.float64)
    fin = np.isfinite(s)
    out = np.tile(GRAY, (len(s), 1))
    if fin.any():
        lo, hi = float(s[fin].min()), float(s[fin].max())
        t = (s[fin] - lo) / (hi - lo) if hi > lo else np.full(int(fin.sum()), 0.5)  # equal scores: the middle color
        out[fin] = colormap(t, 0.0, 1.0, "viridis")
    return out


def _label(name: str | None, params: dict | None) -> str | None:
    """A policy's name with its parameters: ``raem_fisherrf beta1=0.5, beta2=1``."""
    if name is None or not params:
        return name
    return f"{name} " + ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())


def _step_views(run: Path, records: list[StepRecord], snaps: list[snapshots.MapSnapshot]) -> tuple[StepView, ...]:
    maps = [MapView.of_snapshot(s) for s in snaps]
    poses, stages, views = [], [], []
    for r, snap, m in zip(records, snaps, maps):
        fov, aspect = _fov_aspect(r.chosen_poses[0])
        poses += [p["w2c"] for p in r.chosen_poses]
        stages += [r.stage] * len(r.chosen_poses)
        sel = r.selection
        cands = scores = None
        if sel is not None:
            scores = np.asarray(sel.scores, np.float64)
            cands = Frusta.of_w2c(sel.candidates["w2c"], score_colors(scores), fov, aspect)
        alpha = np.asarray(r.evaluation.alpha, np.float64)
        views.append(StepView(
            step=r.step, stage=r.stage, policy=r.policy, map=m, before=maps[r.step - 1] if r.step > 0 else None,
            alpha=alpha, alpha_rgb=colormap(alpha, *RISK_RANGE, "RdYlGn"), w2_mean=float(r.evaluation.w2_mean),
            candidates=cands, scores=scores, choice=None if sel is None else int(sel.choice),
            chosen=Frusta.of_w2c([p["w2c"] for p in r.chosen_poses], (255, 0, 255), fov, aspect),
            captured=Frusta.of_w2c(poses, STAGE_RGB[np.asarray(stages)], fov, aspect),
            captured_frames=np.arange(len(poses)), mask_policy=_label(snap.mask_policy, snap.mask_params),
            mask_radii=None if snap.mask_radii is None else snap.mask_radii.astype(np.float64),
            mask_means=snap.mask_means, fallback=None if sel is None else sel.fallback,
        ))  # fmt: skip
    return tuple(views)


def load_run(run_dir) -> RunView:
    """Read a finished run directory for the viewer.

    **Arguments:**

    - ``run_dir``: a run directory written by ``raem run`` (or :func:`raem_jax.experiment.run_experiment`).

    **Returns:** :class:`RunView`. Raises :class:`ViewerError`, one line naming the directory, for a
    path that is not a run directory, a run that has not finished, or one without its per-step maps.
    """
    run = Path(run_dir)
    if not run.is_dir():
        raise ViewerError(f"{run}: not a directory")
    if not (run / rundir.CONFIG_FILE).is_file():
        raise ViewerError(f"{run}: not a run directory (no {rundir.CONFIG_FILE})")
    try:
        config = load_run_config(run / rundir.CONFIG_FILE)
        records = rundir.read_steps(run)
    except ValueError as e:
        raise ViewerError(f"{run}: cannot be read ({str(e).splitlines()[0]})") from None
    total = config.protocol.num_steps
    if len(records) < total or not (run / rundir.METRICS_FILE).is_file():
        raise ViewerError(f"{run}: the run has not finished ({len(records)} of {total} steps recorded, no metrics.json); "
                          "finish it with the same `raem run` command (it resumes), then view it")  # fmt: skip
    try:
        metrics = rundir.read_metrics(run)
    except ValueError as e:
        raise ViewerError(str(e)) from None
    if not snapshots.snapshot_path(run, 0).is_file():
        raise ViewerError(f"{run}: the run has no per-step maps ({snapshots.MAPS_DIR}/); it was written before they were saved, "
                          "so run its config again into a new directory to view it")  # fmt: skip
    try:
        snaps = [snapshots.read_snapshot(run, r.step) for r in records]
    except ValueError as e:
        raise ViewerError(str(e)) from None
    path, floor_height = snaps[-1].path, snaps[-1].floor_height
    d_hat = np.asarray(metrics.d_hat, np.float64)
    if len(d_hat) != len(path):
        raise ViewerError(f"{run}: metrics.json has {len(d_hat)} clearances for a path of {len(path)} waypoints")
    return RunView(
        run_dir=run, label=config.policy.policy().column, scene=metrics.scene, path=path, d_hat=d_hat,
        d_hat_rgb=colormap(d_hat, *RISK_RANGE, "RdYlGn"), floor_height=floor_height,
        steps=_step_views(run, records, snaps), stage1_key=stage1_key(config),
    )  # fmt: skip


def check_comparable(a: RunView, b: RunView) -> None:
    """A :class:`ViewerError` unless runs ``a`` and ``b`` share stage 1 (the same scene, path, stage-1 config and views)."""
    same_path = a.path.shape == b.path.shape and np.allclose(a.path, b.path)
    if a.stage1_key != b.stage1_key or not same_path:
        raise ViewerError(f"{a.run_dir} and {b.run_dir} do not share stage 1 (scene, capture, protocol, mapping, stage-1 policy or seed "
                          "differ); compare runs of one scene and seed that differ in their stage-2 policy")  # fmt: skip


def _extent(run: RunView) -> tuple[np.ndarray, np.ndarray]:
    """A box (lo, hi) around the path and the middle 98 % of the final map's centers on each axis."""
    means = run.steps[-1].map.means
    pts = [run.path] + ([np.percentile(means, [1, 99], axis=0)] if len(means) else [])
    allp = np.concatenate(pts)
    return allp.min(0), allp.max(0)


def side_by_side_offset(a: RunView, b: RunView, gap: float = 1.0) -> Float[np.ndarray, "3"]:
    """Where to move run ``b`` to stand beside ``a``: along +x by ``a``'s width (its box's x extent) plus ``gap`` m."""
    lo, hi = _extent(a)
    blo, _ = _extent(b)
    return np.array([hi[0] - blo[0] + gap, 0.0, 0.0])


def home_camera(runs: list[RunView], offsets: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A starting view of the runs (each moved by its offset): ``(position, look_at)``, above and to the
    side of their boxes' center (moved right by 12 % of their width) at 0.75 times the boxes' diagonal."""
    boxes = [(lo + o, hi + o) for r, o in zip(runs, offsets) for lo, hi in [_extent(r)]]
    lo, hi = np.min([b[0] for b in boxes], 0), np.max([b[1] for b in boxes], 0)
    center, diag = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    center = center + np.array([0.12 * (hi - lo)[0], 0.0, 0.0])  # the scene a little left of the middle, clear of the GUI panel
    direction = np.array([-0.2, -0.45, 1.4])
    return center + 0.75 * max(diag, 1.0) * direction / np.linalg.norm(direction), center

