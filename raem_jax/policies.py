"""Next-best-view policies behind one interface (docs/method.md#policies): FisherRF, RaEM and the ablations.

A policy is one small registered frozen object (:class:`Policy`, modeled on gsplat's strategies)
holding its own parameters (``RaEMFisherRF(beta1=0.5)``), the name of the policy that runs its
stage 1 and its TOML table ``[policy.<name>]``; it has one signature: :meth:`Policy.radii` says
where its mask M(p) reaches (``None``: unmasked) and :meth:`Policy.score` scores the candidates.
Adding a policy is one frozen dataclass subclass and one :func:`register_policy` call, in any
module (an experiment config names the module in ``policy.modules``). :func:`select` scores every
candidate camera with the named (or given) policy and returns a :class:`Selection` ``(index,
scores, mask_size, fallback)``:

=====================  =========================================================================
``fisherrf``           EIG over all Gaussians (:func:`raem_jax.fisher.eig_scores`)
``raem_fisherrf``      EIG over M(p), radius ``beta1 exp(-beta2 alpha_k)``, alpha_k the AV@R risk
``uniform_radius``     EIG over M(p) with the fixed radius ``radius`` at every waypoint
``expected_distance``  EIG over M(p), radius ``beta1 exp(-beta2 E[d]_k)`` (E[d] instead of AV@R)
``ray_entropy``        sum over pixels of ``-sum_k w^_k log w^_k``, ``w^ = w / sum w``
``raem_ray_entropy``   the same with only the masked Gaussians' weights, renormalized among them
``random``             uniform random scores (``key``)
``oracle``             a diagnostic: the lowest true W2 among a subset of candidates (:class:`Oracle`)
``risk_eig``           this project's risk-targeted score: the expected fall of the soft-minimum
                       risk's variance, mixed with the unseen space near the path (:class:`RiskEIG`)
``risk_eig_variance``  its variance term alone (``mix = 0``)
``risk_eig_coverage``  its coverage term alone (``mix = 1``)
``risk_eig_s1``        ``risk_eig`` from the first view on (it runs its own stage 1)
=====================  =========================================================================

Masks are built by :mod:`raem_jax.risk` over obstacle Gaussians only (active, above
``floor_height + floor_margin`` when a floor height is given, opacity >= ``min_opacity``).
``mask_size`` is the number of Gaussians the score is restricted to: |M(p)| for the masked
policies, the number of active Gaussians for the unmasked ones. A masked policy falls back to its
unmasked score when the mask is empty or when no candidate sees it (every masked score at the
noise floor, where argmax would pick candidate 0 for no reason); ``fallback`` says which. Ties in the best score go to
the lowest index. Every score is computed for all candidates in fixed-size jit-compiled chunks.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from . import fisher, risk, unseen
from ._checks import Waypoints, check_gaussians, check_number, check_positive_int
from .camera import Camera
from .gaussians import Gaussians
from .rendering import ForwardContext, bin_tiles, forward_traversal, project, resolve_pair_capacity, tiles_to_image
from .rendering._binning import FINE_TILE

__all__ = [
    "BETA1",
    "BETA2",
    "EPS",
    "LAM",
    "ORACLE_SUBSET",
    "PRUNE",
    "RADIUS",
    "RiskEIG",
    "RiskEIGCoverage",
    "RiskEIGStage1",
    "RiskEIGVariance",
    "EMPTY_MASK",
    "ENTROPY_NOISE",
    "GroundTruth",
    "Oracle",
    "Policy",
    "PolicyConfig",
    "Selection",
    "TrainState",
    "UNSEEN_MASK",
    "get_policy",
    "policy_mask",
    "policy_mask_radii",
    "policy_names",
    "ray_entropy_image",
    "ray_entropy_scores",
    "register_policy",
    "select",
    "train_state",
]



#: The paper's defaults, one constant each: the AV@R level and RaEM's radius ``beta1 exp(-beta2 alpha)``
#: (from :mod:`raem_jax.risk`), FisherRF's EIG prior relative to J^T J (from :mod:`raem_jax.fisher`),
#: the uniform-radius ablation's radius (m) and the oracle's candidates per step.
EPS, BETA1, BETA2, LAM = risk.EPS, risk.BETA1, risk.BETA2, fisher.LAM
RADIUS, ORACLE_SUBSET = 1.0, 16


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """What every policy shares: the risk (AV@R level, floor and obstacle rules) and the scoring (EIG prior, scale).

    A policy's own parameters (RaEM's ``beta1``, ``beta2``, the ablation's ``radius``, ...) are
    fields of the policy object itself (:class:`Policy`).
    """

    eps: float = EPS  # AV@R confidence level
    floor_height: float | None = None  # None: no floor rule (aerial paths)
    floor_margin: float = 0.05
    min_opacity: float = 0.0  # obstacle opacity threshold (off by default)
    lam: float = LAM  # EIG prior, relative to J^T J (fisher module docstring)
    depth_weight: float = 0.0  # adds depth_weight (dD/dw)^2 to every Fisher diagonal
    scale: float = 1.0  # score candidates at this fraction of their resolution
    chunk: int = fisher.DEFAULT_CHUNK  # views per compiled chunk

    def __post_init__(self):
        fn = "PolicyConfig"
        check_number(fn, "eps", self.eps, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
        for name in ("lam", "scale"):
            check_number(fn, name, getattr(self, name), lo=0.0, lo_open=True)
        for name in ("floor_margin", "min_opacity", "depth_weight"):
            check_number(fn, name, getattr(self, name), lo=0.0)
        if self.floor_height is not None:
            check_number(fn, "floor_height", self.floor_height)
        check_positive_int(fn, "chunk", self.chunk)


class GroundTruth(NamedTuple):
    """What the ``oracle`` diagnostic knows beyond any policy: the path, and the true W2 a candidate gives.

    ``true_w2(indices)`` captures each listed candidate, fits it on a copy of the current map and
    returns the mean W2 (m) of the resulting risk estimate against the ground truth, one per index.
    ``picks``: the configured policies whose choices the oracle always tries (None: the registered
    defaults of :attr:`Oracle.uses`). The experiment supplies it (:mod:`raem_jax.experiment`); a
    policy never sees it.
    """

    path: Waypoints
    true_w2: Callable[[Sequence[int]], Float[np.ndarray, " s"]]
    picks: tuple[Policy, ...] | None = None


class TrainState(NamedTuple):
    """What the policies know of training: H_train on the current map and the captured views.

    ``ground_truth`` is given to the ``oracle`` diagnostic only (:class:`GroundTruth`). ``depths``:
    the captured views' z-depth images (V, H, W), meters, 0 = no hit, in the order of ``cameras``
    (the ``risk_eig`` coverage reads them). ``path``: the waypoints the selection is for;
    :func:`select` sets it to its own ``path``.
    """

    h_train: Gaussians | None
    cameras: Camera | None
    ground_truth: GroundTruth | None = None
    depths: Float[np.ndarray, "v h w"] | None = None
    path: Waypoints | None = None


#: Why a masked policy scored with its unmasked score instead (:attr:`Selection.fallback`).
EMPTY_MASK, UNSEEN_MASK = "empty mask", "unseen mask"


class Selection(NamedTuple):
    """The chosen candidate, every candidate's score, the mask size and why it fell back (if it did).

    ``fallback`` is None when the policy's own score chose; :data:`EMPTY_MASK` when M(p) held no
    Gaussian; :data:`UNSEEN_MASK` when no candidate sees M(p) (every masked score at the policy's
    noise floor, :meth:`Policy.seen`), where argmax would return candidate 0, an arbitrary view.
    ``mask_seen`` counts the candidates whose masked score rose above that floor (None for an
    unmasked policy or an empty mask).
    """

    index: int
    scores: Float[Array, " c"]
    mask_size: int
    fallback: str | None
    mask_seen: int | None = None

    @property
    def fell_back(self) -> bool:
        """Whether the unmasked score chose (an empty mask or a mask no candidate sees)."""
        return self.fallback is not None


def train_state(
    gaussians: Gaussians,
    cameras: Camera | Sequence[Camera],
    *,
    depths: Float[np.ndarray, "v h w"] | None = None,
    depth_weight: float = 0.0,
    chunk: int = fisher.DEFAULT_CHUNK,
) -> TrainState:
    """The training state of the captured ``cameras`` on the current map (H_train summed over them),
    with their captured z-depth images ``depths`` (V, H, W) when given."""
    cams = fisher.as_stacked("train_state", cameras)
    h_train = fisher.accumulate(gaussians, cams, depth_weight=depth_weight, chunk=chunk)
    return TrainState(h_train, cams, depths=None if depths is None else np.asarray(depths))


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
    """Per-pixel entropy ``-sum_k w^_k log w^_k`` of the normalized compositing weights (docs/method.md#policies).

    With ``mask`` only those Gaussians' weights are kept and renormalized among themselves. A
    pixel without any (kept) weight has entropy 0.
    """
    if not isinstance(camera, Camera) or camera.batch_shape:
        raise ValueError("ray_entropy_image: expected one unbatched Camera")
    cams = fisher.as_stacked("ray_entropy_image", camera, gaussians.dtype)
    cap = resolve_pair_capacity("ray_entropy_image", gaussians, cams, pair_capacity)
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
    cap = resolve_pair_capacity("ray_entropy_scores", gaussians, cams, pair_capacity)
    keep = fisher.kept_gaussians(gaussians, mask, fn="ray entropy")
    parts = fisher.map_chunks(lambda c, _: jnp.sum(_entropy_chunk(gaussians, c, keep, cap), (1, 2)), cams, chunk)
    return jnp.concatenate(parts)[: cams.batch_shape[0]]


# ---------------------------------------------------------------------------------- policies
#: Ulps per pixel below which a masked ray-entropy score counts as rounding noise (:meth:`Policy.seen`).
ENTROPY_NOISE = 64


@dataclasses.dataclass(frozen=True)
class Policy:
    """A next-best-view policy: a small frozen object holding its own parameters (its TOML table).

    Subclasses set :attr:`name` and override :meth:`score` (and :meth:`radii` for a masked policy);
    their dataclass fields are their parameters, read from the table ``[policy.<name>]`` of an
    experiment config. :func:`register_policy` makes them selectable by name. Both methods take the
    same arguments in every policy, so :func:`select` treats them alike; ``config`` carries what
    every policy shares (:class:`PolicyConfig`).
    """

    #: The name :func:`select` knows the policy by.
    name: ClassVar[str] = ""
    #: The policy of its family that runs stage 1 (the unmasked member); None: the policy itself.
    stage1: ClassVar[str | None] = None
    #: Other registered policies whose choices this one consults (their parameters are part of its run).
    uses: ClassVar[tuple[str, ...]] = ()
    #: True for a diagnostic that reads the ground truth (the ``oracle``), reported apart from the policies.
    diagnostic: ClassVar[bool] = False

    def radii(self, gaussians: Gaussians, path, obstacles, config: PolicyConfig):
        """Masking radius per waypoint (K,) or a scalar for M(p); ``None`` for an unmasked policy."""
        return None

    def score(self, gaussians: Gaussians, cameras: Camera, state: TrainState | None, key, mask, config: PolicyConfig):
        """Scores (C,) of the stacked candidate ``cameras``; ``mask`` is M(p), or None (unmasked)."""
        raise NotImplementedError

    def seen(self, scores: Float[Array, " c"], cameras: Camera, config: PolicyConfig) -> Bool[np.ndarray, " c"]:
        """Which candidates' masked scores rise above the noise floor: the views that see M(p).

        A masked EIG is a sum of non-negative terms, exactly 0 for a view that renders no masked
        Gaussian: the floor is 0.
        """
        return np.asarray(scores) > 0.0

    @property
    def masked(self) -> bool:
        """Whether the policy restricts its score to M(p) (it overrides :meth:`radii`)."""
        return type(self).radii is not Policy.radii

    @property
    def stage1_name(self) -> str:
        """The name of the policy that runs stage 1 for this one (:attr:`stage1`, else its own)."""
        return type(self).stage1 or self.name

    @property
    def params(self) -> dict:
        """The policy's parameters by name (its dataclass fields)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @property
    def column(self) -> str:
        """The report's column of a run of this policy: its name, then its parameters."""
        return " ".join([self.name, ",".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.params.items())]).strip()


