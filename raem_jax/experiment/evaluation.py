"""The evaluation of a map after each step (docs/method.md#evaluation): risk and W2 along the path, and coverage.

W2 per waypoint compares ``N(||mu_i* - p_k||, sigma_i*^2)`` of the AV@R-closest obstacle Gaussian
with ``N(d_hat_k, sigma_hat^2)``, d_hat_k the exact distance to the mesh without its floor. The
coverage is the fraction of obstacle-surface samples within ``coverage_radius`` of the path that
at least one captured view saw (:func:`surface_coverage`).
"""

from __future__ import annotations

import numpy as np

from ..gaussians import Gaussians
from .config import ExperimentConfig
from .records import Evaluation

__all__ = ["Evaluator", "FLOOR_SPLAT_GAP", "FLOOR_SPLAT_HEIGHT", "surface_coverage"]

#: A scored Gaussian within this height (m) of the floor ...
FLOOR_SPLAT_HEIGHT = 0.15
#: ... and farther than this (m) from every obstacle surface is a floor splat (:meth:`Evaluator.floor_scored`).
FLOOR_SPLAT_GAP = 0.2


def _polyline_distance(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """3D distance from points (M, 3) to the path's polyline."""
    if len(path) == 1:
        return np.linalg.norm(points - path[0], axis=1)
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(np.einsum("mkd,kd->mk", points[:, None] - a[None], ab) / np.maximum(np.sum(ab**2, -1), 1e-18), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None] - closest, axis=-1), axis=1)


def _coverage_samples(scene, path: np.ndarray, radius: float, count: int = 20000) -> np.ndarray:
    import trimesh

    samples, _ = trimesh.sample.sample_surface(scene.obstacle_mesh(), count, seed=0)
    samples = np.asarray(samples, np.float64)
    return samples[_polyline_distance(samples, path) <= radius]


def surface_coverage(samples: np.ndarray, frames) -> np.ndarray:
    """Which surface samples (M, 3) at least one of ``frames`` sees (projected inside, depth-consistent).

    **Arguments:**

    - ``samples``: world points on the obstacle surface.
    - ``frames``: captured :class:`raem_jax.frames.Frame` views.

    **Returns:** bool (M,). A sample is seen by a view when it projects into the image in front of the
    camera and its z-depth is within 2 cm + 2 % of the view's depth at that pixel.
    """
    seen = np.zeros(len(samples), bool)
    hom = np.column_stack([samples, np.ones(len(samples))])
    for f in frames:
        c = f.camera
        pc = hom @ np.asarray(c.w2c, np.float64).T
        z = pc[:, 2]
        zs = np.where(z > c.near, z, 1.0)
        u = np.floor(float(c.fx) * pc[:, 0] / zs + float(c.cx)).astype(np.int64)
        v = np.floor(float(c.fy) * pc[:, 1] / zs + float(c.cy)).astype(np.int64)
        inside = (z > c.near) & (u >= 0) & (u < c.width) & (v >= 0) & (v < c.height)
        d = np.zeros(len(samples))
        d[inside] = f.depth[v[inside], u[inside]]
        seen |= inside & (d > 0) & (np.abs(z - d) <= 0.02 + 0.02 * z)
    return seen


class Evaluator:
    """The evaluation of a map against the scene's ground truth (docs/method.md#evaluation), set up once per run.

    **Arguments:**

    - ``config``: the experiment (``evaluation.sigma_hat``, ``protocol.coverage_radius``, ``policy.floor_rule``).
    - ``scene``: the ground-truth scene.
    - ``pc``: the run's :class:`raem_jax.policies.PolicyConfig` (eps, floor and obstacle rules).

    Called on a map and the captured frames, it returns the step record's evaluation fields.
    """

    def __init__(self, config: ExperimentConfig, scene, pc):
        from ..groundtruth import surface_distance

        self.scene = scene
        self.path = np.asarray(scene.path, np.float64)
        self.pc = pc
        self.sigma_hat = config.evaluation.sigma_hat
        self.d_hat = surface_distance(scene, self.path, include_floor=not config.policy.floor_rule)
        self.samples = _coverage_samples(scene, self.path, config.protocol.coverage_radius)

    def floor_scored(self, g: Gaussians, index: np.ndarray) -> list[int]:
        """The waypoints whose AV@R-closest Gaussian is a floor splat by the ground truth's geometry.

        A floor splat: its center lies within :data:`FLOOR_SPLAT_HEIGHT` of the floor and farther
        than :data:`FLOOR_SPLAT_GAP` from the obstacle surface (the mesh without its floor), so it
        stands for the floor, not for a low obstacle. None should set a waypoint's risk.
        """
        from ..groundtruth import surface_distance

        k = np.flatnonzero(index >= 0)
        if self.pc.floor_height is None or len(k) == 0:
            return []
        centers = np.asarray(g.means, np.float64)[index[k]]
        low = centers[:, 2] - self.scene.floor_height <= FLOOR_SPLAT_HEIGHT
        far = surface_distance(self.scene, centers) > FLOOR_SPLAT_GAP
        return k[low & far].tolist()

    def obstacles(self, g: Gaussians):
        from ..risk import obstacle_mask

        return obstacle_mask(g, self.pc.floor_height, margin=self.pc.floor_margin, min_opacity=self.pc.min_opacity)

    def __call__(self, g: Gaussians, frames) -> Evaluation:
        from ..metrics import closest_distance, path_w2
        from ..risk import path_risk

        obst = self.obstacles(g)
        alpha, index = path_risk(self.path, g, self.pc.eps, obstacle_mask=obst)  # covariances when anisotropic
        mu, sigma = closest_distance(self.path, g, self.pc.eps, obstacle_mask=obst)
        per, mean, joint = path_w2(mu, sigma, self.d_hat, self.sigma_hat)
        cov = surface_coverage(self.samples, frames)
        return Evaluation(
            floor_scored=self.floor_scored(g, np.asarray(index)),
            alpha=np.asarray(alpha, np.float64).tolist(),
            closest=np.asarray(index).astype(int).tolist(),
            mu=np.asarray(mu, np.float64).tolist(),
            sigma=np.asarray(sigma, np.float64).tolist(),
            w2=np.asarray(per, np.float64).tolist(),
            w2_mean=float(mean),
            w2_joint=float(joint),
            num_gaussians=int(np.asarray(g.active_bool).sum()),
            obstacle_gaussians=int(np.asarray(obst).sum()),
            coverage=float(cov.mean()) if len(cov) else float("nan"),
        )
