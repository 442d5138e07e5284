"""Sweeps: expansion and its errors, a two-run local sweep (shared stage 1, skip, a failing run), Ray, the CLI.

The runs use a micro protocol (48 x 48 views, the quick config's size; stage 1 is the initial view
alone, stage 2 one view from 4 candidates; 2 mapping iterations). Compiling dominates (about a
minute per fresh process), so the two-run sweeps run in this process (an executor of one thread:
they share the compiled functions of the experiment tests), and one run of the initial view alone
goes through each real backend, the spawn process pool and Ray, compared with the same run here.
"""

import concurrent.futures
import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from raem_jax import cli
from raem_jax import sweep as sweep_mod
from raem_jax.experiment import dump_experiment_config, load_experiment_config, run_experiment, stage1_key, stage1_policy
from raem_jax.sweep import SweepError, load_sweep, run_sweep

pytestmark = pytest.mark.user_precision  # as a user's process runs it (conftest)

ROOT = Path(__file__).resolve().parents[1]

MICRO = """\
seed = 0
[scene]
name = "default"
[capture]
width = 48
height = 48
[protocol]
stage1_views = 0
stage2_views = 1
stage1_candidates = 4
stage2_candidates = 4
[mapping]
iterations = 2
window = 1
[policy]
name = "raem_fisherrf"
[policy.raem_fisherrf]
beta1 = 0.5
[evaluation]
plots = false
"""

TWO_RUNS = 'base = "micro.toml"\n[grid]\n"policy.name" = ["fisherrf", "raem_fisherrf"]\n'


#: A finished run's metrics.json as a stand-in run writes it (every key the reader needs).
_FAKE_METRICS = {"scene": "default", "policy": "fisherrf", "seed": 0, "steps": 2, "views": 2, "w2_mean": 0.5, "w2_joint": 1.0,
                 "w2_per_waypoint": [0.5], "alpha": [0.4], "closest": [0], "mu": [0.4], "sigma": [0.01], "d_hat": [0.4],
                 "sigma_hat": 1e-3, "eps": 0.1, "num_gaussians": 10, "mask_empty_steps": []}  # fmt: skip


def _write(folder: Path, sweep_text: str, name: str = "sweep.toml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "micro.toml").write_text(MICRO)
    (folder / name).write_text(sweep_text)
    return folder / name


def _strip(x):
    """Metrics and records without what legitimately differs between runs (wall times, provenance)."""
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in ("wall_s", "reused_from")}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def _steps(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "steps.jsonl").read_text().splitlines()]


# ------------------------------------------------------------------------------------ expansion
def test_expansion_grid_zip_variants(tmp_path):
    path = _write(tmp_path / "sw", """\
base = "micro.toml"
[set]
"protocol.stage2_candidates" = 5
[grid]
"scene.name" = ["default", "office"]
seed = [0, 1]
[zip]
"policy.raem_fisherrf.beta1" = [0.5, 1.0]
"policy.raem_fisherrf.beta2" = [1.0, 0.5]
"policy.uniform_radius.radius" = [0.5, 2.0]
[[variants]]
"policy.name" = "raem_fisherrf"
[[variants]]
policy = { name = "uniform_radius" }
""")
    sweep = load_sweep(path)
    assert sweep.base == (tmp_path / "sw" / "micro.toml").resolve()
    assert len(sweep.runs) == 2 * 2 * 2 * 2
    first, last = sweep.runs[0], sweep.runs[-1]
    assert first.name == "scene=default,seed=0,beta1=0.5,beta2=1.0,radius=0.5,policy=raem_fisherrf"
    assert last.name == "scene=office,seed=1,beta1=1.0,beta2=0.5,radius=2.0,policy=uniform_radius"
    assert last.overrides == ('protocol.stage2_candidates=5', 'scene.name="office"', "seed=1", "policy.raem_fisherrf.beta1=1.0",
                              "policy.raem_fisherrf.beta2=0.5", "policy.uniform_radius.radius=2.0", 'policy.name="uniform_radius"')
    c = last.config
    raem = c.policy.policy("raem_fisherrf")
    assert (c.scene.name, c.seed, raem.beta1, raem.beta2, c.policy.name, c.policy.policy().radius) == ("office", 1, 1.0, 0.5, "uniform_radius", 2.0)
    # a policy's table is part of the runs that use it only: these differ in it, so none is a duplicate
    assert "[policy.uniform_radius]\nradius = 2.0" in dump_experiment_config(c) and "[policy.raem_fisherrf]" not in dump_experiment_config(c)
    assert all(r.config.protocol.stage2_candidates == 5 and r.config.capture.width == 48 for r in sweep.runs)
    # the zip advances its lists together: never beta1 = 0.5 with beta2 = 0.5
    assert {(r.config.policy.policy("raem_fisherrf").beta1, r.config.policy.policy("raem_fisherrf").beta2) for r in sweep.runs} == {(0.5, 1.0), (1.0, 0.5)}
    # a zip that varies only the table of a policy some variant does not use gives duplicate runs: an error
    dup = _write(tmp_path / "dup", 'base = "micro.toml"\n[zip]\n"policy.raem_fisherrf.beta1" = [0.5, 1.0]\n'
                 '[[variants]]\n"policy.name" = "fisherrf"\n')
    with pytest.raises(SweepError, match="have the same config"):
        load_sweep(dup)
    assert len({r.name for r in sweep.runs}) == len(sweep.runs)
    # runs of one scene and seed share stage 1 (beta and radius do not matter to FisherRF's stage 1)
    assert len({stage1_key(r.config) for r in sweep.runs}) == 4


