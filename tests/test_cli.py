"""The raem console script: demo, run, risk, --help / --version, and one-line errors."""

import io
import json
import math
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from raem_jax import cli, risk
from raem_jax.experiment import protocol
from raem_jax.scenes import up_rotation

pytestmark = pytest.mark.user_precision  # as a user's process runs it (conftest)

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "experiments" / "configs" / "quick.toml"
TINY = ["--set", "protocol.stage1_views=1", "--set", "protocol.stage2_views=0", "--set", "protocol.stage1_candidates=4"]


def _rows(out: str):
    lines = out.strip().splitlines()
    start = next(i for i, line in enumerate(lines) if line.split()[:1] == ["k"])
    return [line.split() for line in lines[start + 1 : start + 11]], lines


# ------------------------------------------------------------------------------------ demo
def test_toy_demo_prints_per_waypoint_table(capsys):
    assert cli.main(["demo", "--toy"]) == 0
    rows, lines = _rows(capsys.readouterr().out)
    assert len(rows) == 10 and [int(r[0]) for r in rows] == list(range(10))
    g, wp, floor = cli.demo_scene()
    obst = risk.obstacle_mask(g, floor)
    alpha, index = risk.path_risk(wp, g.means, g.sigmas, 0.1, obstacle_mask=obst)
    radius = np.asarray(risk.masking_radius(alpha))
    np.testing.assert_allclose([float(r[4]) for r in rows], np.asarray(alpha), atol=1e-4)
    assert [int(r[5]) for r in rows] == [int(i) for i in index]
    np.testing.assert_allclose([float(r[6]) for r in rows], radius, atol=1e-4)
    means = np.asarray(g.means, np.float64)
    d = np.linalg.norm(means[None] - np.asarray(wp, np.float64)[:, None], axis=-1)
    counts = ((d <= radius[:, None]) & np.asarray(obst)[None]).sum(1)
    assert [int(r[7]) for r in rows] == counts.tolist()
    assert counts.sum() > 0, "the demo path must have safety-critical waypoints"
    assert "masked environment" in lines[-1]


#: The demo with one view per stage and 4 candidates (the full demo is the slow test below).
DEMO_SMALL = ["--set", "protocol.stage1_views=1", "--set", "protocol.stage2_views=1",
              "--set", "protocol.stage1_candidates=4", "--set", "protocol.stage2_candidates=4"]


@pytest.mark.slow
def test_demo_full_quick_protocol(tmp_path, capsys):
    _check_demo(tmp_path, capsys, [])


def test_demo_quick_protocol(tmp_path, capsys):
    _check_demo(tmp_path, capsys, DEMO_SMALL)


