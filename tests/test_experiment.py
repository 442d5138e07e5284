"""The staged experiment (docs/method.md#protocol): end to end on the quick config, resume, stage-1 reuse, config errors."""

import dataclasses
import json
import math
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest

from raem_jax import ConfigError, load_ply, metrics, read_frames, risk
from raem_jax.experiment import (
    ExperimentConfig,
    RunDirError,
    dump_experiment_config,
    evaluation,
    load_experiment_config,
    protocol,
    run_experiment,
    stage1_key,
)
from raem_jax.groundtruth import surface_distance
from raem_jax.scenes import procedural

pytestmark = pytest.mark.user_precision  # as a user's process runs it (conftest)

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "experiments" / "configs"
QUICK = CONFIGS / "quick.toml"
#: A one-selection protocol at the quick config's resolution (shares its compiled functions).
TINY = ["protocol.stage1_views=1", "protocol.stage2_views=0", "protocol.stage1_candidates=4"]
#: One view per stage, at the quick config's resolution: the resume and stage-1 reuse tests.
SMALL = ["protocol.stage1_views=1", "protocol.stage2_views=1", "protocol.stage1_candidates=4", "protocol.stage2_candidates=4"]


class Interrupt(Exception):
    """Raised by a progress callback to stop a run in the middle of a phase."""


def _stop_at(step: int, phase: str, detail: str | None = None):
    """A progress callback that interrupts the run at ``phase`` of ``step`` (at ``detail`` within it)."""

    def progress(s, total, p, d=None):
        if s == step and phase in p and (detail is None or (d is not None and detail in d)):
            raise Interrupt(f"stopped at step {s}: {p} {d or ''}")

    return progress


def _strip(x):
    """Records and metrics without what legitimately differs between runs (wall times, provenance)."""
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in ("wall_s", "reused_from")}
    if isinstance(x, (list, tuple)):
        return [_strip(v) for v in x]
    return x


def _read(out: Path):
    steps = [json.loads(line) for line in (out / "steps.jsonl").read_text().splitlines()]
    return steps, json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick") / "run"
    config = load_experiment_config(QUICK)
    return config, out, run_experiment(config, out)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("small") / "run"
    config = load_experiment_config(QUICK, SMALL)
    return config, out, run_experiment(config, out)


# ------------------------------------------------------------------------------------ end to end
def test_runs_with_user_precision():
    """This module runs as a user's process does (x64 off, conftest), so the quick run's map is float32."""
    assert not jax.config.jax_enable_x64