def test_shipped_sweeps_expand():
    smoke = load_sweep(ROOT / "experiments" / "sweeps" / "smoke.toml")
    assert [r.config.policy.name for r in smoke.runs] == ["fisherrf", "raem_fisherrf"]
    assert len({stage1_key(r.config) for r in smoke.runs}) == 1
    t1 = load_sweep(ROOT / "experiments" / "sweeps" / "table1.toml")
    assert len(t1.runs) == 5 * 5 * 3 and t1.runs[0].config.capture.width == 64
    assert {r.config.scene.name for r in t1.runs} == {"default", "office", "corridor", "living_room", "kitchen"}
    t2 = load_sweep(ROOT / "experiments" / "sweeps" / "table2.toml")
    columns = {(r.config.policy.name, r.config.policy.policy().radius if r.config.policy.name == "uniform_radius" else None,
                r.config.policy.policy().beta1 if r.config.policy.name == "raem_fisherrf" else None) for r in t2.runs}
    assert columns == {("uniform_radius", x, None) for x in (3.0, 2.0, 1.0, 0.5, 0.1)} | {
        ("raem_fisherrf", None, b) for b in (0.2, 0.5, 1.0, 2.0, 3.0)} | {("expected_distance", None, None)}
    assert len(t2.runs) == 11 * 3 * 3 and len({stage1_key(r.config) for r in t2.runs}) == 9
    # risk_eig.toml extends stage2_new.toml: the same runs (names and configs), and new ones that share their stage 1
    old, new = (load_sweep(ROOT / "experiments" / "sweeps" / f) for f in ("stage2_new.toml", "risk_eig.toml"))
    ran = {r.name: dump_experiment_config(r.config) for r in old.runs}
    assert all(dump_experiment_config(r.config) == ran[r.name] for r in new.runs if r.name in ran) and set(ran) < {r.name for r in new.runs}
    added = [r for r in new.runs if r.name not in ran]
    assert {r.config.policy.name for r in added} == {"risk_eig", "risk_eig_variance", "risk_eig_coverage"} and len(added) == 30
    assert {stage1_key(r.config) for r in added} == {stage1_key(r.config) for r in old.runs}
    # at scale: Table I on 8 scenes with every stage-2 policy from one stage 1 per scene-seed; the scale study's rows
    t128 = load_sweep(ROOT / "experiments" / "sweeps" / "table1_128.toml")
    assert len(t128.runs) == 3 * 8 * 9 and {r.config.capture.width for r in t128.runs} == {128}
    assert len({stage1_key(r.config) for r in t128.runs}) == 3 * 8 and {stage1_policy(r.config) for r in t128.runs} == {"fisherrf"}
    assert {r.config.scene.name for r in t128.runs} >= {"apartment_0", "apartment_1", "apartment_2"}
    assert [r.config.policy.name for r in t128.runs[:16:8]] == ["fisherrf", "raem_fisherrf"]  # a policy on all 8 scenes first
    core = load_sweep(ROOT / "experiments" / "sweeps" / "table1_128_core.toml")  # its first part: the same names and configs
    full = {r.name: dump_experiment_config(r.config) for r in t128.runs}
    assert len(core.runs) == 24 and all(dump_experiment_config(r.config) == full.get(r.name) for r in core.runs)
    part = load_sweep(ROOT / "experiments" / "sweeps" / "table1_128_ablations.toml")  # its second part
    assert len(part.runs) == 24 and all(dump_experiment_config(r.config) == full.get(r.name) for r in part.runs)
    assert not {r.name for r in part.runs} & {r.name for r in core.runs}
    rest = load_sweep(ROOT / "experiments" / "sweeps" / "table1_128_seeds12.toml")  # its third part: seeds 1 and 2
    assert len(rest.runs) == 96 and all(dump_experiment_config(r.config) == full.get(r.name) for r in rest.runs)
    assert {r.config.seed for r in rest.runs} == {1, 2} and {r.config.policy.name for r in rest.runs} == {
        "fisherrf", "raem_fisherrf", "risk_eig", "random", "ray_entropy", "raem_ray_entropy"}
    abl12 = load_sweep(ROOT / "experiments" / "sweeps" / "table1_128_ablations12.toml")  # its fourth: the ablations on seeds 1-2
    assert len(abl12.runs) == 32 and all(dump_experiment_config(r.config) == full.get(r.name) for r in abl12.runs)
    assert {stage1_key(r.config) for r in abl12.runs} == {stage1_key(r.config) for r in rest.runs}
    left = set(full) - {r.name for r in core.runs + part.runs + rest.runs + abl12.runs}
    seed0 = {("oracle", 0), ("ray_entropy", 0), ("raem_ray_entropy", 0)}  # the rest: seed 0's ceiling and ray pair, then the oracle on seeds 1-2
    assert {(r.config.policy.name, r.config.seed) for r in t128.runs if r.name in left} == seed0 | {("oracle", 1), ("oracle", 2)}
    assert len(left) == 3 * 8 + 2 * 8
    t2_128 = load_sweep(ROOT / "experiments" / "sweeps" / "table2_128.toml")  # Table II starts from Table I's stage 1
    assert {stage1_key(r.config) for r in t2_128.runs} <= {stage1_key(r.config) for r in rest.runs + core.runs}
    # and its paper-radius column is Table I's RaEM-FisherRF runs (the same configs: --stage1-from reuses them)
    paper = [dump_experiment_config(r.config) for r in t2_128.runs if r.config.policy.name == "raem_fisherrf"
             and r.config.policy.policy().beta1 == 0.2]  # fmt: skip
    assert len(paper) == 9 and set(paper) <= set(full.values())
    close = load_sweep(ROOT / "experiments" / "sweeps" / "monastery_close.toml")  # loads without the mesh: a run reads it
    assert [r.config.policy.name for r in close.runs] == ["fisherrf", "raem_fisherrf", "risk_eig"]
    assert len({stage1_key(r.config) for r in close.runs}) == 1 and Path(close.runs[0].config.scene.path).name == "monastery_path_close.csv"
    for f, width, n in (("scale_64.toml", 64, 6), ("paper_subset.toml", 256, 12), ("table2_128.toml", 128, 99)):
        runs = load_sweep(ROOT / "experiments" / "sweeps" / f).runs
        assert len(runs) == n and {r.config.capture.width for r in runs} == {width}
        assert {r.config.protocol.stage2_candidates for r in runs} == {250}
    s1 = load_sweep(ROOT / "experiments" / "sweeps" / "risk_eig_s1.toml")
    assert len(s1.runs) == 10 and {stage1_policy(r.config) for r in s1.runs} == {"risk_eig_s1"}


