"""The experiment's configuration (SPEC 9): nested frozen dataclasses, loaded strictly from TOML.

One TOML document per run, one table per part::

    seed = 0
    [scene]       # name = "default" (the procedural suite) or mesh = "...", path = "...", up, scale, floor_height
    [capture]     # width, height, fov_deg
    [protocol]    # initial view, stage sizes, candidates, radii, clearance, heights, coverage radius
    [mapping]     # raem_jax.mapping.MappingConfig
    [policy]      # name, stage1 and every field of raem_jax.policies.PolicyConfig
    [evaluation]  # sigma_hat, plots

:func:`load_experiment_config` reads it with :func:`raem_jax.config.load_config` (an unknown or
mistyped key is an error naming it) and applies ``--set key=value`` overrides first.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path

from .. import _toml as _config
from ..candidates import AIMS, PITCH_DEG
from ..mapping import MappingConfig
from ..policies import PolicyConfig, policy_names

__all__ = [
    "CaptureConfig",
    "EvaluationConfig",
    "ExperimentConfig",
    "PolicySection",
    "ProtocolConfig",
    "SceneConfig",
    "apply_overrides",
    "load_experiment_config",
    "stage1_policy",
]

#: The unmasked member of each policy family, used in stage 1 (SPEC 9: "EIG over all Gaussians").
FAMILY = {
    "fisherrf": "fisherrf",
    "raem_fisherrf": "fisherrf",
    "uniform_radius": "fisherrf",
    "expected_distance": "fisherrf",
    "ray_entropy": "ray_entropy",
    "raem_ray_entropy": "ray_entropy",
    "random": "random",
    "oracle": "fisherrf",
}




def _positive(cls: str, **values) -> None:
    for name, v in values.items():
        if not v > 0:
            raise ValueError(f"{cls}: {name} must be positive, got {v}")


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """The scene: a procedural one by ``name``, or a user ``mesh`` with its ``path`` file.

    With neither given the scene is the procedural ``"default"``. ``up``, ``scale`` and
    ``floor_height`` (world meters; estimated when absent) apply to a mesh only.
    """

    name: str | None = None
    mesh: str | None = None
    path: str | None = None
    up: str = "z"
    scale: float = 1.0
    floor_height: float | None = None

    def __post_init__(self):
        if self.name is not None and self.mesh is not None:
            raise ValueError("SceneConfig: give either name (a procedural scene) or mesh (a file), not both")
        if self.mesh is None:
            if self.path is not None or self.floor_height is not None or self.up != "z" or self.scale != 1.0:
                raise ValueError("SceneConfig: path, up, scale and floor_height apply to a mesh only")
            if self.name is None:
                object.__setattr__(self, "name", "default")
        elif self.path is None:
            raise ValueError("SceneConfig: a mesh needs a path file (path = \"waypoints.csv\")")
        if self.up not in ("x", "y", "z", "-x", "-y", "-z"):
            raise ValueError(f"SceneConfig: up must be one of x, y, z, -x, -y, -z, got {self.up!r}")
        _positive("SceneConfig", scale=self.scale)


@dataclasses.dataclass(frozen=True)
class CaptureConfig:
    """The RGB-D camera of every captured view and candidate (SPEC 2: 256 x 256, 90 degrees)."""

    width: int = 256
    height: int = 256
    fov_deg: float = 90.0

    def __post_init__(self):
        _positive("CaptureConfig", width=self.width, height=self.height)
        if not 0 < self.fov_deg < 180:
            raise ValueError(f"CaptureConfig: fov_deg must lie in (0, 180), got {self.fov_deg}")


@dataclasses.dataclass(frozen=True)
class ProtocolConfig:
    """The staged protocol of SPEC 9 (paper defaults).

    ``initial_views`` lists poses ``[eye_x, eye_y, eye_z, target_x, target_y, target_z]`` (world
    meters, image up towards +z); empty gives the default view: above the first waypoint at
    ``initial_height`` over the floor (clamped to ``heights``), looking at the path's centroid.
    Stage 1 samples candidates within ``stage1_radius`` of the path, stage 2 within
    ``stage2_radius`` of the explored map's center (the mean of the active obstacle Gaussians).
    ``coverage_radius``: the obstacle surface within this distance of the path is what the
    coverage per step counts. ``stage1_aim`` and ``stage2_aim`` choose each stage's candidate
    headings (:func:`raem_jax.candidates.sample_candidate_cameras`): ``"random"`` (yaw uniform,
    pitch uniform in ``pitch_deg``, the view must see obstacle surface) or ``"anchor"`` (aimed at
    obstacle surface near the stage's anchor: the closest path point in stage 1, the explored
    map's center in stage 2; the earlier rule).
    """

    initial_views: tuple[tuple[float, float, float, float, float, float], ...] = ()
    initial_height: float = 1.2
    stage1_views: int = 5
    stage2_views: int = 5
    stage1_candidates: int = 250
    stage2_candidates: int = 250
    stage1_radius: float = 2.0
    stage2_radius: float = 2.0
    clearance: float = 0.2
    heights: tuple[float, float] = (0.5, 2.0)
    coverage_radius: float = 2.0
    stage1_aim: str = "random"
    stage2_aim: str = "random"
    pitch_deg: tuple[float, float] = PITCH_DEG

    def __post_init__(self):
        for name in ("stage1_aim", "stage2_aim"):
            if getattr(self, name) not in AIMS:
                raise ValueError(f"ProtocolConfig: {name} must be one of {', '.join(map(repr, AIMS))}, got {getattr(self, name)!r}")
        lo, hi = self.pitch_deg
        if not -90.0 <= lo <= hi <= 90.0:
            raise ValueError(f"ProtocolConfig: pitch_deg must satisfy -90 <= min <= max <= 90, got {list(self.pitch_deg)}")
        for name in ("stage1_views", "stage2_views"):
            if getattr(self, name) < 0:
                raise ValueError(f"ProtocolConfig: {name} must be >= 0, got {getattr(self, name)}")
        _positive(
            "ProtocolConfig",
            stage1_candidates=self.stage1_candidates,
            stage2_candidates=self.stage2_candidates,
            stage1_radius=self.stage1_radius,
            stage2_radius=self.stage2_radius,
            initial_height=self.initial_height,
            coverage_radius=self.coverage_radius,
        )
        if not self.clearance >= 0:
            raise ValueError(f"ProtocolConfig: clearance must be >= 0, got {self.clearance}")
        if not 0 < self.heights[0] <= self.heights[1]:
            raise ValueError(f"ProtocolConfig: heights must satisfy 0 < min <= max, got {list(self.heights)}")

    @property
    def num_steps(self) -> int:
        """Steps of a run: the initial view, then one per stage-1 and stage-2 view."""
        return 1 + self.stage1_views + self.stage2_views


def _policy_fields():
    hints = typing.get_type_hints(PolicyConfig)
    out = []
    for f in dataclasses.fields(PolicyConfig):
        if f.name == "floor_height":
            continue  # the scene's floor (see ``floor_rule``)
        out.append((f.name, hints[f.name], dataclasses.field(default=f.default)))
    return out


def _policy_post_init(self):
    for name in (self.name, self.stage1):
        if name is not None and name not in policy_names():
            raise ValueError(f"policy: unknown policy {name!r}; choose one of {', '.join(policy_names())}")
    self.policy_config(None)  # PolicyConfig's own checks


def _policy_config(self, floor_height: float | None) -> PolicyConfig:
    """The :class:`raem_jax.policies.PolicyConfig` of this section on a scene with ``floor_height``."""
    kwargs = {f.name: getattr(self, f.name) for f in dataclasses.fields(PolicyConfig) if f.name != "floor_height"}
    return PolicyConfig(floor_height=floor_height if self.floor_rule else None, **kwargs)


#: ``[policy]``: the policy under test (``name``), the stage-1 override (``stage1``; None: the
#: unmasked member of the family, :data:`FAMILY`), ``floor_rule`` (leave the scene's floor out of
#: risk and masks, SPEC 6) and every field of :class:`raem_jax.policies.PolicyConfig` but
#: ``floor_height``, which comes from the scene.
PolicySection = dataclasses.make_dataclass(
    "PolicySection",
    [
        ("name", str, dataclasses.field(default="raem_fisherrf")),
        ("stage1", str | None, dataclasses.field(default=None)),
        ("floor_rule", bool, dataclasses.field(default=True)),
        *_policy_fields(),
    ],
    frozen=True,
    namespace={"__post_init__": _policy_post_init, "policy_config": _policy_config, "__module__": __name__},
)
PolicySection.__doc__ = "The policy under test, its stage-1 policy and its PolicyConfig fields (``[policy]``)."


@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    """The evaluation (SPEC 9): the ground truth's sigma_hat and whether to draw the plots."""

    sigma_hat: float = 1e-3
    plots: bool = True

    def __post_init__(self):
        if not self.sigma_hat >= 0:
            raise ValueError(f"EvaluationConfig: sigma_hat must be >= 0, got {self.sigma_hat}")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """One run of the staged protocol (SPEC 9): scene, capture, protocol, mapping, policy, evaluation, seed."""

    scene: SceneConfig = SceneConfig()
    capture: CaptureConfig = CaptureConfig()
    protocol: ProtocolConfig = ProtocolConfig()
    mapping: MappingConfig = MappingConfig()
    policy: PolicySection = PolicySection()
    evaluation: EvaluationConfig = EvaluationConfig()
    seed: int = 0

    def __post_init__(self):
        if self.seed < 0:
            raise ValueError(f"ExperimentConfig: seed must be >= 0, got {self.seed}")


def stage1_policy(config: ExperimentConfig) -> str:
    """The policy of stage 1: ``policy.stage1`` if given, else the unmasked member of the family."""
    return config.policy.stage1 or FAMILY[config.policy.name]


def _parse_value(text: str):
    """A ``--set`` value as TOML (numbers, booleans, lists, quoted strings), else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(table: Mapping, overrides: Sequence[str]) -> dict:
    """``table`` (a TOML document as dict) with ``key.sub=value`` overrides applied, as a new dict.

    Arguments:
        table: the parsed TOML document.
        overrides: strings ``dotted.key=value``; the value is read as TOML, else as a string.

    Returns:
        A new nested dict. Raises ``ConfigError`` for a malformed override.
    """
    out = _deep_copy(table)
    for item in overrides:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key or any(not part for part in key.split(".")):
            raise _config.ConfigError(f"--set {item!r}: expected key=value (for example protocol.stage1_views=3)")
        parts = key.split(".")
        node = out
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise _config.ConfigError(f"--set {item!r}: {part!r} is a value, not a table")
            node = child
        node[parts[-1]] = _parse_value(value.strip())
    return out


def _deep_copy(table: Mapping) -> dict:
    return {k: _deep_copy(v) if isinstance(v, Mapping) else v for k, v in table.items()}


def load_experiment_config(source=None, overrides: Sequence[str] = ()) -> ExperimentConfig:
    """The :class:`ExperimentConfig` of a TOML file, TOML text or mapping, with ``--set`` overrides.

    Arguments:
        source: a path to a ``.toml`` file, TOML text, a mapping, or None (the defaults: the paper's protocol).
        overrides: ``dotted.key=value`` strings (see :func:`apply_overrides`).

    Returns:
        The config. A scene's ``mesh`` and ``path`` are made absolute, relative to the config
        file's folder (to the working directory for TOML text), so the run directory's
        ``config.toml`` names the files that ran. Raises :class:`raem_jax.config.ConfigError`
        naming the bad key or value.
    """
    table = _config.read_toml(source)
    config = _config.load_config(ExperimentConfig, apply_overrides(table, overrides))
    if isinstance(source, (str, Path)) and not isinstance(source, Mapping) and config.scene.mesh is not None:
        base = Path(source).parent if (isinstance(source, Path) or str(source).endswith(".toml")) else Path.cwd()
        scene = dataclasses.replace(
            config.scene,
            mesh=str((base / config.scene.mesh).resolve()),
            path=str((base / config.scene.path).resolve()),
        )
        config = dataclasses.replace(config, scene=scene)
    return config