def _h_train(policy: Policy, gaussians: Gaussians, state: TrainState | None, config: PolicyConfig) -> Gaussians:
    """H_train of the state, accumulated from its captured cameras when it has none."""
    if state is None or (state.h_train is None and state.cameras is None):
        raise ValueError(f"select: policy {policy.name!r} needs a TrainState with h_train or the captured cameras")
    if state.h_train is not None:
        return state.h_train
    return train_state(gaussians, state.cameras, depth_weight=config.depth_weight, chunk=config.chunk).h_train


class _EIG(Policy):
    """FisherRF's expected information gain (:func:`raem_jax.fisher.eig_scores`)."""

    def score(self, gaussians, cameras, state, key, mask, config):
        h_train = _h_train(self, gaussians, state, config)
        return fisher.eig_scores(
            gaussians, cameras, h_train, lam=config.lam, mask=mask, depth_weight=config.depth_weight,
            scale=config.scale, chunk=config.chunk,
        )  # fmt: skip


class _RayEntropy(Policy):
    """Sum over pixels of the ray entropy of the normalized weights (:func:`ray_entropy_scores`)."""

    stage1 = "ray_entropy"

    def score(self, gaussians, cameras, state, key, mask, config):
        return ray_entropy_scores(gaussians, cameras, mask=mask, scale=config.scale, chunk=config.chunk)

    def seen(self, scores, cameras, config):
        """Above rounding: a pixel seeing one masked Gaussian alone has entropy 0 up to a few ulps, so
        the floor is ``ENTROPY_NOISE`` ulps of the score's dtype per scored pixel (0.03 nats over a
        64 x 64 float32 view; two masked Gaussians sharing one pixel give up to log 2 = 0.69)."""
        scores = np.asarray(scores)
        pixels = round(cameras.width * config.scale) * round(cameras.height * config.scale)
        return scores > ENTROPY_NOISE * np.finfo(scores.dtype).eps * pixels


