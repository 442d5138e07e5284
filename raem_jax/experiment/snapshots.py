"""The map after each step, saved small for the viewer: ``maps/step_NNN.npz`` in a run directory.

The mapper's own state (``state/``) keeps only the latest step and is large (the captured images
ride along), so a run also writes, before each step's record, a compact copy of the map that step
left: the active Gaussians' centers (float32, m), standard deviations (float16, m; the mapper's
maps are isotropic), opacities and colors (uint8) and one byte of labels (obstacle: counted by the
risk; floor: born on the floor), 19 bytes a Gaussian before compression. With them go the
path's waypoints and the floor height, and, for a selection step, the mask M(p) the step
selected with: its radius per waypoint and the centers of the Gaussians it held on the map
before the step, and the policy's name and parameters. For an unmasked policy that is
RaEM-FisherRF's mask (as the run's config set it up), what RaEM would have looked at. ``docs/viewer.md`` gives the sizes.

A snapshot has one writer (:func:`write_snapshot`) and one reader (:func:`read_snapshot`); the
reader names the file and the problem for anything it does not expect.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from jaxtyping import Bool, Float, UInt8

from .._checks import atomic_write

__all__ = ["MAPS_DIR", "MapSnapshot", "read_snapshot", "snapshot_of", "snapshot_path", "write_snapshot"]

#: The folder of a run directory that holds the snapshots.
MAPS_DIR = "maps"
FORMAT, VERSION = "raem_jax.map_snapshot", 1
_OBSTACLE, _FLOOR = 1, 2  # the bits of ``labels``
#: The arrays of a snapshot file and their dtypes (the mask's two only after a selection).
_ARRAYS = {"means": np.float32, "sigma": np.float16, "opacity": np.uint8, "rgb": np.uint8, "labels": np.uint8,
           "path": np.float64, "mask_radii": np.float32, "mask_means": np.float32}  # fmt: skip


@dataclasses.dataclass(frozen=True, eq=False)
class MapSnapshot:
    """One step's map as the viewer reads it: the active Gaussians, the path, and the step's mask M(p).

    ``mask_policy`` (a name), ``mask_params`` (its parameters), ``mask_radii`` (m) and ``mask_means`` (m)
    are None at step 0 (no selection).
    """

    step: int
    means: Float[np.ndarray, "n 3"]
    sigma: Float[np.ndarray, " n"]
    opacity: UInt8[np.ndarray, " n"]
    rgb: UInt8[np.ndarray, "n 3"]
    obstacle: Bool[np.ndarray, " n"]
    floor: Bool[np.ndarray, " n"]
    path: Float[np.ndarray, "k 3"]
    floor_height: float
    mask_policy: str | None = None
    mask_params: dict | None = None
    mask_radii: Float[np.ndarray, " k"] | None = None
    mask_means: Float[np.ndarray, "m 3"] | None = None

    @property
    def num_gaussians(self) -> int:
        return len(self.means)


def snapshot_path(out_dir, step: int) -> Path:
    """The snapshot file of ``step`` in a run directory."""
    return Path(out_dir) / MAPS_DIR / f"step_{step:03d}.npz"


def snapshot_of(step: int, gaussians, obstacles, path, floor_height: float, mask=None) -> MapSnapshot:
    """The snapshot of a map: its active Gaussians, quantized as the file stores them.

    **Arguments:**

    - ``step``: the step that left this map.
    - ``gaussians``: the map (:class:`raem_jax.gaussians.Gaussians`).
    - ``obstacles``: bool (capacity,), the Gaussians the risk counts (``risk.obstacle_mask``).
    - ``path``: the waypoints (K, 3), m.
    - ``floor_height``: the scene's floor height, m.
    - ``mask``: None, or ``(policy, radii (K,) m, centers (M, 3) m of the masked Gaussians)``, the
      policy a :class:`raem_jax.policies.Policy`.

    **Returns:** :class:`MapSnapshot`, equal to what :func:`read_snapshot` gives back after :func:`write_snapshot`.
    """
    keep = np.asarray(gaussians.active_bool)
    floor = np.asarray(gaussians.floor_bool)[keep]
    policy, radii, centers = (None, None, None) if mask is None else mask
    return MapSnapshot(
        step=int(step),
        means=np.asarray(gaussians.means, np.float32)[keep],
        sigma=np.asarray(gaussians.sigmas)[keep].astype(np.float16),
        opacity=_byte(np.asarray(gaussians.opacities)[keep]),
        rgb=_byte(np.asarray(gaussians.rgb)[keep]),
        obstacle=np.asarray(obstacles, bool)[keep],
        floor=floor,
        path=np.asarray(path, np.float64).reshape(-1, 3),
        floor_height=float(floor_height),
        mask_policy=None if policy is None else policy.name,
        mask_params=None if policy is None else dict(policy.params),
        mask_radii=None if radii is None else np.broadcast_to(np.asarray(radii, np.float32), (len(np.asarray(path).reshape(-1, 3)),)).copy(),
        mask_means=None if centers is None else np.asarray(centers, np.float32).reshape(-1, 3),
    )  # fmt: skip


def _byte(x: np.ndarray) -> np.ndarray:
    """Values in [0, 1] as uint8 (0 .. 255, rounded)."""
    return np.round(np.clip(np.asarray(x, np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)


def write_snapshot(out_dir, snapshot: MapSnapshot) -> Path:
    """Write ``snapshot`` to ``maps/step_NNN.npz`` of ``out_dir`` (compressed, atomically); returns the file."""
    s = snapshot
    meta = {"format": FORMAT, "version": VERSION, "step": s.step, "floor_height": s.floor_height, "mask_policy": s.mask_policy,
            "mask_params": s.mask_params}
    labels = s.obstacle.astype(np.uint8) * _OBSTACLE | s.floor.astype(np.uint8) * _FLOOR
    arrays = {"meta": np.array(json.dumps(meta)), "means": s.means, "sigma": s.sigma, "opacity": s.opacity, "rgb": s.rgb,
              "labels": labels, "path": s.path}  # fmt: skip
    if s.mask_radii is not None:
        arrays["mask_radii"], arrays["mask_means"] = s.mask_radii, s.mask_means
    arrays = {k: v if k == "meta" else np.asarray(v, _ARRAYS[k]) for k, v in arrays.items()}
    p = snapshot_path(out_dir, s.step)

    def write(tmp):
        with open(tmp, "wb") as fh:  # a file object: np.savez would add ".npz" to a path
            np.savez_compressed(fh, **arrays)

    atomic_write(p, write)
    return p


def read_snapshot(out_dir, step: int) -> MapSnapshot:
    """The snapshot of ``step`` in ``out_dir``; a ValueError naming the file when it is missing or not one."""
    p = snapshot_path(out_dir, step)
    if not p.is_file():
        raise ValueError(f"{p}: the map of step {step} is missing")
    try:
        with np.load(p, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        meta = json.loads(str(arrays.pop("meta")))
    except (OSError, ValueError, KeyError, EOFError) as e:
        raise ValueError(f"{p}: not a map snapshot ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("version") != VERSION or meta.get("step") != step:
        raise ValueError(f"{p}: not a {FORMAT} file of version {VERSION} for step {step}")
    unknown = sorted(set(arrays) - set(_ARRAYS))
    missing = [k for k in ("means", "sigma", "opacity", "rgb", "labels", "path") if k not in arrays]
    if unknown or missing:
        raise ValueError(f"{p}: {'unknown arrays ' + ', '.join(unknown) if unknown else 'missing arrays ' + ', '.join(missing)}")
    n, k = len(arrays["means"]), len(arrays["path"])
    shapes = {"means": (n, 3), "sigma": (n,), "opacity": (n,), "rgb": (n, 3), "labels": (n,), "path": (k, 3), "mask_radii": (k,)}
    for name, shape in shapes.items():
        if name in arrays and (arrays[name].shape != shape or arrays[name].dtype != _ARRAYS[name]):
            raise ValueError(f"{p}: {name} has shape {arrays[name].shape} and dtype {arrays[name].dtype}, expected {shape} {np.dtype(_ARRAYS[name])}")
    if ("mask_radii" in arrays) != ("mask_means" in arrays) or ("mask_means" in arrays and arrays["mask_means"].shape[1:] != (3,)):
        raise ValueError(f"{p}: mask_radii and mask_means must come together, mask_means of shape (M, 3)")
    labels = arrays["labels"]
    return MapSnapshot(
        step=step, means=arrays["means"], sigma=arrays["sigma"], opacity=arrays["opacity"], rgb=arrays["rgb"],
        obstacle=(labels & _OBSTACLE) > 0, floor=(labels & _FLOOR) > 0, path=arrays["path"],
        floor_height=float(meta["floor_height"]), mask_policy=meta.get("mask_policy"), mask_params=meta.get("mask_params"),
        mask_radii=arrays.get("mask_radii"), mask_means=arrays.get("mask_means"),
    )  # fmt: skip