@pytest.mark.parametrize(
    "text, match",
    [
        ('base = "micro.toml"\nmode = 1\n', "unknown key 'mode'"),
        ('base = "micro.toml"\n[grid]\n"policy.nmae" = ["x"]\n', r"run nmae=x: policy: unknown key 'nmae'"),
        ('base = "micro.toml"\n[grid]\nsed = [1, 2]\n', "unknown key 'sed'"),
        ('base = "micro.toml"\n[grid]\nseed = [0, -1]\n', "run seed=-1: .*seed must be >= 0"),
        ('base = "micro.toml"\n[grid]\nseed = 1\n', "grid.seed: expected a non-empty list"),
        ('base = "micro.toml"\n[zip]\nseed = [0, 1]\n"policy.raem_fisherrf.beta1" = [0.5]\n', "equal lengths"),
        ('base = "micro.toml"\n[grid]\nseed = [0]\n[zip]\nseed = [1]\n', "'seed' is set in both grid and zip"),
        ('base = "micro.toml"\n[grid]\n"scene.name" = ["ofice"]\n', "unknown procedural scene 'ofice'"),
        ('base = "micro.toml"\n[grid]\n"policy.uniform_radius.radius" = [1, 1.0]\n', "same config"),
        ('base = "missing.toml"\n', "base config not found"),
        ('[grid]\nseed = [1]\n', "base must name"),
    ],
)
def test_sweep_errors_name_the_problem(tmp_path, text, match):
    path = _write(tmp_path / "sw", text)
    with pytest.raises(SweepError, match=match):
        load_sweep(path)
    with pytest.raises(SweepError, match=match):
        run_sweep(path, tmp_path / "out")
    assert not (tmp_path / "out").exists(), "checked before any run"


def test_run_sweep_argument_errors(tmp_path):
    path = _write(tmp_path / "sw", TWO_RUNS)
    for kwargs, match in (({"backend": "slurm"}, "backend must be one of"), ({"jobs": 0}, "jobs must be a positive"),
                          ({"address": "x:1"}, "ray backend only"),
                          ({"compile_cache": path}, "is not a directory"),
                          ({"compile_cache": tmp_path, "executor": concurrent.futures.ThreadPoolExecutor(1)}, "own workers"),
                          ({"stage1_from": tmp_path / "nowhere"}, "not a folder"), ({"stage1_from": [path]}, "not a folder")):
        with pytest.raises(SweepError, match=match):
            run_sweep(path, tmp_path / "out", **kwargs)
    assert not (tmp_path / "out").exists()
    (tmp_path / "out").mkdir()
    with pytest.raises(SweepError, match="own output folder"):
        run_sweep(path, tmp_path / "out", stage1_from=tmp_path / "out")


# ------------------------------------------------------------------------------------ local runs
@pytest.fixture(scope="module")
def pool():
    """An executor of one thread: the runs execute in this process (the backends are tested below)."""
    with concurrent.futures.ThreadPoolExecutor(1) as ex:
        yield ex


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory, pool):
    root = tmp_path_factory.mktemp("sweep")
    path = _write(root, TWO_RUNS)
    out = root / "out"
    seen = []
    rows = run_sweep(path, out, executor=pool, progress=lambda done, total, phase: seen.append((done, total, phase)))
    return path, out, rows, seen


def test_local_sweep_shares_stage1(two_runs):
    path, out, rows, seen = two_runs
    a, b = "policy=fisherrf", "policy=raem_fisherrf"
    assert [(r["run"], r["status"]) for r in rows] == [(a, "ok"), (b, "ok")]
    assert rows[0]["stage1_from"] is None and rows[1]["stage1_from"] == a
    steps = _steps(out / b)
    assert [s.get("reused_from") for s in steps] == [str(out / a), None]
    assert [s["policy"] for s in steps] == [None, "raem_fisherrf"]
    for r in rows:
        m = _metrics(out / r["run"])
        assert (r["w2_mean"], r["w2_joint"], r["mask_empty_steps"], r["scene"], r["seed"]) == (
            m["w2_mean"], m["w2_joint"], m["mask_empty_steps"], "default", 0)
        assert r["policy"] == m["policy"] and r["wall_s"] > 0 and r["error"] is None
    assert load_experiment_config(out / b / "config.toml") == load_sweep(path).run(b).config
    # the summary files, one row per run
    doc = json.loads((out / "sweep.json").read_text())
    assert [r["run"] for r in doc["runs"]] == [a, b] and doc["runs"] == json.loads(json.dumps(rows))
    table = list(csv.DictReader((out / "sweep.csv").open()))
    assert [(t["run"], t["status"]) for t in table] == [(a, "ok"), (b, "ok")]
    assert float(table[1]["w2_mean"]) == rows[1]["w2_mean"] and table[1]["stage1_from"] == a
    assert [d for d, _, _ in seen] == [0, 1, 2] and all(t == 2 for _, t, _ in seen)
    assert not list(out.rglob("*.tmp"))