@dataclasses.dataclass(frozen=True)
class _RadiusOfRisk(Policy):
    """A mask of radius ``beta1 exp(-beta2 r_k)`` per waypoint, r_k a per-waypoint risk (:meth:`risk`)."""

    beta1: float = BETA1
    beta2: float = BETA2

    def __post_init__(self):
        check_number(type(self).__name__, "beta1", self.beta1, lo=0.0, lo_open=True)
        check_number(type(self).__name__, "beta2", self.beta2, lo=0.0)

    def risk(self, gaussians, path, obstacles, config):
        """alpha_k, the AV@R risk of each waypoint (full covariances where the map has them)."""
        alpha, _ = risk.path_risk(path, gaussians, eps=config.eps, obstacle_mask=obstacles)
        return alpha

    def radii(self, gaussians, path, obstacles, config):
        return risk.masking_radius(self.risk(gaussians, path, obstacles, config), self.beta1, self.beta2)

    @property
    def column(self) -> str:
        """``<name> b1=<beta1>``, with ``,b2=<beta2>`` when beta2 is not the paper's."""
        return f"{self.name} b1={self.beta1:g}" + ("" if self.beta2 == BETA2 else f",b2={self.beta2:g}")


class FisherRF(_EIG):
    """EIG over all Gaussians."""

    name = "fisherrf"


