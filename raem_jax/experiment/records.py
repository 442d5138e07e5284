"""What a run records: one :class:`StepRecord` per step (``steps.jsonl``), the :class:`RunMetrics` of a finished run (``metrics.json``).

Each record has one writer (``to_dict``, the JSON object in the run directory) and one reader
(``from_dict``): a key the reader does not know is an error naming it, and a key that records
written before it existed lack reads as None. :func:`phase_timer` times a step's phases into its
``wall_s``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Iterator, Mapping, MutableMapping, Sequence

from ..policies import UNSEEN_MASK

__all__ = ["Evaluation", "RunMetrics", "SelectionRecord", "StepRecord", "phase_timer"]


def _fields(cls) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


#: How the run directory's JSON writes non-finite floats (strict JSON has none), read back as floats.
_NON_FINITE = {"inf": math.inf, "-inf": -math.inf, "nan": math.nan}


def _floats(value, annotation: str):
    """``value`` with the non-finite floats the JSON writer spelled as strings read back, where ``annotation`` says float."""
    if "float" not in annotation:
        return value
    if isinstance(value, str) and value in _NON_FINITE:
        return _NON_FINITE[value]
    if isinstance(value, list):
        return [_floats(v, annotation) for v in value]
    return value


def _check_keys(d: Mapping, known, required, what: str) -> None:
    """A ValueError naming the keys of ``d`` that are not ``known``, or the ``required`` ones it lacks."""
    for problem, keys in (("unknown", sorted(set(d) - set(known))), ("missing", [k for k in required if d.get(k) is None])):
        if keys:
            raise ValueError(f"{what}: {problem} key{'s' if len(keys) > 1 else ''} {', '.join(map(repr, keys))}")


def _from_dict(cls, d: Mapping, what: str):
    required = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING]
    _check_keys(d, _fields(cls), required, what)
    return cls(**{f.name: _floats(d.get(f.name), str(f.type)) for f in dataclasses.fields(cls)})


@dataclasses.dataclass(frozen=True, kw_only=True)
class Evaluation:
    """The map's evaluation after a step: per waypoint alpha_k, the AV@R-closest Gaussian, its distance's
    mean and spread, the W2 against the ground truth; their mean and joint W2 (m); the map's counts; the coverage."""

    floor_scored: list[int] | None = None  # waypoints whose AV@R-closest Gaussian is a floor splat by the ground truth
    alpha: list[float]
    closest: list[int]
    mu: list[float]
    sigma: list[float]
    w2: list[float]
    w2_mean: float
    w2_joint: float
    num_gaussians: int
    obstacle_gaussians: int | None = None
    coverage: float | None = None

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in _fields(self)}

    @classmethod
    def from_dict(cls, d: Mapping) -> Evaluation:
        return _from_dict(cls, d, "evaluation")


@dataclasses.dataclass(frozen=True, kw_only=True)
class SelectionRecord:
    """What a stage-1 or stage-2 step's policy saw and chose: the candidates, their scores, the choice and the mask."""

    candidates: dict  # around (a point or "path"), radius, aim, w2c (C, 4, 4)
    scores: list[float]
    choice: int
    masked_policy: bool | None = None
    mask_size: int | None = None
    mask_seen: int | None = None
    mask_empty: bool | None = None
    fallback: str | None = None
    oracle_w2: dict[str, float] | None = None  # the oracle's true W2 per tried candidate
    raem_mask_size_paper: int | None = None  # |M(p)| with the paper's beta1, beta2 on the map the step selected on
    uncertainty_sum: dict | None = None  # the chosen view's uncertainty image summed, before and after


#: The keys of a selection written before ``chosen_poses``, and after it.
_BEFORE_POSES = ("candidates", "scores", "choice")


@dataclasses.dataclass(frozen=True, kw_only=True)
class StepRecord:
    """One finished step of a run: its stage and policy, the chosen views, the selection (None at step 0),
    the mapping steps, the evaluation of the new map and the wall time per phase (s)."""

    step: int
    stage: int
    policy: str | None
    chosen_poses: list[dict]
    selection: SelectionRecord | None = None
    mapping: list[dict]
    evaluation: Evaluation
    wall_s: dict[str, float]
    reused_from: str | None = None  # the run directory whose stage 1 this record was copied from

    def to_dict(self) -> dict:
        """The JSON object of ``steps.jsonl``: one flat object, the selection's and evaluation's keys inline."""
        sel = {} if self.selection is None else {k: getattr(self.selection, k) for k in _fields(SelectionRecord)}
        out = {"step": self.step, "stage": self.stage, "policy": self.policy}
        out.update({k: sel[k] for k in _BEFORE_POSES if k in sel})
        out["chosen_poses"] = self.chosen_poses
        out.update({k: v for k, v in sel.items() if k not in _BEFORE_POSES})
        out["mapping"] = self.mapping
        out.update(self.evaluation.to_dict())
        out["wall_s"] = self.wall_s
        if self.reused_from is not None:
            out["reused_from"] = self.reused_from
        return out

    @classmethod
    def from_dict(cls, d: Mapping) -> StepRecord:
        """The record of one ``steps.jsonl`` object (:meth:`to_dict`); a ValueError names an unknown key."""
        sel_keys, ev_keys = set(_fields(SelectionRecord)), set(_fields(Evaluation))
        own = {"step", "stage", "policy", "chosen_poses", "mapping", "wall_s", "reused_from"}
        _check_keys(d, sel_keys | ev_keys | own, ("step", "stage", "chosen_poses", "mapping", "wall_s"), "step record")
        sel = {f.name: _floats(d[f.name], str(f.type)) for f in dataclasses.fields(SelectionRecord) if f.name in d}
        return cls(
            step=d.get("step"), stage=d.get("stage"), policy=d.get("policy"), chosen_poses=d.get("chosen_poses"),
            selection=SelectionRecord(**sel) if sel else None, mapping=d.get("mapping"),
            evaluation=Evaluation.from_dict({k: d[k] for k in ev_keys if k in d}), wall_s=d.get("wall_s"),
            reused_from=d.get("reused_from"),
        )  # fmt: skip