def test_quick_run_outputs(quick_run):
    config, out, res = quick_run
    prot = config.protocol
    for name in ("config.toml", "map.ply", "steps.jsonl", "metrics.json", "frames/frames.json",
                 "plots/risk.png", "plots/environment.png", "plots/w2_steps.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert load_experiment_config(out / "config.toml") == config
    steps, m = _read(out)
    assert len(steps) == prot.num_steps == 1 + prot.stage1_views + prot.stage2_views
    assert [s["stage"] for s in steps] == [0] + [1] * prot.stage1_views + [2] * prot.stage2_views
    assert [s["policy"] for s in steps[1:]] == ["fisherrf"] * prot.stage1_views + ["raem_fisherrf"] * prot.stage2_views
    frames = read_frames(out / "frames")
    assert len(frames) == prot.num_steps and frames[0].depth.shape == (config.capture.height, config.capture.width)
    for s in steps[1:]:
        n_cand = prot.stage1_candidates if s["stage"] == 1 else prot.stage2_candidates
        assert len(s["scores"]) == n_cand == len(s["candidates"]["w2c"])
        assert s["choice"] == int(np.argmax(s["scores"]))
        # the chosen pose is the candidate at the choice, and it is the captured frame's camera
        np.testing.assert_array_equal(s["chosen_poses"][0]["w2c"], s["candidates"]["w2c"][s["choice"]])
        np.testing.assert_allclose(frames[s["step"]].camera.w2c, s["candidates"]["w2c"][s["choice"]], atol=1e-12)
        assert (out / "plots" / "uncertainty" / f"step_{s['step']:03d}.png").is_file()
        assert set(s["wall_s"]) >= {"sample", "score", "capture", "fit", "evaluate", "total"}
        assert s["mapping"][0]["view"] == s["step"]
        assert len(s["mapping"][0]["losses"]) == config.mapping.iterations
    stage2 = [s for s in steps if s["stage"] == 2]
    # the quick config's RaEM mask is non-empty at every stage-2 step on the default scene
    assert all(s["mask_size"] > 0 and not s["mask_empty"] and s["fallback"] is None for s in stage2)
    assert m["mask_sizes_stage2"] == [s["mask_size"] for s in stage2]
    assert m["mask_empty_steps"] == [] and m["views"] == prot.num_steps
    assert all(math.isfinite(x) for x in m["w2_per_waypoint"]) and math.isfinite(m["w2_joint"])
    assert 0 < m["coverage"] <= 1 and m["num_gaussians"] > 0
    assert res.metrics.to_dict() == m and [s.to_dict() for s in res.steps] == steps


def test_quick_run_metrics_recomputed_from_map_and_scene(quick_run):
    _, out, _ = quick_run
    _, m = _read(out)
    scene = procedural("default")
    g = load_ply(out / "map.ply")
    d_hat = surface_distance(scene, scene.path)
    np.testing.assert_allclose(m["d_hat"], d_hat, atol=1e-12)
    obst = risk.obstacle_mask(g, scene.floor_height)
    alpha, _ = risk.path_risk(scene.path, g.means, g.sigmas, 0.1, obstacle_mask=obst)
    mu, sigma = metrics.closest_distance(scene.path, g.means, g.sigmas, 0.1, obstacle_mask=obst)
    # independent W2 of two normals, per waypoint (map.ply is float32: compare to its rounding)
    w2 = np.hypot(np.asarray(mu, float) - d_hat, np.asarray(sigma, float) - 1e-3)
    np.testing.assert_allclose(m["w2_per_waypoint"], w2, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(m["w2_mean"], w2.mean(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(m["w2_joint"], math.hypot(np.linalg.norm(np.asarray(mu) - d_hat), np.linalg.norm(np.asarray(sigma) - 1e-3)), rtol=1e-4)
    np.testing.assert_allclose(m["alpha"], np.asarray(alpha), rtol=1e-4, atol=1e-5)
    assert m["num_gaussians"] == g.capacity


def test_quick_run_mask_size_is_the_ball_count(quick_run):
    """The first stage-2 mask size is a brute-force ball count on the saved stage-1 map."""
    from raem_jax.mapping import Mapper

    config, out, _ = quick_run
    steps, _ = _read(out)
    first = steps[config.protocol.stage1_views + 1]
    assert first["stage"] == 2
    g = Mapper.restore(out / "state" / "stage1.mapper").gaussians  # the map this selection saw
    scene = procedural("default")
    obst = np.asarray(risk.obstacle_mask(g, scene.floor_height))
    alpha, _ = risk.path_risk(scene.path, g.means, g.sigmas, 0.1, obstacle_mask=obst)
    raem = config.policy.policy("raem_fisherrf")
    r = raem.beta1 * np.exp(-raem.beta2 * np.asarray(alpha, float))
    d = np.linalg.norm(np.asarray(g.means, float)[None] - scene.path[:, None], axis=-1)
    brute = int((np.any(d <= r[:, None], axis=0) & obst).sum())
    assert first["mask_size"] == brute > 0


# ------------------------------------------------------------------------------------ resume
def test_resume_after_interruptions_in_stage1_and_stage2(small_run, tmp_path):
    config, full_out, _ = small_run
    out = tmp_path / "run"
    s1 = 1  # a stage-1 step, in the middle of its fit
    s2 = 2  # a stage-2 step, in the middle of its scoring
    assert config.protocol.stage1_views == 1 and config.protocol.stage2_views == 1
    with pytest.raises(Interrupt):
        run_experiment(config, out, progress=_stop_at(s1, "fit", f"iteration {config.mapping.iterations // 2}/"))
    assert len(_read_steps(out)) == s1
    with pytest.raises(Interrupt):
        run_experiment(config, out, progress=_stop_at(s2, "score"))
    assert len(_read_steps(out)) == s2
    assert not (out / "metrics.json").exists()
    run_experiment(config, out)
    steps, m = _read(out)
    full_steps, full_m = _read(full_out)
    assert _strip(steps) == _strip(full_steps)  # bitwise: the JSON floats round-trip exactly
    assert _strip(m) == _strip(full_m)
    # a rerun of a finished run changes nothing but wall times
    run_experiment(config, out)
    assert _strip(_read(out)) == _strip((full_steps, full_m))


def _read_steps(out):
    p = out / "steps.jsonl"
    return p.read_text().splitlines() if p.is_file() else []


def test_stage2_from_a_saved_stage1_equals_a_full_run(small_run, tmp_path):
    config, full_out, _ = small_run
    # a FisherRF run that stops after stage 1 shares the stage-1 key of the RaEM run
    src_cfg = load_experiment_config(QUICK, [*SMALL, 'policy.name="fisherrf"', "protocol.stage2_views=0"])
    assert stage1_key(src_cfg) == stage1_key(config)
    run_experiment(src_cfg, tmp_path / "fisherrf")
    res = run_experiment(config, tmp_path / "raem", stage1_from=tmp_path / "fisherrf")
    steps, m = _read(tmp_path / "raem")
    full_steps, full_m = _read(full_out)
    assert _strip(steps) == _strip(full_steps) and _strip(m) == _strip(full_m)
    assert all("reused_from" in s for s in steps[: config.protocol.stage1_views + 1])
    assert res.metrics.policy == "raem_fisherrf"
    # a source of another stage 1 is refused
    other = load_experiment_config(QUICK, [*SMALL, "seed=1"])
    with pytest.raises(RunDirError, match="stage 1 differs"):
        run_experiment(other, tmp_path / "other", stage1_from=tmp_path / "fisherrf")
    assert not (tmp_path / "other").exists(), "checked before the run directory is made"


# ------------------------------------------------------------------------------------ run directories
def test_changed_config_refused_unless_force(tmp_path, monkeypatch):
    cfg = load_experiment_config(QUICK, TINY)
    out = tmp_path / "run"
    run_experiment(cfg, out)
    other = dataclasses.replace(cfg, seed=3)
    calls = []
    real = protocol.build_scene
    monkeypatch.setattr(protocol, "build_scene", lambda c: calls.append(1) or real(c))
    with pytest.raises(RunDirError, match="different config.*force=True"):
        run_experiment(other, out)
    assert calls == [], "the output folder is checked before any work"
    assert (out / "config.toml").read_text() == dump_experiment_config(cfg)
    run_experiment(other, out, force=True)
    assert (out / "config.toml").read_text() == dump_experiment_config(other)
    assert _read(out)[1]["seed"] == 3
    # a non-empty folder that holds no run is never touched
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(RunDirError, match="not empty"):
        run_experiment(cfg, tmp_path / "mine", force=True)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_determinism(tmp_path):
    cfg = load_experiment_config(QUICK, TINY)
    a = run_experiment(cfg, tmp_path / "a")
    b = run_experiment(cfg, tmp_path / "b")
    same = [_strip(s.to_dict()) for s in a.steps] == [_strip(s.to_dict()) for s in b.steps]
    assert same and _strip(a.metrics.to_dict()) == _strip(b.metrics.to_dict())
    c = run_experiment(dataclasses.replace(cfg, seed=1), tmp_path / "c")
    assert c.steps[1].selection.candidates["w2c"] != a.steps[1].selection.candidates["w2c"]


def test_atomic_writes_leave_no_temporary_files(quick_run):
    _, out, _ = quick_run
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]


# ------------------------------------------------------------------------------------ configs
def test_shipped_configs_load():
    paper = load_experiment_config(CONFIGS / "paper.toml")
    assert (paper.capture.width, paper.capture.height) == (256, 256)
    p = paper.protocol
    assert (p.stage1_views, p.stage2_views, p.stage1_candidates, p.stage2_candidates) == (5, 5, 250, 250)
    assert (p.stage1_radius, p.stage2_radius, p.clearance, p.heights) == (2.0, 2.0, 0.2, (0.5, 2.0))
    assert paper.mapping.iterations == 60 and paper.policy.name == "raem_fisherrf"
    assert (paper.policy.eps, paper.policy.policy().beta1, paper.policy.policy().beta2, paper.evaluation.sigma_hat) == (0.1, 0.2, 1.0, 1e-3)
    assert paper == dataclasses.replace(ExperimentConfig(), mapping=paper.mapping)  # the defaults are the paper's
    cpu = load_experiment_config(CONFIGS / "cpu.toml")
    assert cpu.capture.width == 64 and cpu.mapping.iterations == 60 and cpu.policy.policy().beta1 == 0.2
    quick = load_experiment_config(QUICK)
    assert quick.policy.policy().beta1 != 0.2  # the demo's departure from the paper, stated in quick.toml
    assert "beta1" in QUICK.read_text().split("[scene]")[0]
    # the tables' scale: the paper's protocol at 128 x 128 (everything else the paper's)
    cpu128 = load_experiment_config(CONFIGS / "cpu128.toml")
    assert cpu128 == dataclasses.replace(paper, capture=dataclasses.replace(paper.capture, width=128, height=128))
    monastery = load_experiment_config(CONFIGS / "monastery.toml")  # the mesh itself is fetched by a script
    assert monastery.scene.up == "y" and Path(monastery.scene.path).is_file() and monastery.protocol == cpu128.protocol
    for cfg in (paper, cpu, quick, cpu128):
        assert load_experiment_config(tomllib.loads(dump_experiment_config(cfg))) == cfg


@pytest.mark.parametrize(
    "table, match",
    [
        ({"sed": 1}, "unknown key 'sed'"),
        ({"protocol": {"stage1_view": 3}}, "protocol: unknown key 'stage1_view'"),
        ({"policy": {"nmae": "fisherrf"}}, "policy: unknown key 'nmae'"),
        ({"mapping": {"iteratons": 3}}, "mapping: unknown key 'iteratons'"),
        ({"capture": {"width": "64"}}, "capture.width: expected an integer"),
        ({"protocol": {"stage1_candidates": 0}}, "stage1_candidates must be positive"),
        ({"protocol": {"heights": [2.0, 0.5]}}, "heights"),
        ({"protocol": {"initial_views": [[0, 0, 1, 1, 1]]}}, r"initial_views\[0\]: expected 6 values"),
        ({"policy": {"name": "fisher"}}, "unknown policy 'fisher'"),
        ({"policy": {"stage1": "nope"}}, "unknown policy 'nope'"),
        ({"policy": {"eps": 1.5}}, r"eps must be a finite number in \(0, 1\)"),
        ({"scene": {"name": "default", "mesh": "room.obj"}}, "either name"),
        ({"scene": {"mesh": "room.obj"}}, "needs a path file"),
        ({"scene": {"up": "y"}}, "apply to a mesh only"),
        ({"evaluation": {"sigma_hat": -1.0}}, "sigma_hat"),
        ({"seed": -1}, "seed must be >= 0"),
        ({"protocol": {"stage2_aim": "sideways"}}, "stage2_aim must be one of 'random', 'anchor'"),
        ({"protocol": {"stage1_aim": "path"}}, "stage1_aim must be one of"),
        ({"protocol": {"pitch_deg": [10.0, -30.0]}}, "pitch_deg must satisfy"),
        ({"policy": {"oracle": {"subset": 0}}}, "policy.oracle: subset"),
        ({"policy": {"risk_eig": {"mix": 1.5}}}, "policy.risk_eig: mix"),
        ({"policy": {"risk_eig": {"tau": 0.0}}}, "policy.risk_eig: tau"),
        ({"policy": {"risk_eig": {"mixx": 0.5}}}, "policy.risk_eig: unknown key 'mixx'"),
        ({"policy": {"beta1": 0.5}}, "policy.raem_fisherrf.beta1"),
        ({"policy": {"raem_fisherrf": {"beta3": 0.5}}}, "policy.raem_fisherrf: unknown key 'beta3'"),
        ({"policy": {"nope": {"x": 1}}}, "unknown policy 'nope'"),
        ({"policy": {"modules": ["no_such_module_here"]}}, "cannot import 'no_such_module_here'"),
    ],
)
def test_config_errors_name_the_problem(table, match):
    with pytest.raises(ConfigError, match=match):
        load_experiment_config(table)


def test_overrides_and_file_errors(tmp_path):
    cfg = load_experiment_config(QUICK, ["policy.name=fisherrf", "protocol.heights=[0.6, 1.5]", "seed=4"])
    assert cfg.policy.name == "fisherrf" and cfg.protocol.heights == (0.6, 1.5) and cfg.seed == 4
    with pytest.raises(ConfigError, match="expected key=value"):
        load_experiment_config(QUICK, ["policy.name"])
    with pytest.raises(ConfigError, match="unknown key 'nmae'"):
        load_experiment_config(QUICK, ["policy.nmae=x"])
    with pytest.raises(ConfigError, match="not found"):
        load_experiment_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[protocol\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_experiment_config(bad)


def test_stage1_policy_of_each_family():
    from raem_jax.experiment import stage1_policy

    expect = {"fisherrf": "fisherrf", "raem_fisherrf": "fisherrf", "uniform_radius": "fisherrf",
              "expected_distance": "fisherrf", "ray_entropy": "ray_entropy", "raem_ray_entropy": "ray_entropy", "random": "random"}
    for name, s1 in expect.items():
        assert stage1_policy(load_experiment_config({"policy": {"name": name}})) == s1
    assert stage1_policy(load_experiment_config({"policy": {"name": "raem_fisherrf", "stage1": "random"}})) == "random"


def test_surface_coverage_against_rendered_views():
    """A view sees the samples in front of it and not those behind it or occluded."""
    from raem_jax import look_at
    from raem_jax.frames import Frame

    cam = look_at((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0, 0, 1), width=32, height=32, fov_deg=90.0)
    depth = np.full((32, 32), 2.0, np.float32)  # a wall at x = 2 (z-depth 2 everywhere)
    frame = Frame(np.zeros((32, 32, 3), np.uint8), depth, cam)
    pts = np.array([[2.0, 0.3, 0.2], [1.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [2.0, 5.0, 0.0], [3.0, 0.1, 0.0]])
    seen = evaluation.surface_coverage(pts, [frame])
    # on the wall: seen; in front of the wall (not what the depth saw), behind the camera,
    # outside the field of view, behind the wall: not seen
    assert seen.tolist() == [True, False, False, False, False]


def test_mesh_scene_paths_are_relative_to_the_config_file(tmp_path):
    (tmp_path / "cfg").mkdir()
    toml = tmp_path / "cfg" / "mesh.toml"
    toml.write_text('[scene]\nmesh = "../room.obj"\npath = "path.csv"\nup = "y"\nscale = 0.5\n')
    cfg = load_experiment_config(toml)
    assert cfg.scene.mesh == str((tmp_path / "room.obj").resolve()) and cfg.scene.path == str((tmp_path / "cfg" / "path.csv").resolve())
    assert cfg.scene.up == "y" and cfg.scene.scale == 0.5 and cfg.scene.name is None
    # a missing mesh is reported before the run directory is touched
    with pytest.raises(ValueError, match="scene.mesh: file not found"):
        run_experiment(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_oracle_keeps_the_fit_of_its_lowest_w2(tmp_path):
    """The oracle's stage-2 step: each tried candidate's W2 is what capturing and fitting it on the
    stage-1 map gives (redone here from the saved stage 1 with a fresh mapper), the choice is the
    lowest, and the step's own evaluation is that of the kept fit."""
    from raem_jax import Frame
    from raem_jax.experiment import rundir
    from raem_jax.frames import camera_from_dict
    from raem_jax.groundtruth import RGBDRenderer
    from raem_jax.mapping import Mapper

    out = tmp_path / "oracle"
    config = load_experiment_config(QUICK, [*SMALL, "policy.name=oracle", "policy.oracle.subset=2"])
    run_experiment(config, out)
    steps, m = _read(out)
    s = steps[-1]
    tried = {int(k): v for k, v in s["oracle_w2"].items()}
    assert s["policy"] == "oracle" and m["stage1_policy"] == "fisherrf" and len(tried) == 2
    assert s["choice"] == min(tried, key=tried.get) and s["w2_mean"] == tried[s["choice"]] == m["w2_mean"]
    assert all(np.isneginf(float(x)) for i, x in enumerate(s["scores"]) if i not in tried)
    scene = protocol.build_scene(config)
    ev = evaluation.Evaluator(config, scene, config.policy.policy_config(scene.floor_height))
    other = next(i for i in sorted(tried) if i != s["choice"])
    with RGBDRenderer(scene) as gt:
        for i in (s["choice"], other):
            cam = camera_from_dict({**s["chosen_poses"][0], "w2c": s["candidates"]["w2c"][i]})
            mapper = Mapper.restore(rundir.state_path(out, None))
            rgb, depth = gt.render(cam)
            mapper.add_frame(Frame(rgb, depth, cam))
            assert ev(mapper.gaussians, mapper.frames).w2_mean == tried[i]


# ------------------------------------------------------------------------------------ unreadable run directories
class _SceneBuilt(Exception):
    """Raised by a patched build_scene: the run got past its checks of the run directory."""


def _run_dir_by_hand(out: Path, config: ExperimentConfig, *, state: bytes | None) -> None:
    """A run directory whose step 0 is logged, with ``state`` as its saved mapper (None: absent)."""
    (out / "state").mkdir(parents=True)
    (out / "config.toml").write_text(dump_experiment_config(config))
    step0 = {"step": 0, "stage": 0, "policy": None, "chosen_poses": [], "mapping": [], "alpha": [0.5], "closest": [0],
             "mu": [0.5], "sigma": [0.01], "w2": [0.1], "w2_mean": 0.1, "w2_joint": 0.1, "num_gaussians": 1, "wall_s": {}}
    (out / "steps.jsonl").write_text(json.dumps(step0) + "\n")
    if state is not None:
        (out / "state" / "step_000.mapper").write_bytes(state)


@pytest.mark.parametrize("state", [b"", b"PK\x03\x04 cut short"], ids=["empty", "truncated"])
def test_resume_from_an_unreadable_mapper_state_names_the_file(tmp_path, monkeypatch, state):
    """A saved mapper state that a full disk or a cut copy left unreadable: a RunDirError naming
    the file and the way out (force), before any work; with force the run starts afresh."""
    config = load_experiment_config(QUICK, TINY)
    out = tmp_path / "run"
    _run_dir_by_hand(out, config, state=state)

    def built(c):
        raise _SceneBuilt

    monkeypatch.setattr(protocol, "build_scene", built)
    with pytest.raises(RunDirError, match=r"step_000\.mapper: the saved mapper state of step 0 cannot be read .*force=True") as e:
        run_experiment(config, out)
    assert "\n" not in str(e.value)
    with pytest.raises(_SceneBuilt):  # force: past the checks, to a fresh run
        run_experiment(config, out, force=True)
    assert (out / "state" / "step_000.mapper").read_bytes() == state, "nothing is removed before the scene is built"


def test_resume_cli_names_the_unreadable_state_and_force(tmp_path, capsys):
    from raem_jax import cli

    config = load_experiment_config(QUICK, TINY)
    out = tmp_path / "run"
    _run_dir_by_hand(out, config, state=b"")
    assert cli.main(["run", str(QUICK), "--out", str(out), *(a for t in TINY for a in ("--set", t))]) == 2
    err = capsys.readouterr().err
    assert err.startswith("raem: error:") and err.count("\n") == 1, err
    assert "step_000.mapper" in err and "use --force to start it afresh" in err and "force=True" not in err


def test_a_corrupt_config_toml_is_named_as_unreadable(tmp_path, monkeypatch):
    """A run directory whose config.toml cannot be read is not "a run of a different config"."""
    config = load_experiment_config(QUICK, TINY)
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.toml").write_bytes(b"\xff\xfe [[[ not toml")
    monkeypatch.setattr(protocol, "build_scene", lambda c: pytest.fail("work started before the checks"))
    with pytest.raises(RunDirError, match=r"config\.toml: the run's config cannot be read .*force=True") as e:
        run_experiment(config, out)
    assert "different config" not in str(e.value)
    (out / "config.toml").write_text("seed = [unclosed\n")
    with pytest.raises(RunDirError, match="cannot be read"):
        run_experiment(config, out)


def test_records_of_the_earlier_config_form_read_as_the_tables_they_meant(tmp_path):
    from raem_jax.experiment.config import load_run_config, upgrade_record

    legacy = ROOT / "results" / "table2" / "seed=0,scene=corridor,policy=uniform_radius,radius=0.1" / "config.toml"
    assert "radius = 0.1" in legacy.read_text().split("[policy]")[1]  # flat, in [policy]
    c = load_run_config(legacy)
    assert c.policy.name == "uniform_radius" and c.policy.policy().radius == 0.1 and c.scene.name == "corridor"
    oracle = load_run_config({"policy": {"name": "oracle", "beta1": 0.5, "oracle_subset": 3}})
    assert oracle.policy.policy().subset == 3 and oracle.policy.policy("raem_fisherrf").beta1 == 0.5
    assert "[policy.raem_fisherrf]\nbeta1 = 0.5" in dump_experiment_config(oracle)  # the oracle's pick: part of its run
    with pytest.raises(ConfigError, match="policy.raem_fisherrf.beta1"):
        load_experiment_config({"policy": {"name": "oracle", "beta1": 0.5}})  # a user's config: today's form only
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.toml").write_text(legacy.read_text())
    assert not upgrade_record(run, dataclasses.replace(c, seed=9))  # another config: left as it is
    assert (run / "config.toml").read_text() == legacy.read_text()
    assert upgrade_record(run, c) and (run / "config.toml").read_text() == dump_experiment_config(c)
    assert not upgrade_record(run, c)  # already in today's form