@dataclasses.dataclass(frozen=True)
class RaEMFisherRF(_RadiusOfRisk, _EIG):
    """EIG over M(p), radius ``beta1 exp(-beta2 alpha_k)``."""

    name = "raem_fisherrf"
    stage1 = "fisherrf"


@dataclasses.dataclass(frozen=True)
class UniformRadius(_EIG):
    """EIG over M(p) with the fixed radius ``radius`` (m) at every waypoint."""

    name = "uniform_radius"
    stage1 = "fisherrf"
    radius: float = RADIUS

    def __post_init__(self):
        check_number(type(self).__name__, "radius", self.radius, lo=0.0)

    def radii(self, gaussians, path, obstacles, config):
        return self.radius

    @property
    def column(self) -> str:
        return f"{self.name} r={self.radius:g}"


@dataclasses.dataclass(frozen=True)
class ExpectedDistance(_RadiusOfRisk, _EIG):
    """EIG over M(p), radius ``beta1 exp(-beta2 E[d]_k)`` (E[d] instead of AV@R)."""

    name = "expected_distance"
    stage1 = "fisherrf"

    def risk(self, gaussians, path, obstacles, config):
        """E[d]_k: the AV@R with every sigma 0."""
        spread = jnp.zeros(gaussians.capacity, gaussians.dtype)
        alpha, _ = risk.path_risk(path, gaussians.means, spread, config.eps, obstacle_mask=obstacles)
        return alpha

    @property
    def column(self) -> str:
        """The name alone at the paper's beta1 and beta2 (Table II's column), else with them."""
        return self.name if (self.beta1, self.beta2) == (BETA1, BETA2) else super().column