@dataclasses.dataclass(frozen=True, kw_only=True)
class RunMetrics:
    """A finished run's summary (``metrics.json``): what ran, the final risk estimate and its W2 (m),
    the W2 after each step, the masks and fallbacks of stage 2, and the wall time per phase (s)."""

    scene: str
    policy: str
    stage1_policy: str | None = None
    seed: int
    steps: int
    views: int
    w2_mean: float
    w2_joint: float
    w2_per_waypoint: list[float]
    alpha: list[float]
    closest: list[int]
    mu: list[float]
    sigma: list[float]
    d_hat: list[float]
    sigma_hat: float
    eps: float
    num_gaussians: int
    coverage: float | None = None
    floor_scored: list[int] | None = None
    w2_mean_per_step: list[float] | None = None
    w2_mean_after_stage1: float | None = None
    mask_sizes_stage2: list[int | None] | None = None
    raem_mask_sizes_paper_stage2: list[int | None] | None = None
    mask_seen_stage2: list[int | None] | None = None
    mask_empty_steps: list[int] | None = None
    mask_unseen_steps: list[int] | None = None
    fallback_steps: list[int] | None = None
    aim: dict[str, str] | None = None
    wall_s: dict[str, float] | None = None

    def to_dict(self) -> dict:
        """The JSON object of ``metrics.json``."""
        return {k: getattr(self, k) for k in _fields(self)}

    @classmethod
    def from_dict(cls, d: Mapping) -> RunMetrics:
        """The metrics of a ``metrics.json`` object; a ValueError names an unknown key."""
        return _from_dict(cls, d, "metrics")

    @classmethod
    def of_run(cls, records: Sequence[StepRecord], *, scene: str, policy: str, stage1_policy: str, seed: int, views: int,
               d_hat: list[float], sigma_hat: float, eps: float, stage1_views: int, aim: dict[str, str]) -> RunMetrics:
        """The metrics of a run's ``records``: the last step's evaluation, the per-step W2 and stage 2's masks."""
        last = records[-1].evaluation
        stage2 = [r.selection for r in records if r.stage == 2 and r.selection is not None]
        phases = ("sample", "score", "oracle", "capture", "fit", "evaluate")
        wall = {p: float(sum(r.wall_s.get(p, 0.0) for r in records)) for p in phases}
        wall["steps"] = float(sum(r.wall_s["total"] for r in records))
        return cls(
            scene=scene, policy=policy, stage1_policy=stage1_policy, seed=seed, steps=len(records), views=views,
            w2_mean=last.w2_mean, w2_joint=last.w2_joint, w2_per_waypoint=last.w2, alpha=last.alpha, closest=last.closest,
            mu=last.mu, sigma=last.sigma, d_hat=d_hat, sigma_hat=sigma_hat, eps=eps, num_gaussians=last.num_gaussians,
            coverage=last.coverage, floor_scored=last.floor_scored,
            w2_mean_per_step=[r.evaluation.w2_mean for r in records],
            w2_mean_after_stage1=next((r.evaluation.w2_mean for r in records if r.step == stage1_views), None),
            mask_sizes_stage2=[s.mask_size for s in stage2],
            raem_mask_sizes_paper_stage2=[s.raem_mask_size_paper for s in stage2],
            mask_seen_stage2=[s.mask_seen for s in stage2],
            mask_empty_steps=[r.step for r in records if r.selection is not None and r.selection.mask_empty],
            mask_unseen_steps=[r.step for r in records if r.selection is not None and r.selection.fallback == UNSEEN_MASK],
            fallback_steps=[r.step for r in records if r.selection is not None and r.selection.fallback],
            aim=aim, wall_s=wall,
        )  # fmt: skip


@contextlib.contextmanager
def phase_timer(wall: MutableMapping[str, float], phase: str) -> Iterator[None]:
    """Add the wall time (s) of the ``with`` block to ``wall[phase]``."""
    t = time.perf_counter()
    try:
        yield
    finally:
        wall[phase] = wall.get(phase, 0.0) + time.perf_counter() - t
