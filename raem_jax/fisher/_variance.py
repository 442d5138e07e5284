"""Expected reduction of a weighted posterior variance by one view, from the view's Fisher diagonal.

With a diagonal precision ``P_j = H_train_j + lambda`` and per-parameter weights ``S_j >= 0`` (for
the risk-targeted view policy, ``S_j = sum_k w_k g_kj^2`` with ``g_k`` the gradient of waypoint
k's soft-minimum risk: :func:`raem_jax.risk.risk_sensitivity`), the weighted variance
``sum_j S_j / P_j`` falls, once view x is captured (``P -> P + H(x)``), by

    dV(x) = sum_j S_j (1 / P_j - 1 / (P_j + H(x)_j)) = sum_j S_j H(x)_j / (P_j (P_j + H(x)_j)).

It is not linear in ``H(x)``, so it needs the view's diagonal itself (the reverse moment pass of
:mod:`._moments`), not the contracted score of :mod:`._scores`. Only the Gaussians with some
``S_j > 0`` matter, so only the tiles that list one of them are traversed
(:func:`._moments.cull_tiles`): exact for those Gaussians, and the cost follows how much of the
view they cover.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..camera import Camera
from ..gaussians import Gaussians
from ._moments import view_diagonal

__all__ = ["view_variance_reduction"]


def view_variance_reduction(gaussians: Gaussians, camera: Camera, prior, sens, depth_weight, pair_cap: int, with_depth: bool):
    """``sum_j S_j H_j / (P_j (P_j + H_j))`` of one view (traceable, unbatched); ``prior`` and ``sens`` packed (N, 8)."""
    keep = jnp.any(sens > 0, -1).astype(gaussians.dtype) * gaussians.mask
    h = view_diagonal(gaussians, camera, depth_weight, pair_cap, with_depth, keep)
    return jnp.sum(jnp.where(sens > 0, sens * h / (prior * (prior + h)), 0.0))