class RayEntropy(_RayEntropy):
    """Ray entropy over all Gaussians."""

    name = "ray_entropy"


@dataclasses.dataclass(frozen=True)
class RaEMRayEntropy(_RadiusOfRisk, _RayEntropy):
    """Ray entropy of the masked Gaussians' weights, renormalized among them."""

    name = "raem_ray_entropy"


class Random(Policy):
    """Uniform random scores from ``key``."""

    name = "random"

    def score(self, gaussians, cameras, state, key, mask, config):
        if key is None:
            raise ValueError("select: the random policy needs a PRNG key")
        return jax.random.uniform(key, (cameras.batch_shape[0],), dtype=gaussians.dtype)


@dataclasses.dataclass(frozen=True)
class Oracle(Policy):
    """The headroom diagnostic, never a method: the candidate whose capture and fit give the lowest true W2.

    It tries ``subset`` candidates of the step: the picks of the policies it :attr:`uses`
    (FisherRF's, RaEM-FisherRF's and ``risk_eig``'s, configured as the run configures them,
    :class:`GroundTruth`), then candidates drawn uniformly without replacement with ``key``, each
    captured and fitted on a copy of the map. Its score is ``-W2`` on that subset and ``-inf`` elsewhere, so :func:`select`
    keeps the subset's lowest W2. It bounds what a policy can gain from the step's candidates; it
    is reported apart from the policies.
    """

    name = "oracle"
    stage1 = "fisherrf"
    #: The methods whose picks it always tries: the paper's pair and this project's ``risk_eig``, so
    #: that each of their stage-2 gains is bounded by the oracle's, step by step.
    uses = ("fisherrf", "raem_fisherrf", "risk_eig")
    #: A diagnostic with access to the ground truth, not a policy a robot could run.
    diagnostic = True
    subset: int = ORACLE_SUBSET

    def __post_init__(self):
        check_positive_int(type(self).__name__, "subset", self.subset)

    @property
    def column(self) -> str:
        return self.name

    def score(self, gaussians, cameras, state, key, mask, config):
        gt = None if state is None else state.ground_truth
        if gt is None:
            raise ValueError("select: the oracle diagnostic needs the ground truth (TrainState.ground_truth); run it in an experiment")
        if key is None:
            raise ValueError("select: the oracle diagnostic needs a PRNG key (its random subset)")
        c = cameras.batch_shape[0]
        picks = gt.picks if gt.picks is not None else tuple(get_policy(p) for p in self.uses)
        own = [select(p, gaussians, gt.path, cameras, state, key, config=config).index for p in picks]
        subset = list(dict.fromkeys(own))
        rest = np.setdiff1d(np.arange(c), subset)
        extra = max(0, min(self.subset, c) - len(subset))
        order = np.asarray(jax.random.permutation(key, len(rest)))
        subset += sorted(int(i) for i in rest[order[:extra]])
        w2 = np.asarray(gt.true_w2(subset), np.float64)
        scores = np.full(c, -np.inf)
        scores[subset] = -w2
        return jnp.asarray(scores, gaussians.dtype)


