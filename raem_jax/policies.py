"""Next-best-view policies behind one interface (SPEC 7, 8): FisherRF, RaEM and the ablations.

:func:`select` scores every candidate camera with the named policy and returns a
:class:`Selection` ``(index, scores, mask_size, fell_back)``:

=====================  =========================================================================
``fisherrf``           EIG over all Gaussians (:func:`raem_jax.fisher.eig_scores`)
``raem_fisherrf``      EIG over M(p), radius ``beta1 exp(-beta2 alpha_k)``, alpha_k the AV@R risk
``uniform_radius``     EIG over M(p) with the fixed radius ``config.radius`` at every waypoint
``expected_distance``  EIG over M(p), radius ``beta1 exp(-beta2 E[d]_k)`` (E[d] instead of AV@R)
``ray_entropy``        sum over pixels of ``-sum_k w^_k log w^_k``, ``w^ = w / sum w``
``raem_ray_entropy``   the same with only the masked Gaussians' weights, renormalized among them
``random``             uniform random scores (``key``)
=====================  =========================================================================

Masks are built by :mod:`raem_jax.risk` over obstacle Gaussians only (active, above
``floor_height + floor_margin`` when a floor height is given, opacity >= ``min_opacity``).
``mask_size`` is the number of Gaussians the score is restricted to: |M(p)| for the masked
policies (0 when the mask is empty; the policy then falls back to its unmasked score and sets
``fell_back``), the number of active Gaussians for the unmasked ones. Ties in the best score go to
the lowest index. Every score is computed for all candidates in fixed-size jit-compiled chunks.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from . import fisher
from .render import FINE_TILE, ForwardContext, bin_tiles, forward_traversal, project, tiles_to_image
from . import risk
from .camera import Camera
from .gaussians import Gaussians

__all__ = [
    "POLICIES",
    "PolicyConfig",
    "Selection",
    "TrainState",
    "policy_mask",
    "ray_entropy_image",
    "ray_entropy_scores",
    "select",
    "train_state",
]

#: Policy names accepted by :func:`select`.
POLICIES = (
    "fisherrf",
    "raem_fisherrf",
    "uniform_radius",
    "expected_distance",
    "ray_entropy",
    "raem_ray_entropy",
    "random",
)
_MASKED = {"raem_fisherrf", "uniform_radius", "expected_distance", "raem_ray_entropy"}
_FISHER = {"fisherrf", "raem_fisherrf", "uniform_radius", "expected_distance"}


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Parameters of the policies (paper defaults): AV@R level, RaEM radius, floor, EIG prior."""

    eps: float = 0.1  # AV@R confidence level
    beta1: float = 0.2  # r_mask = beta1 exp(-beta2 alpha)
    beta2: float = 1.0
    radius: float = 1.0  # the uniform-radius ablation (m)
    floor_height: float | None = None  # None: no floor rule (aerial paths)
    floor_margin: float = 0.05
    min_opacity: float = 0.0  # obstacle opacity threshold (off by default)
    lam: float = 0.1  # EIG prior, relative to J^T J (fisher module docstring)
    depth_weight: float = 0.0  # adds depth_weight (dD/dw)^2 to every Fisher diagonal
    scale: float = 1.0  # score candidates at this fraction of their resolution
    chunk: int = fisher.DEFAULT_CHUNK  # views per compiled chunk

    def __post_init__(self):
        if not 0.0 < self.eps < 1.0:
            raise ValueError(f"PolicyConfig: eps must lie in (0, 1), got {self.eps}")
        for name in ("beta1", "lam", "scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PolicyConfig: {name} must be positive, got {getattr(self, name)}")
        for name in ("beta2", "radius", "floor_margin", "min_opacity", "depth_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"PolicyConfig: {name} must be non-negative, got {getattr(self, name)}")


class TrainState(NamedTuple):
    """What the policies know of training: H_train on the current map and the captured views."""

    h_train: Gaussians | None
    cameras: Camera | None


class Selection(NamedTuple):
    """The chosen candidate, every candidate's score, the mask size and whether it fell back."""

    index: int
    scores: Float[Array, " c"]
    mask_size: int
    fell_back: bool


def train_state(
    gaussians: Gaussians,
    cameras: Camera | Sequence[Camera],
    *,
    depth_weight: float = 0.0,
    chunk: int = fisher.DEFAULT_CHUNK,
) -> TrainState:
    """The training state of the captured ``cameras`` on the current map (H_train summed over them)."""
    cams = fisher.as_stacked("train_state", cameras)
    return TrainState(fisher.accumulate(gaussians, cams, depth_weight=depth_weight, chunk=chunk), cams)


# ---------------------------------------------------------------------------------- ray entropy
def _entropy_image(gaussians: Gaussians, camera: Camera, keep, pair_cap: int):
    """Ray entropy of the normalized weights of the ``keep``-weighted Gaussians, (h, w)."""
    proj = project(gaussians, camera)
    bins = bin_tiles(proj, camera.width, camera.height, pair_cap, tile=FINE_TILE)

    def entropy_fn(ctx: ForwardContext, ent):  # sum of w log w over the kept splats
        w = ctx.weight
        return ent + jnp.where(ctx.composited, w * jnp.log(jnp.where(ctx.composited, w, 1.0)), 0.0) * ctx.slot.features[0][:, None]

    zeros = jnp.zeros((bins.tiles_x * bins.tiles_y, bins.tile**2), gaussians.dtype)
    acc, _, e = forward_traversal(proj, keep[:, None], bins, slot_fn=entropy_fn, carry_init=zeros, record=False)
    s = acc[0]  # sum w
    ok = s > 0
    s_safe = jnp.where(ok, s, 1.0)
    h = jnp.where(ok, jnp.log(s_safe) - e / s_safe, 0.0)  # -sum (w/s) log(w/s)
    h = jnp.maximum(h, 0.0)
    return tiles_to_image(h, bins, camera.width, camera.height)


@functools.partial(jax.jit, static_argnames=("pair_cap",))
def _entropy_chunk(gaussians, cameras, keep, pair_cap):
    return jax.lax.map(lambda c: _entropy_image(gaussians, c, keep, pair_cap), cameras)


def ray_entropy_image(
    gaussians: Gaussians,
    camera: Camera,
    *,
    mask: Bool[Array, " n"] | None = None,
    pair_capacity: int | None = None,
) -> Float[Array, "h w"]:
    """Per-pixel entropy ``-sum_k w^_k log w^_k`` of the normalized compositing weights (SPEC 8).

    With ``mask`` only those Gaussians' weights are kept and renormalized among themselves. A
    pixel without any (kept) weight has entropy 0.
    """
    if not isinstance(camera, Camera) or camera.batch_shape:
        raise ValueError("ray_entropy_image: expected one unbatched Camera")
    cams = fisher.as_stacked("ray_entropy_image", camera, gaussians.dtype)
    cap = fisher._resolve_pair_capacity("ray_entropy_image", gaussians, cams, pair_capacity)
    return _entropy_chunk(gaussians, cams, fisher.kept_gaussians(gaussians, mask, fn="ray entropy"), cap)[0]


def ray_entropy_scores(
    gaussians: Gaussians,
    cameras: Camera | Sequence[Camera],
    *,
    mask: Bool[Array, " n"] | None = None,
    scale: float = 1.0,
    chunk: int = fisher.DEFAULT_CHUNK,
    pair_capacity: int | None = None,
) -> Float[Array, " c"]:
    """Ray-entropy score of every candidate: the sum over its pixels of :func:`ray_entropy_image`."""
    cams = fisher.as_stacked("ray_entropy_scores", cameras)
    if scale != 1.0:
        cams = cams.scaled(scale)
    cams = fisher.canonical_camera(cams, gaussians.dtype)
    cap = fisher._resolve_pair_capacity("ray_entropy_scores", gaussians, cams, pair_capacity)
    keep = fisher.kept_gaussians(gaussians, mask, fn="ray entropy")
    parts = fisher.map_chunks(lambda c, _: jnp.sum(_entropy_chunk(gaussians, c, keep, cap), (1, 2)), cams, chunk)
    return jnp.concatenate(parts)[: cams.batch_shape[0]]


# ---------------------------------------------------------------------------------- masks
def policy_mask(
    name: str, gaussians: Gaussians, path: Float[Array, "k 3"], config: PolicyConfig = PolicyConfig()
) -> Bool[Array, " n"] | None:
    """The Gaussian mask M(p) of a masked policy (SPEC 7); None for an unmasked one."""
    _check_name(name)
    if name not in _MASKED:
        return None
    obstacles = risk.obstacle_mask(
        gaussians, config.floor_height, margin=config.floor_margin, min_opacity=config.min_opacity
    )
    if name == "uniform_radius":
        radii = config.radius
    else:
        if name == "expected_distance":
            spread = jnp.zeros(gaussians.capacity, gaussians.dtype)  # AV@R with sigma = 0 is E[d]
        elif gaussians.is_anisotropic:
            spread = gaussians.covariances()
        else:
            spread = gaussians.sigmas
        alpha, _ = risk.path_risk(path, gaussians.means, spread, config.eps, obstacle_mask=obstacles)
        radii = risk.masking_radius(alpha, config.beta1, config.beta2)
    return risk.environment_mask(path, gaussians.means, radii, obstacle_mask=obstacles)


def _check_name(name: str) -> None:
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; choose one of {', '.join(POLICIES)}")


# ---------------------------------------------------------------------------------- selection
def select(
    name: str,
    gaussians: Gaussians,
    path: Float[Array, "k 3"],
    candidates: Camera | Sequence[Camera],
    state: TrainState | None,
    key: PRNGKeyArray | None,
    *,
    config: PolicyConfig = PolicyConfig(),
) -> Selection:
    """Score ``candidates`` with policy ``name`` and pick the best (SPEC 7, 8).

    ``state`` (H_train, captured views) is needed by the Fisher policies; when its ``h_train`` is
    None it is accumulated from its ``cameras`` on ``gaussians``. ``key`` is needed by ``random``.
    An empty RaEM mask falls back to the unmasked score (``fell_back=True``, ``mask_size=0``).
    """
    _check_name(name)
    if not isinstance(gaussians, Gaussians):
        raise TypeError(f"select: expected Gaussians, got {type(gaussians).__name__}")
    cams = fisher.as_stacked("select", candidates)
    n_cand = cams.batch_shape[0]

    mask = policy_mask(name, gaussians, path, config)
    fell_back = False
    if mask is None:
        mask_size = gaussians.num_active()
    else:
        mask_size = int(np.asarray(mask).sum())
        if mask_size == 0:
            mask, fell_back = None, True

    if name == "random":
        if key is None:
            raise ValueError("select: the random policy needs a PRNG key")
        scores = jax.random.uniform(key, (n_cand,), dtype=gaussians.dtype)
    elif name in ("ray_entropy", "raem_ray_entropy"):
        scores = ray_entropy_scores(gaussians, cams, mask=mask, scale=config.scale, chunk=config.chunk)
    else:
        if state is None or (state.h_train is None and state.cameras is None):
            raise ValueError(f"select: policy {name!r} needs a TrainState with h_train or the captured cameras")
        h_train = state.h_train
        if h_train is None:
            h_train = train_state(gaussians, state.cameras, depth_weight=config.depth_weight, chunk=config.chunk).h_train
        scores = fisher.eig_scores(
            gaussians,
            cams,
            h_train,
            lam=config.lam,
            mask=mask,
            depth_weight=config.depth_weight,
            scale=config.scale,
            chunk=config.chunk,
        )
    return Selection(int(jnp.argmax(scores)), scores, mask_size, fell_back)