def test_rerun_skips_finished_runs(two_runs, pool):
    path, out, rows, _ = two_runs
    before = {r["run"]: (out / r["run"] / "metrics.json").stat().st_mtime_ns for r in rows}
    again = run_sweep(path, out, executor=pool)
    assert [r["status"] for r in again] == ["skipped", "skipped"]
    assert [r["w2_mean"] for r in again] == [r["w2_mean"] for r in rows]
    assert {r["run"]: (out / r["run"] / "metrics.json").stat().st_mtime_ns for r in rows} == before


def test_a_sweep_starts_from_another_sweeps_stage1(two_runs, pool, tmp_path):
    """``stage1_from``: a group with no stage 1 of its own starts from the other folder's, as if it had run it."""
    _, out, _, _ = two_runs
    source = out / "policy=fisherrf"
    recorded = (source / "config.toml").stat().st_mtime_ns
    path = _write(tmp_path / "sw", 'base = "micro.toml"\n[grid]\n"policy.name" = ["uniform_radius"]\n')
    seen = []
    rows = run_sweep(path, tmp_path / "other", executor=pool, stage1_from=[tmp_path, out], progress=lambda *a: seen.append(a[2]))
    assert [(r["status"], r["stage1_from"]) for r in rows] == [("ok", str(source.absolute()))]
    assert "1 stage-1 groups, 1 from other folders" in seen[0]
    run_dir = tmp_path / "other" / "policy=uniform_radius"
    assert _steps(run_dir)[0]["reused_from"] == str(source.absolute())
    # the same run with its own stage 1
    config = load_sweep(path).run("policy=uniform_radius").config
    run_experiment(config, tmp_path / "alone")
    assert _strip(_metrics(run_dir)) == _strip(_metrics(tmp_path / "alone"))
    assert (source / "config.toml").stat().st_mtime_ns == recorded  # the other sweep's files untouched
    # no source of that stage 1 there: the group runs its own
    other = _write(tmp_path / "sw2", 'base = "micro.toml"\n[set]\nseed = 1\n[grid]\n"policy.name" = ["uniform_radius"]\n')
    rows = run_sweep(other, tmp_path / "seed1", executor=pool, stage1_from=out)
    assert [(r["status"], r["stage1_from"]) for r in rows] == [("ok", None)]


def test_a_run_equal_to_another_folders_finished_run_is_reused(two_runs, pool, tmp_path):
    """``stage1_from``: a run whose config equals a finished run's there is copied, not run again."""
    _, out, ref_rows, _ = two_runs
    twin = out / "policy=raem_fisherrf"
    before = {p.name: p.stat().st_mtime_ns for p in twin.iterdir()}
    path = _write(tmp_path / "sw", 'base = "micro.toml"\n[grid]\n"policy.name" = ["raem_fisherrf", "uniform_radius"]\n')
    seen, other = [], tmp_path / "other"
    (other / "policy=uniform_radius").mkdir(parents=True)  # a run directory already there is never replaced
    from raem_jax.sweep import plan_sweep

    planned = plan_sweep(path, other, stage1_from=out)
    rows = run_sweep(path, other, executor=pool, stage1_from=out, progress=lambda *a: seen.append(a[2]))
    # what the dry run said is what the sweep did
    assert [(p["action"], p["source"]) for p in planned] == [("reuse", r["stage1_from"]) if r["status"] == "reused" else
                                                             ("stage 2", r["stage1_from"]) for r in rows]  # fmt: skip
    assert [(r["run"], r["status"], r["stage1_from"]) for r in rows] == [
        ("policy=raem_fisherrf", "reused", str(twin.absolute())), ("policy=uniform_radius", "ok", str((out / "policy=fisherrf").absolute()))]
    assert "1 reused from it" in seen[0] and seen[0].startswith("2 runs, 1 finished earlier")
    copy = other / "policy=raem_fisherrf"
    assert (copy / "metrics.json").read_bytes() == (twin / "metrics.json").read_bytes()
    assert (copy / "steps.jsonl").read_bytes() == (twin / "steps.jsonl").read_bytes()
    assert (copy / "config.toml").read_text() == dump_experiment_config(load_sweep(path).run("policy=raem_fisherrf").config)
    assert (copy / "reused_from.txt").read_text().strip() == str(twin.absolute())
    assert not (copy / "maps").exists() and not (copy / "state").exists()  # the record only
    assert rows[0]["w2_mean"] == ref_rows[1]["w2_mean"] and {p.name: p.stat().st_mtime_ns for p in twin.iterdir()} == before
    assert not [p for p in other.iterdir() if p.name.startswith(".")]
    # a rerun: the copy is a finished run of this sweep, still named as reused; nothing is written again
    mtime = (copy / "metrics.json").stat().st_mtime_ns
    again = run_sweep(path, other, executor=pool, stage1_from=out)
    assert [r["status"] for r in again] == ["reused", "skipped"] and again[0]["stage1_from"] == str(twin.absolute())
    assert (copy / "metrics.json").stat().st_mtime_ns == mtime
    # without stage1_from, or with a config that differs, nothing is reused
    alone = run_sweep(_write(tmp_path / "sw2", 'base = "micro.toml"\n[set]\n"policy.raem_fisherrf.beta1" = 0.25\n'
                                               '[grid]\n"policy.name" = ["raem_fisherrf"]\n'), tmp_path / "other2", executor=pool, stage1_from=out)
    assert [(r["status"], r["stage1_from"]) for r in alone] == [("ok", str((out / "policy=fisherrf").absolute()))]


