"""The experiment's configuration (docs/method.md#protocol): nested frozen dataclasses, loaded strictly from TOML.

One TOML document per run, one table per part::

    seed = 0
    [scene]       # name = "default" (the procedural suite) or mesh = "...", path = "...", up, scale, floor_height
    [capture]     # width, height, fov_deg
    [protocol]    # initial view, stage sizes, candidates, radii, clearance, heights, coverage radius
    [mapping]     # raem_jax.mapping.MappingConfig
    [policy]      # name, stage1, modules and raem_jax.policies.PolicyConfig's fields; [policy.<name>]: a policy's own
    [evaluation]  # sigma_hat, plots

:func:`load_experiment_config` reads it with :func:`raem_jax.load_config` (an unknown or
mistyped key is an error naming it) and applies ``--set key=value`` overrides first.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path

from .. import _toml as _config
from ..candidates import AIMS, PITCH_DEG
from ..mapping import MappingConfig
from ..policies import Policy, PolicyConfig, get_policy, policy_names

__all__ = [
    "CaptureConfig",
    "EvaluationConfig",
    "ExperimentConfig",
    "PolicySection",
    "ProtocolConfig",
    "SceneConfig",
    "apply_overrides",
    "dump_experiment_config",
    "import_modules",
    "load_run_config",
    "upgrade_record",
    "load_experiment_config",
    "stage1_policy",
]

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
    """The RGB-D camera of every captured view and candidate (default 256 x 256, 90 degrees: docs/method.md#conventions)."""

    width: int = 256
    height: int = 256
    fov_deg: float = 90.0

    def __post_init__(self):
        _positive("CaptureConfig", width=self.width, height=self.height)
        if not 0 < self.fov_deg < 180:
            raise ValueError(f"CaptureConfig: fov_deg must lie in (0, 180), got {self.fov_deg}")


@dataclasses.dataclass(frozen=True)
class ProtocolConfig:
    """The staged protocol of docs/method.md#protocol (paper defaults).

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


_SHARED = {f.name for f in dataclasses.fields(PolicyConfig)} - {"floor_height"}


@dataclasses.dataclass(frozen=True)
class PolicySection:
    """``[policy]``: the policy under test, its stage-1 policy, what every policy shares, and each policy's own table.

    ``name`` is the policy under test; ``stage1`` overrides the policy that runs stage 1 (None: the
    one the policy names, :attr:`raem_jax.policies.Policy.stage1`); ``floor_rule`` leaves the
    scene's floor out of risk and masks (its height comes from the scene); ``modules`` are Python
    modules imported before the section is read, where a user registers policies of their own
    (importable from the working directory or ``PYTHONPATH``). The other keys are
    :class:`raem_jax.policies.PolicyConfig`'s. Each policy's parameters are its own table,
    ``[policy.<name>]`` (``[policy.raem_fisherrf] beta1 = 0.5``), held in ``params`` as configured
    policy objects (those that differ from their defaults, in name order, so that equal configs
    compare equal); a policy without a table runs with its defaults.
    """

    name: str = "raem_fisherrf"
    stage1: str | None = None
    floor_rule: bool = True
    modules: tuple[str, ...] = ()
    eps: float = PolicyConfig.eps
    floor_margin: float = PolicyConfig.floor_margin
    min_opacity: float = PolicyConfig.min_opacity
    lam: float = PolicyConfig.lam
    depth_weight: float = PolicyConfig.depth_weight
    scale: float = PolicyConfig.scale
    chunk: int = PolicyConfig.chunk
    params: tuple[Policy, ...] = dataclasses.field(default=(), metadata={"toml": False})

    def __post_init__(self):
        import_modules(self.modules)
        for name in (self.name, self.stage1):
            if name is not None and name not in policy_names():
                raise ValueError(f"policy: unknown policy {name!r}; choose one of {', '.join(policy_names())}")
        names = [p.name for p in self.params]
        for p in self.params:
            if not isinstance(p, Policy) or p.name not in policy_names() or type(p) is not type(get_policy(p.name)):
                raise ValueError(f"policy: params holds {p!r}, not a registered policy")
        if len(set(names)) != len(names):
            raise ValueError(f"policy: params configures a policy twice: {names}")
        # one form per meaning: a policy at its defaults is no entry, the others in name order
        canonical = tuple(sorted((p for p in self.params if p != get_policy(p.name)), key=lambda p: p.name))
        object.__setattr__(self, "params", canonical)
        self.policy_config(None)  # PolicyConfig's own checks

    def policy(self, name: str | None = None) -> Policy:
        """The configured policy ``name`` (default: the policy under test): its table's parameters, else its defaults."""
        name = self.name if name is None else name
        return next((p for p in self.params if p.name == name), None) or get_policy(name)

    @property
    def stage1_name(self) -> str:
        """The policy of stage 1: ``stage1`` if given, else the one the policy under test names."""
        return self.stage1 or self.policy().stage1_name

    def used(self) -> tuple[str, ...]:
        """The policies a run of this section runs or consults: the policy, its stage-1 policy and those it uses."""
        return tuple(dict.fromkeys((self.name, self.stage1_name, *type(self.policy()).uses)))

    def policy_config(self, floor_height: float | None) -> PolicyConfig:
        """The :class:`raem_jax.policies.PolicyConfig` of this section on a scene with ``floor_height``."""
        kwargs = {name: getattr(self, name) for name in _SHARED}
        return PolicyConfig(floor_height=floor_height if self.floor_rule else None, **kwargs)


def import_modules(modules) -> None:
    """Import ``modules`` (names), so that the policies they register are known; an error names the one that fails."""
    import importlib
    import os
    import sys

    for name in modules:
        if name in sys.modules:
            continue
        if os.getcwd() not in sys.path and "" not in sys.path:
            sys.path.append(os.getcwd())
        try:
            importlib.import_module(name)
        except ImportError as e:
            raise _config.ConfigError(f"policy.modules: cannot import {name!r} ({e})") from None


def _policy_tables(table: Mapping) -> tuple[dict, tuple[Policy, ...]]:
    """``table`` without the ``[policy.<name>]`` tables, and the policies they configure."""
    pol = table.get("policy")
    if not isinstance(pol, Mapping):
        return dict(table), ()
    modules = pol.get("modules", ())
    if isinstance(modules, (list, tuple)):
        import_modules([m for m in modules if isinstance(m, str)])
    known = policy_names()
    own = {k for n in known for k in get_policy(n).params}
    rest, params = {}, []
    for key, value in pol.items():
        if isinstance(value, Mapping):
            if key not in known:
                raise _config.ConfigError(f"[policy.{key}]: unknown policy {key!r}; choose one of {', '.join(known)}")
            params.append(_config.load_config(type(get_policy(key)), {"policy": {key: dict(value)}}, section=f"policy.{key}"))
        elif key in own and key not in _SHARED and key not in {f.name for f in dataclasses.fields(PolicySection)}:
            owners = [n for n in known if key in get_policy(n).params]
            raise _config.ConfigError(
                f"policy: {key!r} is a parameter of {', '.join(owners)}: set it in its own table, "
                f"for example policy.{owners[0]}.{key} (a [policy.{owners[0]}] table)"
            )
        else:
            rest[key] = value
    return {**table, "policy": rest}, tuple(params)


def dump_experiment_config(config: ExperimentConfig) -> str:
    """TOML text of ``config``: :func:`raem_jax.dump_config` plus the ``[policy.<name>]`` table
    of each policy the run uses that has parameters (:meth:`PolicySection.used`), after ``[policy]``."""
    text = _config.dump_config(config)
    pol = config.policy
    tables = []
    for name in pol.used():
        p = pol.policy(name)
        if p.params:
            tables.append(_config.dump_config(p, section=f"policy.{name}").rstrip())
    if not tables:
        return text
    head, sep, tail = text.partition("\n[policy]\n")
    block, nl, after = tail.partition("\n\n")
    return head + sep + block + "\n\n" + "\n\n".join(tables) + ("\n\n" + after if nl else "\n")


@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    """The evaluation (docs/method.md#evaluation): the ground truth's sigma_hat and whether to draw the plots."""

    sigma_hat: float = 1e-3
    plots: bool = True

    def __post_init__(self):
        if not self.sigma_hat >= 0:
            raise ValueError(f"EvaluationConfig: sigma_hat must be >= 0, got {self.sigma_hat}")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """One run of the staged protocol (docs/method.md#protocol): scene, capture, protocol, mapping, policy, evaluation, seed."""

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
    """The policy of stage 1: ``policy.stage1`` if given, else the one the policy under test names."""
    return config.policy.stage1_name


def _parse_value(text: str):
    """A ``--set`` value as TOML (numbers, booleans, lists, quoted strings), else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(table: Mapping, overrides: Sequence[str]) -> dict:
    """``table`` (a TOML document as dict) with ``key.sub=value`` overrides applied, as a new dict.

    **Arguments:**

    - ``table``: the parsed TOML document.
    - ``overrides``: strings ``dotted.key=value``; the value is read as TOML, else as a string.

    **Returns:** A new nested dict. Raises ``ConfigError`` for a malformed override.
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

    **Arguments:**

    - ``source``: a path to a ``.toml`` file, TOML text, a mapping, or None (the defaults: the paper's protocol).
    - ``overrides``: ``dotted.key=value`` strings (see :func:`apply_overrides`).

    **Returns:** The config. A scene's ``mesh`` and ``path`` are made absolute, relative to the config
    file's folder (to the working directory for TOML text), so the run directory's
    ``config.toml`` names the files that ran. Raises :class:`raem_jax.ConfigError`
    naming the bad key or value.
    """
    table, params = _policy_tables(apply_overrides(_config.read_toml(source), overrides))
    config = _config.load_config(ExperimentConfig, table)
    if params:
        config = dataclasses.replace(config, policy=dataclasses.replace(config.policy, params=params))
    if isinstance(source, (str, Path)) and not isinstance(source, Mapping) and config.scene.mesh is not None:
        base = Path(source).parent if (isinstance(source, Path) or str(source).endswith(".toml")) else Path.cwd()
        scene = dataclasses.replace(
            config.scene,
            mesh=str((base / config.scene.mesh).resolve()),
            path=str((base / config.scene.path).resolve()),
        )
        config = dataclasses.replace(config, scene=scene)
    return config


#: ``[policy]`` keys of run records written before each policy had its own table, by the
#: parameter they meant: the key is the parameter's name, but for the oracle's ``subset``.
_LEGACY_KEYS = {"beta1": "beta1", "beta2": "beta2", "radius": "radius", "oracle_subset": "subset"}


def load_run_config(source) -> ExperimentConfig:
    """The config a run directory's ``config.toml`` records (a path, TOML text or mapping).

    Records written before each policy had its own table keep ``beta1``, ``beta2``, ``radius`` and
    ``oracle_subset`` in ``[policy]``, where they applied to every policy of the run; they are read
    as the tables of the run's policies that have those parameters (``[policy.raem_fisherrf]``,
    ``[policy.oracle] subset``), which is what they meant.
    """
    table = dict(_config.read_toml(source))
    pol = table.get("policy")
    if isinstance(pol, Mapping) and any(k in pol and not isinstance(pol[k], Mapping) for k in _LEGACY_KEYS):
        pol = dict(pol)
        legacy = {_LEGACY_KEYS[k]: pol.pop(k) for k in list(pol) if k in _LEGACY_KEYS and not isinstance(pol[k], Mapping)}
        section = PolicySection(name=pol.get("name", PolicySection.name), stage1=pol.get("stage1"), modules=tuple(pol.get("modules", ())))
        for name in section.used():
            own = {k: v for k, v in legacy.items() if k in get_policy(name).params}
            if own:
                pol[name] = {**own, **pol.get(name, {})}
        table["policy"] = pol
    return load_experiment_config(table)


def upgrade_record(out_dir, config: ExperimentConfig) -> bool:
    """Rewrite the ``config.toml`` of ``out_dir`` in today's form when it records ``config`` in an older one.

    So that a run recorded before a change of the config's form (:func:`load_run_config`) resumes,
    and a sweep counts it as finished, instead of running it again. Returns whether it rewrote.
    """
    from . import rundir

    path = Path(out_dir) / rundir.CONFIG_FILE
    text = dump_experiment_config(config)
    try:
        recorded = path.read_text()
        if recorded == text or dump_experiment_config(load_run_config(recorded)) != text:
            return False
    except (OSError, ValueError):
        return False
    rundir.atomic_write_text(path, text)
    return True