#: Sensitivities below this fraction of the largest are dropped from the ``risk_eig`` variance term
#: (:meth:`RiskEIG.sensitivity`), so that its diagonals traverse only the tiles of the Gaussians
#: that matter (the dropped share of the score is below ``PRUNE`` per parameter).
PRUNE = 1e-12


@dataclasses.dataclass(frozen=True)
class RiskEIG(Policy):
    """This project's risk-targeted score: how much a view would tighten the risk estimate, and the unseen space it would see.

    The variance term is the expected fall of the risk-weighted variance of the soft-minimum risk
    (``docs/policies.md``): with ``alpha_k`` the soft minimum over obstacle Gaussians (temperature
    ``tau``, :func:`raem_jax.risk.soft_path_risk`), ``g_k`` its gradient in the means and log scales,
    ``w_k = exp(-beta2 alpha_k)`` and ``P = H_train + lambda``,

        dV(x) = sum_k w_k sum_j g_kj^2 (1 / P_j - 1 / (P_j + H(x)_j))

    (:func:`raem_jax.fisher.variance_reduction_scores` of :func:`raem_jax.risk.risk_sensitivity`).
    The coverage term is the candidate's share of rays crossing space within ``coverage_radius``
    of the path that no captured view observed, before the map's first rendered surface
    (:func:`raem_jax.unseen.coverage_scores`, voxels of ``voxel`` m, ``rays`` x ``rays`` rays). Each
    term is divided by its largest value over the candidates (a term that is 0 everywhere stays
    0) and the score is ``(1 - mix) dV / max dV + mix cov / max cov``. It shares stage 1 with the
    other policies (FisherRF's); :class:`RiskEIGStage1` runs its own.
    """

    name = "risk_eig"
    stage1 = "fisherrf"
    tau: float = risk.TAU
    beta2: float = BETA2
    mix: float = 0.5
    coverage_radius: float = unseen.RADIUS
    voxel: float = unseen.VOXEL
    rays: int = unseen.RAYS

    def __post_init__(self):
        fn = type(self).__name__
        check_number(fn, "tau", self.tau, lo=0.0, lo_open=True)
        check_number(fn, "beta2", self.beta2, lo=0.0)
        check_number(fn, "mix", self.mix, lo=0.0, hi=1.0)
        check_number(fn, "coverage_radius", self.coverage_radius, lo=0.0, lo_open=True)
        check_number(fn, "voxel", self.voxel, lo=0.0, lo_open=True)
        check_positive_int(fn, "rays", self.rays)

    @property
    def column(self) -> str:
        """The name alone at the defaults, else with the parameters that differ."""
        default = type(self)()
        changed = {k: v for k, v in self.params.items() if v != getattr(default, k)}
        return " ".join([self.name, ",".join(f"{k}={v:g}" for k, v in changed.items())]).strip()

    def _state(self, state: TrainState | None, *, depths: bool):
        if state is None or state.path is None:
            raise ValueError(f"select: policy {self.name!r} needs the path (TrainState.path, set by select)")
        if depths and (state.cameras is None or state.depths is None):
            raise ValueError(f"select: policy {self.name!r} needs the captured cameras and their depth images (TrainState.depths)")

    def sensitivity(self, gaussians: Gaussians, path, config: PolicyConfig) -> Gaussians:
        """``S_j = sum_k w_k g_kj^2`` over the obstacle Gaussians, below :data:`PRUNE` of its largest set to 0."""
        obstacles = risk.obstacle_mask(gaussians, config.floor_height, margin=config.floor_margin, min_opacity=config.min_opacity)
        alpha = risk.soft_path_risk(path, gaussians, config.eps, tau=self.tau, obstacle_mask=obstacles)
        w = jnp.where(jnp.isfinite(alpha), jnp.exp(-self.beta2 * jnp.where(jnp.isfinite(alpha), alpha, 0.0)), 0.0)
        s = risk.risk_sensitivity(path, gaussians, w, config.eps, tau=self.tau, obstacle_mask=obstacles)
        top = max(float(jnp.max(s.means)), float(jnp.max(s.log_scales)))
        return jax.tree.map(lambda x: jnp.where(x >= PRUNE * top, x, 0.0), s) if top > 0 else s

    def variance_term(self, gaussians, cameras, state, config) -> Float[Array, " c"]:
        """dV(x) per candidate (m^2)."""
        self._state(state, depths=False)
        return fisher.variance_reduction_scores(
            gaussians, cameras, _h_train(self, gaussians, state, config), self.sensitivity(gaussians, state.path, config),
            lam=config.lam, depth_weight=config.depth_weight, scale=config.scale, chunk=config.chunk,
        )  # fmt: skip

    def coverage_term(self, gaussians, cameras, state, config) -> Float[Array, " c"]:
        """The share of rays crossing unseen space near the path, per candidate."""
        self._state(state, depths=True)
        scored = max(1, min(round(cameras.width * config.scale), round(cameras.height * config.scale)))
        return unseen.coverage_scores(
            gaussians, cameras, state.path, state.cameras, state.depths, radius=self.coverage_radius, voxel=self.voxel,
            rays=min(self.rays, scored), scale=config.scale, chunk=config.chunk,
        )  # fmt: skip

    def score(self, gaussians, cameras, state, key, mask, config):
        c = cameras.batch_shape[0]
        zero = jnp.zeros((c,), gaussians.dtype)
        dv = self.variance_term(gaussians, cameras, state, config) if self.mix < 1 else zero
        cov = self.coverage_term(gaussians, cameras, state, config) if self.mix > 0 else zero
        unit = lambda x: x / jnp.where(jnp.max(x) > 0, jnp.max(x), 1.0)  # noqa: E731
        return (1.0 - self.mix) * unit(dv) + self.mix * unit(cov)