def test_a_copy_that_fails_leaves_no_run_directory(two_runs, pool, tmp_path, monkeypatch):
    _, out, _, _ = two_runs
    path = _write(tmp_path / "sw", 'base = "micro.toml"\n[grid]\n"policy.name" = ["raem_fisherrf"]\n')

    def disk_full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sweep_mod.shutil, "copy2", disk_full)
    with pytest.raises(OSError, match="No space left"):
        run_sweep(path, tmp_path / "other", executor=pool, stage1_from=out)
    assert list((tmp_path / "other").iterdir()) == []  # neither the run directory nor the half-made copy


def test_plan_sweep_says_what_a_run_would_do_and_writes_nothing(two_runs, tmp_path, capsys):
    from raem_jax.sweep import plan_sweep

    path, out, _, _ = two_runs
    a, b = "policy=fisherrf", "policy=raem_fisherrf"
    before = sorted((p, p.stat().st_mtime_ns) for p in out.rglob("*"))
    assert [(r["run"], r["action"], r["source"]) for r in plan_sweep(path, out)] == [(a, "finished", None), (b, "finished", None)]
    fresh = tmp_path / "fresh"
    rows = plan_sweep(path, fresh)
    assert [(r["run"], r["action"], r["source"]) for r in rows] == [(a, "full", None), (b, "stage 2", a)]
    assert (rows[0]["scene"], rows[0]["policy"], rows[0]["seed"]) == ("default", "fisherrf", 0)
    # another folder: a run of the same config there is copied, a group with a stage 1 there starts from it
    other = _write(tmp_path / "sw", 'base = "micro.toml"\n[grid]\n"policy.name" = ["raem_fisherrf", "uniform_radius"]\n')
    rows = plan_sweep(other, fresh, stage1_from=out)
    assert [(r["action"], r["source"]) for r in rows] == [("reuse", str((out / b).absolute())), ("stage 2", str((out / a).absolute()))]
    assert not fresh.exists() and sorted((p, p.stat().st_mtime_ns) for p in out.rglob("*")) == before
    assert cli.main(["sweep", str(path), "--out", str(fresh), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert f"{b}  stage 2  {a}" in text and "2 runs into" in text and "1 to run in full" in text and "nothing was run" in text
    assert not fresh.exists()


def test_cli_sweep_on_a_finished_sweep(two_runs, capsys):
    path, out, rows, _ = two_runs
    assert cli.main(["sweep", str(path), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "policy=raem_fisherrf  skipped" in text and "2 of 2 runs finished" in text
    assert f"{rows[1]['w2_mean']:.4f}" in text


def test_failing_run_recorded_and_the_sweep_goes_on(two_runs, pool, tmp_path):
    """The fisherrf run's directory is taken by a foreign file: it fails, the RaEM run runs stage 1 itself."""
    path, shared_out, _, _ = two_runs
    out = tmp_path / "out"
    (out / "policy=fisherrf").mkdir(parents=True)
    (out / "policy=fisherrf" / "notes.txt").write_text("not a run")
    rows = run_sweep(path, out, executor=pool)
    assert [r["status"] for r in rows] == ["failed", "ok"]
    assert "RunDirError" in rows[0]["error"] and "not empty" in rows[0]["error"] and "\n" not in rows[0]["error"]
    assert "Traceback" in (out / "errors" / "policy=fisherrf.txt").read_text()
    assert (out / "policy=fisherrf" / "notes.txt").read_text() == "not a run"
    assert rows[1]["stage1_from"] is None
    assert all("reused_from" not in s for s in _steps(out / "policy=raem_fisherrf"))
    # run separately, stage 1 included, it equals the run that started from the shared stage 1
    b = "policy=raem_fisherrf"
    assert _strip(_metrics(out / b)) == _strip(_metrics(shared_out / b))
    assert _strip(_steps(out / b)) == _strip(_steps(shared_out / b))
    assert [r["status"] for r in json.loads((out / "sweep.json").read_text())["runs"]] == ["failed", "ok"]


# ------------------------------------------------------------------------------------ backends
ONE_RUN = 'base = "micro.toml"\n[set]\n"protocol.stage2_views" = 0\n[grid]\n"policy.name" = ["fisherrf"]\n'


@pytest.fixture(scope="module")
def one_run(two_runs, pool, tmp_path_factory):
    """The initial view alone, run in this process: the reference of the backends."""
    root = tmp_path_factory.mktemp("one")
    path = _write(root, ONE_RUN, name="one.toml")
    return path, root / "here", run_sweep(path, root / "here", executor=pool)


def _same_run(rows, ref_rows, out, ref_out):
    assert [r["status"] for r in rows] == [r["status"] for r in ref_rows] == ["ok"], rows
    a = "policy=fisherrf"
    assert rows[0]["w2_mean"] == ref_rows[0]["w2_mean"]
    assert _strip(_metrics(out / a)) == _strip(_metrics(ref_out / a))
    assert _strip(_steps(out / a)) == _strip(_steps(ref_out / a))


@pytest.mark.parametrize("given, configured, want", [
    (True, None, "out/.jax_cache"), (True, "/mine", "/mine"), ("/given", "/mine", "/given"), ("/given", None, "/given"),
])
def test_the_sweeps_cache_folder(given, configured, want):
    """The default: the caller's own cache folder where it set one, else ``out/.jax_cache``; a given folder wins."""
    assert sweep_mod._cache_folder(given, Path("out"), configured) == Path(want)


@pytest.mark.parametrize("host_sort, cache, want", [(None, "/c", False), (None, None, None), (True, "/c", True), (False, None, False)])
def test_the_workers_sort(host_sort, cache, want):
    """The plain sort where the workers keep a compilation cache (its programs are cacheable), else as given or their own."""
    assert sweep_mod._workers_sort(host_sort, cache) is want


@pytest.mark.parametrize("host_sort", [True, False])
def test_a_task_sets_its_workers_sort_before_it_runs(monkeypatch, host_sort):
    from raem_jax import _backend

    monkeypatch.setattr(_backend, "HOST_SORT", not host_sort)
    row = sweep_mod._execute({"name": "x", "config": "[scene]\nname = 1\n", "out": "/nonexistent", "stage1_from": None,
                              "force": False, "host_sort": host_sort})  # fmt: skip
    assert row["status"] == "failed" and "scene" in row["error"]  # the config is bad, but the sort was set first
    assert _backend.HOST_SORT is host_sort
    monkeypatch.setattr(_backend, "HOST_SORT", not host_sort)
    sweep_mod._execute({"name": "x", "config": "[scene]\nname = 1\n", "out": "/nonexistent", "stage1_from": None, "force": False})
    assert _backend.HOST_SORT is (not host_sort)  # no setting: the worker keeps its own


def test_host_sort_is_for_the_sweeps_own_workers(tmp_path, pool):
    path = _write(tmp_path / "sw", TWO_RUNS)
    with pytest.raises(SweepError, match="host_sort applies to the sweep's own workers"):
        run_sweep(path, tmp_path / "out", executor=pool, host_sort=True)


def test_the_sweep_takes_this_processs_cache_folder():
    """Where this process has set JAX's cache folder (the suite does, ``conftest.py``), a sweep's default is that folder."""
    import jax

    was = jax.config.jax_compilation_cache_dir
    assert was and sweep_mod._configured_cache() == was == os.environ["JAX_COMPILATION_CACHE_DIR"]
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        assert sweep_mod._configured_cache() is None
    finally:
        jax.config.update("jax_compilation_cache_dir", was)


def test_process_pool_gives_the_in_process_metrics(one_run, tmp_path):
    """The spawn pool gives this process's metrics; it keeps its compiled code in the given folder,
    and a fresh pool given that warm cache gives the same metrics again (what it saves:
    ``benchmarks/bench_sweep_cache.py``)."""
    path, here, ref = one_run
    cache = tmp_path / "cold"
    rows = run_sweep(path, tmp_path / "pool", backend="local", jobs=1, compile_cache=cache)  # its own spawn pool
    _same_run(rows, ref, tmp_path / "pool", here)
    entries = set(os.listdir(cache))
    assert entries and all(e.endswith("-cache") for e in entries), entries
    rows = run_sweep(path, tmp_path / "warm", backend="local", jobs=1, compile_cache=cache)
    _same_run(rows, ref, tmp_path / "warm", here)
    assert entries <= set(os.listdir(cache))  # the given folder served the second pool
    assert not (tmp_path / "warm" / ".jax_cache").exists()


def test_ray_backend_gives_the_local_metrics(one_run, tmp_path):
    ray = pytest.importorskip("ray")
    path, here, ref = one_run
    for attempt in range(3):  # Ray waits a fixed 30 s for its node to register: a loaded machine can miss it
        try:
            ray.init(num_cpus=2, include_dashboard=False)
            break
        except Exception as e:
            ray.shutdown()
            if attempt == 2 or "timed out during startup" not in str(e):
                raise
    try:
        rows = run_sweep(path, tmp_path / "ray", backend="ray")
    finally:
        ray.shutdown()
    _same_run(rows, ref, tmp_path / "ray", here)


# ------------------------------------------------------------------------------------ cli
def test_cli_sweep_help_and_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["sweep", "--help"])
    assert e.value.code == 0 and "--backend" in capsys.readouterr().out
    path = _write(tmp_path / "sw", 'base = "micro.toml"\n[grid]\n"policy.nmae" = ["x"]\n')
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("raem: error:") and "unknown key 'nmae'" in err[0]
    good = _write(tmp_path / "sw", TWO_RUNS, name="good.toml")
    for argv, match in ((["--jobs", "0"], "--jobs"), (["--address", "x:1"], "--backend ray only"),
                        (["--stage1-from", str(tmp_path / "nowhere")], "--stage1-from")):
        assert cli.main(["sweep", str(good), "--out", str(tmp_path / "out"), *argv]) == 2
        assert match in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("flags, kwargs", [([], {"pin_cpus": True, "compile_cache": True, "host_sort": None}),
                                           (["--no-pin-cpus", "--no-compile-cache", "--host-sort"],
                                            {"pin_cpus": False, "compile_cache": False, "host_sort": True})])
def test_cli_sweep_passes_its_pool_settings(tmp_path, monkeypatch, capsys, flags, kwargs):
    seen = {}
    monkeypatch.setattr(sweep_mod, "run_sweep", lambda sweep, out, **kw: seen.update(kw) or [{"run": "x", "status": "ok"}])
    good = _write(tmp_path / "sw", TWO_RUNS, name="good.toml")
    assert cli.main(["sweep", str(good), "--out", str(tmp_path / "out"), "--jobs", "2", *flags]) == 0
    assert capsys.readouterr().out.splitlines()[1].split() == ["x", "ok", "-", "-", "-"]  # a row without figures
    assert {k: seen[k] for k in kwargs} == kwargs and seen["jobs"] == 2


def test_summary_writes_non_finite_w2_as_text():
    from raem_jax.sweep import _csv_text

    rows = list(csv.DictReader(_csv_text([{"run": "x", "status": "ok", "w2_mean": float("inf"), "mask_empty_steps": [2, 3]}]).splitlines()))
    assert rows[0]["w2_mean"] == "inf" and rows[0]["mask_empty_steps"] == "2;3" and rows[0]["error"] == ""


def test_ray_missing_is_one_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(SweepError, match=r"needs ray: pip install 'raem_jax\[ray\]'"):
        run_sweep(_write(tmp_path / "sw", TWO_RUNS), tmp_path / "out", backend="ray")
    assert not (tmp_path / "out").exists()


def test_schedule_is_a_dag_of_stage1_groups(tmp_path, monkeypatch):
    """With a stand-in for the run (threads, no experiment): groups in parallel, followers after their source."""
    import threading
    import time

    from raem_jax import sweep as sweep_mod

    path = _write(tmp_path / "sw", 'base = "micro.toml"\n[grid]\nseed = [0, 1]\n'
                  '"policy.name" = ["fisherrf", "raem_fisherrf", "uniform_radius"]\n')
    out = tmp_path / "out"
    log, lock, running = [], threading.Lock(), [0, 0]  # (now, most at once)

    def fake(task):
        with lock:
            running[0] += 1
            running[1] = max(running)
            log.append(("start", task["name"], task["stage1_from"]))
        time.sleep(1.0 if task["name"] == "seed=1,policy=uniform_radius" else 0.2)  # it ends last, alone, whatever the order
        d = Path(task["out"])
        failed = task["name"] == "seed=0,policy=fisherrf"
        if not failed:
            (d / "state").mkdir(parents=True)
            (d / "config.toml").write_text(task["config"])
            (d / "state" / "stage1.mapper").write_text("")
            (d / "steps.jsonl").write_text('{"step": 0}\n{"step": 1}\n')
            (d / "metrics.json").write_text(json.dumps(_FAKE_METRICS))
        with lock:
            running[0] -= 1
            log.append(("end", task["name"], None))
        return {"status": "failed", "error": "RuntimeError: boom"} if failed else {"status": "ok", "w2_mean": 0.5, "wall_s": 0.2}

    monkeypatch.setattr(sweep_mod, "_execute", fake)
    balanced = []  # the runs in flight each time the scheduler waits (what pins the pool's workers)
    monkeypatch.setattr(sweep_mod._LocalBackend, "balance", lambda self, n: balanced.append(n))
    with concurrent.futures.ThreadPoolExecutor(2) as ex:
        rows = run_sweep(path, out, jobs=2, executor=ex)
    assert balanced[0] == 2 and set(balanced) == {1, 2} and balanced[-1] == 1  # two groups at once; the last run alone
    status = {r["run"]: (r["status"], r["stage1_from"]) for r in rows}
    assert status == {
        "seed=0,policy=fisherrf": ("failed", None),
        "seed=0,policy=raem_fisherrf": ("ok", None),  # the failed first run left no stage 1: it runs its own
        "seed=0,policy=uniform_radius": ("ok", "seed=0,policy=raem_fisherrf"),
        "seed=1,policy=fisherrf": ("ok", None),
        "seed=1,policy=raem_fisherrf": ("ok", "seed=1,policy=fisherrf"),
        "seed=1,policy=uniform_radius": ("ok", "seed=1,policy=fisherrf"),
    }
    order = [(kind, name) for kind, name, _ in log]
    for name, (_, src) in status.items():
        if src:  # a follower starts after its source has finished
            assert order.index(("start", name)) > order.index(("end", src))
    assert order[:2] == [("start", "seed=0,policy=fisherrf"), ("start", "seed=1,policy=fisherrf")]  # groups in parallel
    assert running[1] == 2
    # a rerun: the finished runs are skipped, the failed one runs again from the stage 1 on disk
    log.clear()
    with concurrent.futures.ThreadPoolExecutor(2) as ex:
        rows = run_sweep(path, out, jobs=2, executor=ex)
    assert [e for e in log if e[0] == "start"] == [("start", "seed=0,policy=fisherrf", str(out / "seed=0,policy=raem_fisherrf"))]
    assert [r["status"] for r in rows].count("skipped") == 5


@pytest.mark.parametrize("jobs, cpus, shares", [
    (2, [0, 1], [(0,), (1,)]),
    (3, range(16), [(0, 1, 2, 3, 4, 5), (6, 7, 8, 9, 10), (11, 12, 13, 14, 15)]),
    (2, [3, 5, 8], [(3, 5), (8,)]),  # the CPUs the sweep may use, in order, whatever their numbers
    (1, [0, 1], None), (4, [0, 1], None),  # nothing to split: one job, or fewer CPUs than jobs
])  # fmt: skip
def test_cpu_shares_split_the_cpus_in_contiguous_near_equal_parts(jobs, cpus, shares):
    assert sweep_mod._cpu_shares(jobs, cpus) == shares


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs to pin to")
def test_the_pool_pins_its_workers_while_all_run_and_frees_them_after():
    """Two workers busy: each runs (every thread of it) on its own share; one busy: both on every CPU."""
    mine = os.sched_getaffinity(0)

    def affinities(pid):
        return [os.sched_getaffinity(int(t)) for t in os.listdir(f"/proc/{pid}/task")]

    be = sweep_mod._LocalBackend(2, pin_cpus=True)
    try:
        busy = [be.executor.submit(time.sleep, 3) for _ in range(2)]
        be.balance(2)
        pids = sorted(p.pid for p in be.executor._processes.values())
        assert len(pids) == 2
        assert all(a == set(share) for pid, share in zip(pids, be.shares) for a in affinities(pid))
        assert set(be.shares[0]) | set(be.shares[1]) == mine and not set(be.shares[0]) & set(be.shares[1])
        be.balance(1)
        assert all(a == mine for pid in pids for a in affinities(pid))
        concurrent.futures.wait(busy)
    finally:
        be.close()
    unpinned = sweep_mod._LocalBackend(2, pin_cpus=False)
    assert unpinned.shares is None
    unpinned.balance(2)  # nothing to do
    unpinned.close()
    with concurrent.futures.ThreadPoolExecutor(2) as ex:  # a given executor's processes are the caller's
        assert sweep_mod._LocalBackend(2, ex, pin_cpus=True).shares is None


def test_a_finished_groups_runs_go_before_later_groups(tmp_path, monkeypatch):
    """One at a time: each group's followers run right after their source, so a stopped sweep holds whole groups."""
    from raem_jax import sweep as sweep_mod

    path = _write(tmp_path / "sw", 'base = "micro.toml"\n[grid]\n"policy.name" = ["fisherrf", "raem_fisherrf"]\nseed = [0, 1]\n')
    started = []

    def fake(task):
        started.append(task["name"])
        d = Path(task["out"])
        (d / "state").mkdir(parents=True)
        (d / "config.toml").write_text(task["config"])
        (d / "state" / "stage1.mapper").write_text("")
        (d / "steps.jsonl").write_text('{"step": 0}\n{"step": 1}\n')
        (d / "metrics.json").write_text(json.dumps(_FAKE_METRICS))
        return {"status": "ok", "w2_mean": 0.5, "wall_s": 0.0}

    monkeypatch.setattr(sweep_mod, "_execute", fake)
    with concurrent.futures.ThreadPoolExecutor(1) as ex:
        run_sweep(path, tmp_path / "out", jobs=1, executor=ex)
    assert started == ["policy=fisherrf,seed=0", "policy=raem_fisherrf,seed=0", "policy=fisherrf,seed=1", "policy=raem_fisherrf,seed=1"]


def test_a_sweep_file_that_is_a_directory(tmp_path, capsys):
    with pytest.raises(SweepError, match="is a directory; give a TOML file"):
        load_sweep(tmp_path)
    assert cli.main(["sweep", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("raem: error:") and err.count("\n") == 1 and "is a directory" in err, err


# ------------------------------------------------------------------------------------ Ctrl-C
def _terminal_sigint() -> None:
    """In the child: Ctrl-C as a terminal gives it (default action, unblocked), whatever the test process inherited."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


@pytest.mark.parametrize("stop", ["ctrl-c", "sigterm"])
def test_ctrl_c_stops_a_sweep_cleanly_and_a_rerun_resumes(tmp_path, stop):
    """`raem sweep` in its own process group (a terminal's), sent Ctrl-C twice 0.3 s apart (or SIGTERM
    to the sweep's process alone, as ``kill PID`` or a scheduler's time limit sends it) while its
    worker runs step 1: exit status 130, no traceback, no temporary file, no process left; the
    summary says the run was interrupted, and a rerun resumes after step 0."""
    quick = ROOT / "experiments" / "configs" / "quick.toml"
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(f'base = "{quick}"\n[set]\n"protocol.stage1_views" = 1\n"protocol.stage2_views" = 0\n'
                     '"protocol.stage1_candidates" = 4\n"mapping.iterations" = 30\n"evaluation.plots" = false\n[[variants]]\n')
    out = tmp_path / "out"
    steps = out / "base" / "steps.jsonl"
    env = dict(os.environ, PYOPENGL_PLATFORM="egl")
    p = subprocess.Popen([sys.executable, "-m", "raem_jax.cli", "sweep", str(sweep), "--out", str(out)], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=_terminal_sigint)
    try:
        deadline = time.monotonic() + 150
        while not steps.is_file() and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert steps.is_file(), f"the sweep never finished its initial view: {p.poll()}"
        step0 = steps.read_text()
        for k in range(2 if stop == "ctrl-c" else 0):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGINT)
            time.sleep(0.3 * (k == 0))
        if stop == "sigterm":
            os.kill(p.pid, signal.SIGTERM)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:  # a hang fails the test instead of hanging it
            os.killpg(p.pid, signal.SIGKILL)
            p.communicate()
    assert p.returncode == 130, err
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert err.rstrip().endswith("raem: interrupted; rerun the same command to resume after the last finished step"), err
    assert not [f for f in out.rglob("*") if f.name.endswith(".tmp")]
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # the worker (and the pool's helpers) end with the sweep
        try:
            os.killpg(p.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        pytest.fail("a process of the sweep outlived it")
    assert [r["status"] for r in json.loads((out / "sweep.json").read_text())["runs"]] == ["interrupted"]
    # the rerun's run (what the sweep's worker calls) resumes: its first phase is step 1's
    reports = []

    def progress(step, total, phase, detail=None):
        reports.append((step, total))
        raise _Stop

    with pytest.raises(_Stop):
        run_experiment(load_sweep(sweep).runs[0].config, out / "base", progress=progress)
    assert reports == [(1, 2)] and steps.read_text() == step0


class _Stop(Exception):
    """Stops a run at its first progress report."""


def test_a_worker_stops_its_run_when_the_sweep_dies(monkeypatch):
    """A pool worker whose sweep was killed (its parent gone) asks its run to stop; until then, and
    once the run has ended, it leaves the run alone."""
    stopping, done = threading.Event(), threading.Event()
    watch = sweep_mod._watch_parent(stopping, done, poll_s=0.01)
    time.sleep(0.1)
    assert not stopping.is_set()  # the parent lives
    monkeypatch.setattr(sweep_mod.os, "getppid", lambda: -1)  # orphaned: reparented
    assert stopping.wait(5)
    done.set()  # the run unwound within the grace period: the thread ends, the process lives on
    watch.join(5)
    assert not watch.is_alive()
    stopping, done = threading.Event(), threading.Event()
    watch = sweep_mod._watch_parent(stopping, done, poll_s=0.01)
    done.set()  # a run that ends first: the thread ends without a word
    watch.join(5)
    assert not watch.is_alive() and not stopping.is_set()