def _check_demo(tmp_path, capsys, extra):
    out = tmp_path / "demo"
    assert cli.main(["demo", "--out", str(out), *extra]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    head = next(i for i, line in enumerate(lines) if line.split()[:2] == ["k", "d_hat"])
    assert "W2 fisherrf" in lines[head] and "W2 raem_fisherrf" in lines[head]
    metrics = {p: json.loads((out / p / "metrics.json").read_text()) for p in ("fisherrf", "raem_fisherrf")}
    rows = [line.split() for line in lines[head + 1 : head + 11]]
    for k, row in enumerate(rows):
        assert float(row[2]) == pytest.approx(metrics["fisherrf"]["w2_per_waypoint"][k], abs=1e-4)
        assert float(row[3]) == pytest.approx(metrics["raem_fisherrf"]["w2_per_waypoint"][k], abs=1e-4)
    mean = lines[head + 11].split()
    assert mean[0] == "mean" and float(mean[2]) == pytest.approx(metrics["raem_fisherrf"]["w2_mean"], abs=1e-4)
    # RaEM acts: a non-empty mask at every stage-2 step, and the departure from beta1 = 0.2 is stated
    sizes = metrics["raem_fisherrf"]["mask_sizes_stage2"]
    assert sizes and all(s > 0 for s in sizes)
    for s, paper in zip(sizes, metrics["raem_fisherrf"]["raem_mask_sizes_paper_stage2"]):
        assert f": {s} Gaussians (beta1 = 0.2: {paper})" in text
    assert "not the paper's 0.2 (quick.toml says why)" in text
    assert f"run directory (raem_fisherrf): {out / 'raem_fisherrf'}" in text
    # both runs share stage 1 (the same captured views), then differ in their policy
    f_steps = [json.loads(x) for x in (out / "fisherrf" / "steps.jsonl").read_text().splitlines()]
    r_steps = [json.loads(x) for x in (out / "raem_fisherrf" / "steps.jsonl").read_text().splitlines()]
    n1 = 1 + sum(s["stage"] == 1 for s in f_steps)
    assert [s.get("choice") for s in f_steps[:n1]] == [s.get("choice") for s in r_steps[:n1]]
    assert {s["policy"] for s in r_steps if s["stage"] == 2} == {"raem_fisherrf"}
    # an existing non-empty folder that is not a demo is refused before any work
    other = tmp_path / "other"
    other.mkdir()
    (other / "x").write_text("x")
    assert cli.main(["demo", "--out", str(other)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not empty" in err


# ------------------------------------------------------------------------------------ run
def test_run_writes_a_run_directory_and_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["run", str(QUICK), "--out", str(out), *TINY]) == 0
    captured = capsys.readouterr()
    assert f"run directory: {out}" in captured.out and "W2 raem_fisherrf" in captured.out
    # stderr is not a terminal here: the progress is plain lines, one per phase
    assert "\r" not in captured.err and "step 1/2: stage 1: score 4 candidates (fisherrf)" in captured.err
    m = json.loads((out / "metrics.json").read_text())
    assert m["steps"] == 2
    # the same command again resumes a finished run; another config is refused unless --force
    assert cli.main(["run", str(QUICK), "--out", str(out), *TINY]) == 0
    capsys.readouterr()
    assert cli.main(["run", str(QUICK), "--out", str(out), *TINY, "--set", "seed=2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("raem: error:") and "--force" in err and err.count("\n") == 1
    assert cli.main(["run", str(QUICK), "--out", str(out), *TINY, "--set", "seed=2", "--force"]) == 0
    assert json.loads((out / "metrics.json").read_text())["seed"] == 2


def test_run_with_the_risk_targeted_policy_from_the_first_view(tmp_path, capsys):
    """``risk_eig_s1`` chooses in stage 1 (its own stage-1 policy): the step's choice is the argmax of its
    recorded scores, each term normalized to at most 1, and its table's parameters reach the run."""
    out = tmp_path / "run"
    sets = ["--set", 'policy.name="risk_eig_s1"', "--set", "policy.risk_eig_s1.rays=8", "--set", "policy.risk_eig_s1.mix=0.25"]
    assert cli.main(["run", str(QUICK), "--out", str(out), *TINY, *sets]) == 0
    assert "step 1/2: stage 1: score 4 candidates (risk_eig_s1)" in capsys.readouterr().err
    step = [json.loads(line) for line in (out / "steps.jsonl").read_text().splitlines()][1]
    scores = step["scores"]
    assert step["policy"] == "risk_eig_s1" and step["choice"] == int(np.argmax(scores))
    assert 0 < max(scores) <= 1.0 + 1e-6 and len(set(scores)) > 1
    assert "[policy.risk_eig_s1]" in (out / "config.toml").read_text() and "mix = 0.25" in (out / "config.toml").read_text()


def test_progress_bar_on_a_terminal():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty, pipe = Tty(), io.StringIO()
    for stream in (tty, pipe):
        bar = cli.Progress(stream, label="x")
        bar(1, 4, "fit")
        bar(1, 4, "fit", "iteration 3/60")
        bar(2, 4, "score")
        bar.close()
    assert "fit: iteration 3/60" in tty.getvalue() and "iteration" not in pipe.getvalue()
    last = tty.getvalue().split("\r")[-1]  # tqdm redraws its one line in place: the latest state
    assert last.startswith("x:  50%") and "2/4" in last and "score" in last and tty.getvalue().endswith("\n")
    assert pipe.getvalue().splitlines()[0].startswith("x: step 1/4: fit") and "\r" not in pipe.getvalue()


@pytest.mark.parametrize(
    "args, match",
    [
        (["run", "missing.toml"], "config file not found: missing.toml"),
        (["run", "{quick}", "--set", "protocol.stage1_view=3"], "unknown key 'stage1_view'"),
        (["run", "{quick}", "--set", "protocol.stage1_views=-1"], "stage1_views must be >= 0"),
        (["run", "{quick}", "--set", "capture.width=abc"], "capture.width: expected an integer"),
        (["run", "{quick}", "--set", "policy.name=fisher"], "unknown policy 'fisher'"),
        (["run", "{quick}", "--set", "nokey"], "expected key=value"),
        (["run", "{quick}", "--set", "protocol.stage2_aim=sideways"], "stage2_aim must be one of"),
        (["run", "{quick}", "--set", "policy.oracle.subset=-2"], "policy.oracle: subset"),
        (["run", "{quick}", "--out", "{file}"], "not a directory"),
        (["run", "{quick}", "--out", "{tmp}/o", "--stage1-from", "{tmp}/nothing"], "not a run directory"),
        (["risk", "{tmp}/missing.ply", "--path", "{tmp}/nopath.csv"], "path file not found"),
        (["risk", "{tmp}/missing.ply", "--path", "{csv}"], "no such file"),
        (["risk", "{file}", "--path", "{csv}", "--eps", "2"], "--eps must lie in"),
        (["risk", "{file}", "--path", "{csv}", "--up", "q"], "up must be one of"),
        (["risk", "{file}", "--path", "{csv}", "--min-opacity", "2"], "--min-opacity must lie in [0, 1]"),
        (["risk", "{file}", "--path", "{csv}", "--min-opacity", "-1"], "--min-opacity must lie in [0, 1]"),
        (["run", "{tmp}"], "is a directory; give a TOML file"),
        (["run", "{quick}", "--out", "/proc/raem-out"], "--out /proc/raem-out: cannot write in /proc"),
        (["demo", "--toy", "--seed", "-1"], "--seed must be a non-negative integer, got -1"),
        (["demo", "--toy", "--set", "policy.beta1=2"], "--set sets keys of the quick protocol, which --toy does not run"),
    ],
)
def test_errors_are_one_line_before_any_work(args, match, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(protocol, "build_scene", lambda c: pytest.fail("work started before the checks"))
    (tmp_path / "file").write_text("not a directory")
    (tmp_path / "p.csv").write_text("0,0,0.3\n1,0,0.3\n")
    subs = {"{quick}": str(QUICK), "{file}": str(tmp_path / "file"), "{tmp}": str(tmp_path), "{csv}": str(tmp_path / "p.csv")}
    filled = []
    for a in args:
        for k, v in subs.items():
            a = a.replace(k, v)
        filled.append(a)
    assert cli.main(filled) == 2
    err = capsys.readouterr().err
    assert err.startswith("raem: error:") and err.count("\n") == 1, err
    assert match in err


def test_run_on_a_bad_scene_writes_nothing(tmp_path, capsys):
    """An unknown scene or a mesh that is not one fails before anything is written, so that the
    corrected command is not refused as "a run of a different config"."""
    (tmp_path / "room.obj").write_bytes(b"not a mesh\x00\x01")
    (tmp_path / "path.csv").write_text("0,0,0.3\n1,0,0.3\n")
    mesh = tmp_path / "mesh.toml"  # the quick config on that "mesh"
    mesh.write_text(QUICK.read_text().replace('name = "default"', 'mesh = "room.obj"\npath = "path.csv"'))
    out = tmp_path / "D"
    for config, bad, match in ((QUICK, ["--set", 'scene.name="bogus"'], "unknown scene 'bogus'"), (mesh, [], "no mesh geometry")):
        assert cli.main(["run", str(config), "--out", str(out), *TINY, *bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("raem: error:") and err.count("\n") == 1 and match in err, err
        assert not out.exists(), "nothing may be written before the config and the scene are known good"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes in any folder")
def test_out_in_a_folder_without_write_permission(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    assert cli.main(["run", str(QUICK), "--out", str(locked / "run"), *TINY]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"raem: error: --out {locked / 'run'}: cannot write in {locked}") and err.count("\n") == 1, err


def test_a_config_that_sets_nothing_says_so_first(tmp_path, capsys, monkeypatch):
    """An empty config is the paper's full protocol (tens of minutes): the first line says so."""
    from raem_jax import experiment

    def stopped(*args, **kwargs):  # the user, warned, stops it
        raise KeyboardInterrupt

    monkeypatch.setattr(experiment, "run_experiment", stopped)
    (tmp_path / "empty.toml").write_text("")
    assert cli.main(["run", str(tmp_path / "empty.toml"), "--out", str(tmp_path / "o")]) == 130
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith(f"raem run: {tmp_path / 'empty.toml'}: every value is the default, the paper's full protocol"), first
    assert "256 x 256 views" in first and "250 / 250 candidates" in first
    (tmp_path / "mine.toml").write_text("[capture]\nwidth = 32\nheight = 32\n")
    assert cli.main(["run", str(tmp_path / "mine.toml"), "--out", str(tmp_path / "o")]) == 130
    first = capsys.readouterr().out.splitlines()[0]
    assert "every value is the default" not in first and "32 x 32 views" in first, first


def test_help_and_version(capsys):
    for cmd in ([], ["run"], ["demo"], ["risk"]):
        with pytest.raises(SystemExit) as e:
            cli.main([*cmd, "--help"])
        assert e.value.code == 0 and "usage: raem" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        cli.main(["run"])  # a missing argument: argparse's one-line usage error, exit status 2
    assert e.value.code == 2 and "CONFIG" in capsys.readouterr().err
    # the module runs as a script (python -m raem_jax.cli)
    code = "import sys, runpy; sys.argv = ['raem', '--version']; runpy.run_module('raem_jax.cli', run_name='__main__')"
    p = subprocess.run([sys.executable, "-c", code + "\n"], capture_output=True, text=True, cwd=ROOT, check=False)
    assert p.returncode == 0 and p.stdout.startswith("raem "), p.stderr


# ------------------------------------------------------------------------------------ risk
def _write_reference_ply(path: Path, means, log_scales, quats, logit_opacity, rgb) -> None:
    """A binary little-endian 3DGS PLY in the reference trainer's layout, by hand (SH degree 1)."""
    n = len(means)
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(9)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    header = "ply\nformat binary_little_endian 1.0\nelement vertex %d\n" % n
    header += "".join(f"property float {p}\n" for p in names) + "end_header\n"
    f_dc = (np.asarray(rgb) - 0.5) / 0.28209479177387814
    rows = np.column_stack([means, np.zeros((n, 3)), f_dc, np.zeros((n, 9)), logit_opacity, log_scales, quats])
    path.write_bytes(header.encode() + b"".join(struct.pack("<%df" % len(names), *r) for r in rows.astype(np.float32)))


def _quat_rotmat(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def test_risk_on_a_reference_layout_ply(tmp_path, capsys):
    """`raem risk` on an anisotropic y-up map in centimeters equals a brute-force AV@R in world meters."""
    rng = np.random.default_rng(3)
    n = 60
    scale = 0.01  # the file is in centimeters
    # world (z up, meters) positions, written in the file's frame (y up, centimeters)
    world = np.column_stack([rng.uniform(0, 4, n), rng.uniform(-1, 1, n), rng.uniform(0, 1.5, n)])
    world[:8, 2] = 0.0  # floor Gaussians
    rot = up_rotation("y")  # file -> world rotation
    file_means = (world @ rot) / scale
    log_scales = np.log(rng.uniform(0.01, 0.08, (n, 3)) / scale)
    quats = rng.normal(size=(n, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    ply = tmp_path / "map.ply"
    _write_reference_ply(ply, file_means, log_scales, quats, rng.normal(size=n), rng.uniform(0, 1, (n, 3)))
    path_world = np.column_stack([np.linspace(0.2, 3.8, 10), np.zeros(10), np.full(10, 0.3)])
    csv = tmp_path / "path.csv"
    csv.write_text("# x,y,z in the map's frame\n" + "\n".join(",".join(f"{v:.9g}" for v in p) for p in (path_world @ rot) / scale))
    args = ["risk", str(ply), "--path", str(csv), "--up", "y", "--scale", str(scale), "--floor-height", "0", "--beta1", "2"]
    assert cli.main(args) == 0
    text = capsys.readouterr().out
    rows, lines = _rows(text)
    assert "anisotropic covariances" in lines[0]
    # reference: the float32 file values, transformed to world meters, brute-force AV@R (docs/method.md#risk)
    f32 = lambda x: np.asarray(x, np.float32).astype(np.float64)
    m = f32(file_means) @ rot.T * scale
    covs = np.stack([(_quat_rotmat(q) * np.exp(2 * s)) @ _quat_rotmat(q).T for q, s in zip(f32(quats), f32(log_scales))])
    covs = np.einsum("ij,njk,lk->nil", rot, covs, rot) * scale**2
    wp = np.asarray(path_world @ rot / scale, np.float64) @ rot.T * scale
    obst = m[:, 2] > 0.05
    from scipy.special import erfinv

    iota = erfinv(2 * 0.1 - 1)
    kappa = 1 / (math.sqrt(2 * math.pi) * 0.1 * math.exp(iota**2))
    for k, row in enumerate(rows):
        diff = m - wp[k]
        dist = np.linalg.norm(diff, axis=1)
        u = diff / dist[:, None]
        var = np.einsum("ni,nij,nj->n", u, covs, u)
        av = np.where(obst, dist - kappa * np.sqrt(var), np.inf)
        i = int(np.argmin(av))
        assert float(row[4]) == pytest.approx(av[i], abs=2e-4)
        assert int(row[5]) == i
        r = 2 * math.exp(-av[i])
        assert float(row[6]) == pytest.approx(r, abs=2e-4)
        assert int(row[7]) == int(((dist <= r) & obst).sum())
    assert f"{int(obst.sum())} obstacles" in lines[0]


USER_POLICY = '''
"""A policy of a user's own: the candidate whose camera lies farthest from the world origin, weighted."""
import dataclasses

import jax.numpy as jnp

from raem_jax.policies import Policy, register_policy


@dataclasses.dataclass(frozen=True)
class Farthest(Policy):
    name = "farthest_test"
    weight: float = 1.0

    def score(self, gaussians, cameras, state, key, mask, config):
        rot, t = cameras.w2c[:, :3, :3], cameras.w2c[:, :3, 3]
        centres = -jnp.einsum("cji,cj->ci", rot, t)  # -R^T t
        return self.weight * jnp.linalg.norm(centres, axis=-1)


register_policy(Farthest())
'''


def test_a_users_policy_runs_through_run_sweep_and_report(tmp_path):
    """A policy registered in the user's own module, named in ``policy.modules``: nothing else edited."""
    (tmp_path / "my_policies.py").write_text(USER_POLICY)
    (tmp_path / "sweep.toml").write_text(
        f'base = "{QUICK}"\n[set]\n"policy.modules" = ["my_policies"]\n"policy.name" = "farthest_test"\n'
        '"protocol.stage1_views" = 1\n"protocol.stage2_views" = 0\n"protocol.stage1_candidates" = 4\n'
        '[grid]\n"policy.farthest_test.weight" = [2.0]\n'
    )
    user = ["--set", 'policy.modules=["my_policies"]', "--set", 'policy.name="farthest_test"', "--set", "policy.farthest_test.weight=3.0"]
    script = (
        "import sys; from raem_jax import cli\n"
        f"sys.exit(cli.main({['run', str(QUICK), '--out', 'run', *TINY, *user]!r}) "
        "or cli.main(['sweep', 'sweep.toml', '--out', 'sw']) or cli.main(['report', 'sw', 'run', '--out', 'rep']))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for run, weight in ((tmp_path / "run", 3.0), (tmp_path / "sw" / "weight=2.0", 2.0)):
        assert '[policy.farthest_test]' in (run / "config.toml").read_text() and f"weight = {weight}" in (run / "config.toml").read_text()
        step = [json.loads(line) for line in (run / "steps.jsonl").read_text().splitlines()][1]
        w2c = np.asarray(step["candidates"]["w2c"])
        want = weight * np.linalg.norm(np.einsum("cji,cj->ci", w2c[:, :3, :3], w2c[:, :3, 3]), axis=-1)
        np.testing.assert_allclose(step["scores"], want, rtol=1e-5)
        assert step["policy"] == "farthest_test" and step["choice"] == int(np.argmax(want))
    assert "farthest_test weight=2" in (tmp_path / "rep" / "report.md").read_text()