@dataclasses.dataclass(frozen=True)
class RiskEIGVariance(RiskEIG):
    """The ``risk_eig`` variance term alone (the ablation; ``mix`` = 0)."""

    name = "risk_eig_variance"
    mix: float = 0.0


@dataclasses.dataclass(frozen=True)
class RiskEIGCoverage(RiskEIG):
    """The ``risk_eig`` coverage term alone (the ablation; ``mix`` = 1)."""

    name = "risk_eig_coverage"
    mix: float = 1.0


@dataclasses.dataclass(frozen=True)
class RiskEIGStage1(RiskEIG):
    """``risk_eig`` from the first view on: it runs its own stage 1."""

    name = "risk_eig_s1"
    stage1 = None


_REGISTRY: dict[str, Policy] = {}


def register_policy(policy: Policy) -> Policy:
    """Make ``policy`` (an instance: its fields are the defaults of its parameters) selectable by name; returns it.

    A name is registered once. Its parameters must be config values (numbers, strings, booleans
    or tuples of them), so that ``[policy.<name>]`` tables can set them.
    """
    if not isinstance(policy, Policy) or not policy.name or not dataclasses.is_dataclass(policy):
        raise TypeError(f"register_policy: expected an instance of a named Policy subclass, got {policy!r}")
    if policy.name in _REGISTRY:
        raise ValueError(f"register_policy: a policy named {policy.name!r} is already registered")
    _REGISTRY[policy.name] = policy
    return policy


def policy_names() -> tuple[str, ...]:
    """The names of the registered policies, in registration order."""
    return tuple(_REGISTRY)


def get_policy(policy: str | Policy) -> Policy:
    """The registered policy of that name, with its default parameters (a :class:`Policy` is returned as is)."""
    if isinstance(policy, Policy):
        return policy
    if policy not in _REGISTRY:
        raise ValueError(f"unknown policy {policy!r}; choose one of {', '.join(_REGISTRY)}")
    return _REGISTRY[policy]


