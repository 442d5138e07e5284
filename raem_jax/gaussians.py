"""The Gaussian scene: 3D Gaussians with a fixed capacity and an active mask.

Arrays have a capacity (a few large buckets: powers of two from :data:`MIN_CAPACITY`) so that
jit-compiled code is not retraced every time Gaussians are added. ``active`` is a float 0/1 leaf
(``None`` means every slot is active); consumers read it through :attr:`Gaussians.mask`, which
stops its gradient, so ``jax.grad`` and optax updates on the whole pytree leave it unchanged
(Adam turns a zero gradient into a zero step). Inactive slots are also stored with a very negative
opacity logit, so they can never composite even where a consumer forgets the mask.

A map is isotropic (one log scale per Gaussian, ``log_scales``) or, imported from other 3DGS
tools, anisotropic: a full covariance kept as ``log_scales_xyz`` (N, 3) and ``quats`` (N, 4, w
first), with ``log_scales`` the mean log scale, the isotropic radius the renderer uses (the risk
reads the full covariances, :meth:`Gaussians.covariances`).

An optional ``floor`` label (N,) marks the Gaussians born on the floor (a float 0/1 leaf like
``active``, ``None`` for an unlabelled map). The mapper sets it from the surface a Gaussian's
pixel saw (``docs/mapping.md``, "Floor labels"); no render, gradient or optimizer step reads or
changes it, and :func:`raem_jax.risk.obstacle_mask` leaves labelled Gaussians out of the risk
whatever their center's height. Every operation here (padding, gathering, appending, compacting,
pruning, dtype casts) carries it along with its Gaussian.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ._checks import device_array, float_leaf, is_traced, pow2_ceil

__all__ = [
    "Gaussians",
    "MIN_CAPACITY",
    "INACTIVE_LOGIT",
    "bucket_capacity",
    "quat_to_rotmat",
]

#: Smallest capacity bucket; capacities are powers of two from here.
MIN_CAPACITY = 1024
#: Opacity logit stored in empty slots (opacity ~1e-13: below every cut-off).
INACTIVE_LOGIT = -30.0


def bucket_capacity(n: int, *, min_capacity: int = MIN_CAPACITY) -> int:
    """The capacity bucket holding ``n`` Gaussians: the smallest power of two >= max(n, min_capacity)."""
    if n < 0:
        raise ValueError(f"bucket_capacity: n must be non-negative, got {n}")
    return pow2_ceil(max(int(n), int(min_capacity), 1))


def quat_to_rotmat(quats: Float[Array, "n 4"]) -> Float[Array, "n 3 3"]:
    """Rotation matrices from quaternions (w, x, y, z), normalized first."""
    q = quats / jnp.linalg.norm(quats, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ]
    return jnp.stack(rows, -2)


def _check_finite(name: str, x) -> None:
    if x is None or is_traced(x):
        return
    if not bool(np.all(np.isfinite(np.asarray(x)))):
        raise ValueError(f"Gaussians: {name} contains NaN or inf")


class Gaussians(eqx.Module):
    """3D Gaussians: centers, log std-devs, opacity logits, colors, active mask; optionally a full covariance and floor labels.

    Isotropic unless ``log_scales_xyz`` and ``quats`` are given (then :attr:`is_anisotropic`).
    """

    means: Float[Array, "n 3"] = eqx.field(converter=float_leaf)
    log_scales: Float[Array, " n"] = eqx.field(converter=float_leaf)
    logit_opacities: Float[Array, " n"] = eqx.field(converter=float_leaf)
    rgb: Float[Array, "n 3"] = eqx.field(converter=float_leaf)
    active: Float[Array, " n"] | None = None
    log_scales_xyz: Float[Array, "n 3"] | None = None
    quats: Float[Array, "n 4"] | None = None
    floor: Float[Array, " n"] | None = None

    def __check_init__(self):
        n = self.means.shape[0] if self.means.ndim == 2 else -1
        if self.means.ndim != 2 or self.means.shape[1] != 3:
            raise ValueError(f"Gaussians: means must have shape (N, 3), got {self.means.shape}")
        expect = {
            "log_scales": (n,),
            "logit_opacities": (n,),
            "rgb": (n, 3),
            "active": (n,),
            "log_scales_xyz": (n, 3),
            "quats": (n, 4),
            "floor": (n,),
        }
        for name, shape in expect.items():
            leaf = getattr(self, name)
            if leaf is not None and tuple(leaf.shape) != shape:
                raise ValueError(f"Gaussians: {name} must have shape {shape}, got {tuple(leaf.shape)}")
        if (self.log_scales_xyz is None) != (self.quats is None):
            raise ValueError("Gaussians: log_scales_xyz and quats must be given together (anisotropic scene)")
        for name in ("means", "log_scales", "logit_opacities", "rgb", "active", "log_scales_xyz", "quats", "floor"):
            _check_finite(name, getattr(self, name))

    # ---------------------------------------------------------------- constructors
    @classmethod
    def create(
        cls,
        means,
        sigmas,
        opacities=None,
        rgb=None,
        *,
        capacity: int | Literal["bucket"] | None = None,
        dtype=None,
        floor=None,
    ) -> "Gaussians":
        """Gaussians from centers (m), standard deviations (m), opacities in (0, 1) and colors.

        Defaults: opacity 0.5 (logit 0), gray color, no floor labels (``floor``: booleans or 0/1,
        one per Gaussian). ``capacity`` pads with inactive slots (``bucket_capacity(n)`` if
        ``capacity="bucket"``).
        """
        means = np.asarray(means, dtype=float)
        n = means.shape[0]
        sigmas = np.broadcast_to(np.asarray(sigmas, dtype=float), (n,))
        if np.any(~np.isfinite(sigmas)) or np.any(sigmas <= 0):
            raise ValueError("Gaussians.create: sigmas must be positive and finite")
        if opacities is None:
            logits = np.zeros(n)
        else:
            op = np.broadcast_to(np.asarray(opacities, dtype=float), (n,))
            if np.any(~(op > 0)) or np.any(~(op < 1)):
                raise ValueError("Gaussians.create: opacities must lie in (0, 1)")
            logits = np.log(op) - np.log1p(-op)
        rgb = np.full((n, 3), 0.5) if rgb is None else np.broadcast_to(np.asarray(rgb, dtype=float), (n, 3))
        dtype = dtype or jnp.result_type(float)
        g = cls(*(device_array(np.asarray(x, dtype)) for x in (means, np.log(sigmas), logits, rgb)))
        if floor is not None:
            labels = np.broadcast_to(np.asarray(floor), (n,))
            if not np.all((labels == 0) | (labels == 1)):
                raise ValueError("Gaussians.create: floor labels must be booleans or 0/1")
            g = dataclasses.replace(g, floor=device_array(labels.astype(dtype)))
        if capacity is not None:
            g = g.with_capacity(bucket_capacity(n) if capacity == "bucket" else int(capacity))
        return g

    @classmethod
    def empty(cls, capacity: int = MIN_CAPACITY, *, dtype=None) -> "Gaussians":
        """A scene with ``capacity`` slots, none active."""
        dtype = dtype or jnp.result_type(float)
        return cls(
            jnp.zeros((capacity, 3), dtype),
            jnp.zeros((capacity,), dtype),
            jnp.full((capacity,), INACTIVE_LOGIT, dtype),
            jnp.zeros((capacity, 3), dtype),
            jnp.zeros((capacity,), dtype),
        )

    # ---------------------------------------------------------------- derived views
    @property
    def capacity(self) -> int:
        """Number of slots (active or not)."""
        return self.means.shape[0]

    @property
    def dtype(self):
        """The floating dtype the scene computes in."""
        return self.means.dtype

    @property
    def is_anisotropic(self) -> bool:
        """Whether a full covariance (``log_scales_xyz``, ``quats``) is stored."""
        return self.quats is not None

    @property
    def mask(self) -> Float[Array, " n"]:
        """Float 0/1 active mask with its gradient stopped (ones when ``active`` is None)."""
        if self.active is None:
            return jnp.ones(self.means.shape[:1], self.dtype)
        return jax.lax.stop_gradient(self.active).astype(self.dtype)

    @property
    def active_bool(self) -> Bool[Array, " n"]:
        """Boolean active mask."""
        return self.mask > 0.5

    @property
    def floor_bool(self) -> Bool[Array, " n"]:
        """Boolean floor labels, gradient stopped (all False when the map is unlabelled)."""
        if self.floor is None:
            return jnp.zeros(self.means.shape[:1], bool)
        return jax.lax.stop_gradient(self.floor) > 0.5

    @property
    def num_active(self) -> int:
        """Number of active Gaussians, a property like :attr:`capacity` (concrete; not under jit)."""
        return len(self._active_slots())

    @property
    def sigmas(self) -> Float[Array, " n"]:
        """Isotropic standard deviation sigma_i = exp(log_scale_i), meters."""
        return jnp.exp(self.log_scales)

    @property
    def opacities(self) -> Float[Array, " n"]:
        """Opacity o_i = sigmoid(logit_i)."""
        return jax.nn.sigmoid(self.logit_opacities)

    def covariances(self) -> Float[Array, "n 3 3"]:
        """Covariance Sigma_i (m^2): R diag(s^2) R^T when anisotropic, sigma_i^2 I otherwise."""
        if self.is_anisotropic:
            rot = quat_to_rotmat(self.quats)
            s2 = jnp.exp(2.0 * self.log_scales_xyz)
            return jnp.einsum("nij,nj,nkj->nik", rot, s2, rot)
        eye = jnp.eye(3, dtype=self.dtype)
        return jnp.exp(2.0 * self.log_scales)[:, None, None] * eye

    # ---------------------------------------------------------------- capacity management
    def with_capacity(self, capacity: int) -> "Gaussians":
        """Pad (with inactive slots) to ``capacity``; the active mask is materialized.

        A concrete map is padded on the host (NumPy copies, the same values), so this per-view
        bookkeeping compiles no XLA program per shape; a traced one with ``jnp``.
        """
        n = self.capacity
        if capacity < n:
            raise ValueError(f"with_capacity: capacity {capacity} is below the current size {n}")
        xp = jnp if is_traced(self) else np
        if xp is jnp:
            mask = self.mask
        else:
            mask = np.ones(n, self.dtype) if self.active is None else np.asarray(self.active).astype(self.dtype)

        def padded(x, fill):
            if x is None:
                return None
            x = xp.asarray(x)
            rows = xp.broadcast_to(xp.asarray(fill, x.dtype), (capacity - n,) + x.shape[1:])
            out = xp.concatenate([x, rows])
            return out if xp is jnp else device_array(out)

        return Gaussians(
            padded(self.means, 0.0),
            padded(self.log_scales, 0.0),
            padded(self.logit_opacities, INACTIVE_LOGIT),
            padded(self.rgb, 0.0),
            padded(mask, 0.0),
            padded(self.log_scales_xyz, 0.0),
            padded(self.quats, [1.0, 0.0, 0.0, 0.0]),
            padded(self.floor, 0.0),
        )

    def _active_slots(self) -> np.ndarray:
        """Indices of the active slots of a concrete map, read on the host."""
        if self.active is None:
            return np.arange(self.capacity)
        return np.flatnonzero(np.asarray(self.active) > 0.5)

    def _select(self, index) -> "Gaussians":
        """The Gaussians at ``index`` (concrete integer array), all marked active (gathered on the host)."""
        take = lambda x: None if x is None else device_array(np.asarray(x)[index])  # noqa: E731
        return Gaussians(
            take(self.means),
            take(self.log_scales),
            take(self.logit_opacities),
            take(self.rgb),
            None,
            take(self.log_scales_xyz),
            take(self.quats),
            take(self.floor),
        )

    def _labelled(self) -> "Gaussians":
        """This concrete map with floor labels (all 0 where it had none)."""
        if self.floor is not None:
            return self
        return dataclasses.replace(self, floor=device_array(np.zeros(self.capacity, self.dtype)))

    def compact(self, *, min_capacity: int = MIN_CAPACITY) -> "Gaussians":
        """Move the active Gaussians to the front, in order, into the smallest fitting bucket."""
        keep = self._active_slots()
        return self._select(keep).with_capacity(bucket_capacity(len(keep), min_capacity=min_capacity))

    def append(self, other: "Gaussians", *, min_capacity: int = MIN_CAPACITY) -> "Gaussians":
        """Add ``other``'s active Gaussians after this scene's active ones (capacity in buckets).

        The capacity only changes when the active count crosses a bucket, so jit-compiled
        consumers are retraced only a few times over a whole mapping run. When only one of the
        two carries floor labels, the other's Gaussians are appended as not floor.
        """
        if self.is_anisotropic != other.is_anisotropic:
            raise ValueError("append: cannot mix isotropic and anisotropic scenes")
        if self.dtype != other.dtype:
            raise ValueError(f"append: dtypes differ ({self.dtype} vs {other.dtype})")
        a, b = self._active_slots(), other._active_slots()
        total = len(a) + len(b)
        capacity = max(self.capacity, bucket_capacity(total, min_capacity=min_capacity))

        mine, theirs = self._select(a), other._select(b)
        if (mine.floor is None) != (theirs.floor is None):
            mine, theirs = mine._labelled(), theirs._labelled()
        merged = jax.tree.map(lambda x, y: device_array(np.concatenate([np.asarray(x), np.asarray(y)])), mine, theirs)
        return merged.with_capacity(capacity)

    def prune(self, keep) -> "Gaussians":
        """Deactivate the slots where ``keep`` is False (no resizing; see :meth:`compact`); floor labels stay."""
        keep = jnp.asarray(keep)
        if keep.shape != (self.capacity,):
            raise ValueError(f"prune: keep must have shape ({self.capacity},), got {keep.shape}")
        active = self.mask * keep.astype(self.dtype)
        logits = jnp.where(active > 0.5, self.logit_opacities, INACTIVE_LOGIT)
        return dataclasses.replace(self, active=active, logit_opacities=logits)

    def prune_transparent(self, min_opacity: float = 0.005) -> "Gaussians":
        """Deactivate Gaussians with opacity below ``min_opacity`` (the mapping's pruning rule)."""
        return self.prune(self.opacities >= min_opacity)

    def astype(self, dtype) -> "Gaussians":
        """The same scene in another floating dtype."""
        return jax.tree.map(lambda x: x.astype(dtype), self)