for _policy in (
    FisherRF(), RaEMFisherRF(), UniformRadius(), ExpectedDistance(), RayEntropy(), RaEMRayEntropy(), Random(), Oracle(),
    RiskEIG(), RiskEIGVariance(), RiskEIGCoverage(), RiskEIGStage1(),
):  # fmt: skip
    register_policy(_policy)
del _policy


# ---------------------------------------------------------------------------------- masks
def policy_mask_radii(
    name: str | Policy, gaussians: Gaussians, path: Waypoints, config: PolicyConfig = PolicyConfig()
) -> tuple[Float[Array, " k"], Bool[Array, " n"]] | None:
    """The radius of M(p) at each waypoint (m) and the Gaussian mask M(p) of a masked policy
    (docs/method.md#raem-mask); None for an unmasked one."""
    policy = get_policy(name)
    if not policy.masked:
        return None
    obstacles = risk.obstacle_mask(
        gaussians, config.floor_height, margin=config.floor_margin, min_opacity=config.min_opacity
    )
    radii = policy.radii(gaussians, path, obstacles, config)
    mask = risk.environment_mask(path, gaussians.means, radii, obstacle_mask=obstacles)
    return jnp.broadcast_to(jnp.asarray(radii), (np.shape(path)[0],)), mask


def policy_mask(name: str | Policy, gaussians: Gaussians, path: Waypoints, config: PolicyConfig = PolicyConfig()) -> Bool[Array, " n"] | None:
    """The Gaussian mask M(p) of a masked policy (docs/method.md#raem-mask); None for an unmasked one."""
    parts = policy_mask_radii(name, gaussians, path, config)
    return None if parts is None else parts[1]


# ---------------------------------------------------------------------------------- selection
def select(
    name: str | Policy,
    gaussians: Gaussians,
    path: Waypoints,
    candidates: Camera | Sequence[Camera],
    state: TrainState | None,
    key: PRNGKeyArray | None,
    *,
    config: PolicyConfig = PolicyConfig(),
) -> Selection:
    """Score ``candidates`` with a policy and pick the best (docs/method.md#policies).

    **Arguments:**

    - ``name``: a registered policy name (:func:`policy_names`) or a :class:`Policy`.
    - ``gaussians``: the current map.
    - ``path``: the payload robot's waypoints (K, 3).
    - ``candidates``: the candidate views: a list of cameras or a stacked camera.
    - ``state``: H_train and the captured views, needed by the Fisher policies; when its
      ``h_train`` is None it is accumulated from its ``cameras`` on ``gaussians``. The ``risk_eig``
      policies also read its ``depths``; its ``path`` is set to ``path``.
    - ``key``: a PRNG key, needed by ``random``.
    - ``config``: the policies' parameters (:class:`PolicyConfig`).

    **Returns:** ``Selection(index, scores, mask_size, fallback, mask_seen)``: the best candidate (ties to the lowest
    index), every candidate's score (C,), the number of Gaussians the score is restricted to
    (|M(p)|, or every active one for an unmasked policy) and, when the policy fell back to its
    unmasked score, why: :data:`EMPTY_MASK` (``mask_size`` is then 0) or :data:`UNSEEN_MASK`
    (no candidate's masked score rose above the noise floor); ``scores`` are then the unmasked ones.
    ``mask_seen``: how many candidates see M(p) (None for an unmasked policy or an empty mask).
    """
    policy = get_policy(name)
    check_gaussians("select", gaussians)
    cams = fisher.as_stacked("select", candidates)
    if state is not None:
        state = state._replace(path=path)

    mask = policy_mask(policy, gaussians, path, config)
    fallback, seen = None, None
    if mask is None:
        mask_size = int(gaussians.num_active)
    else:
        mask_size = int(np.asarray(mask).sum())
        if mask_size == 0:
            mask, fallback = None, EMPTY_MASK
    scores = policy.score(gaussians, cams, state, key, mask, config)
    if mask is not None:
        seen = int(policy.seen(scores, cams, config).sum())
        if seen == 0:
            scores, fallback = policy.score(gaussians, cams, state, key, None, config), UNSEEN_MASK
    return Selection(int(jnp.argmax(scores)), scores, mask_size, fallback, seen)
