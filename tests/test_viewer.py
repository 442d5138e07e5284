"""The viewer (raem_jax.viewer, ``raem view``): the run directory read into arrays against the run's own
records, its one-line errors through the command line, and the served page in a headless Chromium."""

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from matplotlib import colormaps
from scipy.spatial.transform import Rotation

from browser import Chromium, find_chromium
from raem_jax import cli, load_ply
from raem_jax.experiment import snapshots
from raem_jax.gaussians import quat_to_rotmat
from raem_jax.viewer import (
    RISK_RANGE,
    Frusta,
    ViewerError,
    check_comparable,
    colormap,
    home_camera,
    load_run,
    score_colors,
    side_by_side_offset,
    wxyz_from_matrix,
)

pytestmark = pytest.mark.user_precision  # as a user's process runs it (conftest)

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------ the pure part
@pytest.mark.parametrize("name", ["RdYlGn", "viridis"])
def test_colormap_is_matplotlib_s_clipped_and_places_inf_at_the_ends(name):
    v = np.array([-1.0, 0.0, 0.25, 0.5, 1.0, 3.0, np.inf, -np.inf, np.nan])
    rgb = colormap(v, 0.0, 1.0, name)
    ref = np.array([colormaps[name](float(t))[:3] for t in (0.0, 0.0, 0.25, 0.5, 1.0, 1.0, 1.0, 0.0)]) * 255
    np.testing.assert_allclose(rgb[:8], ref, atol=0.5)
    assert rgb.dtype == np.uint8 and tuple(rgb[8]) == (128, 128, 128)
    with pytest.raises(ValueError, match="need hi > lo"):
        colormap(v, 1.0, 1.0, name)


def test_score_colors_run_from_the_lowest_to_the_highest_score_and_gray_for_untried():
    s = np.array([3.0, -np.inf, 1.0, 2.0, np.nan])
    c = score_colors(s)
    top, bottom = np.round(np.array(colormaps["viridis"](1.0)[:3]) * 255), np.round(np.array(colormaps["viridis"](0.0)[:3]) * 255)
    np.testing.assert_array_equal(c[0], top)
    np.testing.assert_array_equal(c[2], bottom)
    assert tuple(c[1]) == tuple(c[4]) == (128, 128, 128)
    np.testing.assert_array_equal(score_colors(np.array([5.0, 5.0]))[0], np.round(np.array(colormaps["viridis"](0.5)[:3]) * 255))


@pytest.mark.parametrize("seed", range(4))
def test_wxyz_from_matrix_against_scipy(seed):
    rng = np.random.default_rng(seed)
    rot = Rotation.random(64, random_state=seed)
    mats = rot.as_matrix()
    # near half turns about each axis and the identity: each of the four formulas' rows
    mats[:4] = [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]), np.eye(3)]
    mats[4:8] = Rotation.from_rotvec(rng.normal(size=(4, 3)) * 1e-9 + np.eye(4, 3) * np.pi).as_matrix()
    q = wxyz_from_matrix(mats)
    ref = Rotation.from_matrix(mats).as_quat()[:, [3, 0, 1, 2]]  # scipy: x, y, z, w
    ref *= np.where(ref[:, :1] < 0, -1.0, 1.0)
    same = np.minimum(np.abs(q - ref).max(1), np.abs(q + ref).max(1))  # q and -q are one rotation (w = 0 ones)
    assert same.max() < 1e-9
    np.testing.assert_allclose(Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix(), mats, atol=1e-9)
    # the map's own quaternion convention (w first) gives the matrices back
    np.testing.assert_allclose(np.asarray(quat_to_rotmat(jnp.asarray(q))), mats, atol=1e-6)
    assert np.all(q[:, 0] >= 0) and np.allclose(np.linalg.norm(q, axis=1), 1.0)


def test_frusta_of_w2c_put_the_camera_at_its_center_looking_along_its_z():
    rot = Rotation.random(5, random_state=3).as_matrix()
    centers = np.random.default_rng(0).normal(size=(5, 3))
    w2c = np.tile(np.eye(4), (5, 1, 1))
    w2c[:, :3, :3] = np.transpose(rot, (0, 2, 1))
    w2c[:, :3, 3] = -np.einsum("cji,cj->ci", rot, centers)
    f = Frusta.of_w2c(w2c, (1, 2, 3), 0.5, 1.5)
    np.testing.assert_allclose(f.positions, centers, atol=1e-12)
    forward = Rotation.from_quat(f.wxyz[:, [1, 2, 3, 0]]).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(forward, rot[:, :, 2], atol=1e-12)
    assert len(f) == 5 and (f.rgb == [1, 2, 3]).all() and (f.fov, f.aspect) == (0.5, 1.5)


def _records(run):
    return [json.loads(line) for line in (run / "steps.jsonl").read_text().splitlines()]


def _position(w2c):
    w2c = np.asarray(w2c, np.float64)
    return -w2c[:3, :3].T @ w2c[:3, 3]


def test_a_run_view_is_the_runs_own_records(run_pair):
    for run in run_pair:
        view = load_run(run)
        records = _records(run)
        metrics = json.loads((run / "metrics.json").read_text())
        frames = json.loads((run / "frames" / "frames.json").read_text())["frames"]
        assert len(view.steps) == len(records) == metrics["steps"]
        np.testing.assert_allclose(view.d_hat, metrics["d_hat"])
        red_to_green = colormaps["RdYlGn"]
        for r, s in zip(records, view.steps):
            assert (s.step, s.stage, s.policy) == (r["step"], r["stage"], r["policy"])
            # each waypoint's color is its alpha_k on the risk scale (red at 0 m, green at 1 m)
            alpha = np.array([float(a) for a in r["alpha"]])
            np.testing.assert_array_equal(s.alpha, alpha)
            t = np.clip((np.nan_to_num(alpha, posinf=RISK_RANGE[1]) - RISK_RANGE[0]) / (RISK_RANGE[1] - RISK_RANGE[0]), 0, 1)
            np.testing.assert_allclose(s.alpha_rgb, np.array([red_to_green(x)[:3] for x in t]) * 255, atol=0.5)
            # the chosen frustum is the recorded choice, the candidates are the recorded ones with their scores
            chosen = np.array([_position(p["w2c"]) for p in r["chosen_poses"]])
            np.testing.assert_allclose(s.chosen.positions, chosen, rtol=0, atol=1e-6)  # the poses are float32 rotations: inverse and -R^T t agree to 1e-7
            if r["step"] == 0:
                assert s.candidates is None and s.choice is None and s.mask_radii is None and s.before is None
            else:
                assert s.choice == r["choice"] and len(s.candidates) == len(r["scores"])
                np.testing.assert_allclose(s.candidates.positions[s.choice], chosen[0], rtol=0, atol=1e-6)
                best = int(np.nanargmax(np.where(np.isfinite(s.scores), s.scores, -np.inf)))
                assert s.candidates.rgb[best].tolist() == np.round(np.array(colormaps["viridis"](1.0)[:3]) * 255).tolist()
                assert s.before is view.steps[r["step"] - 1].map
                assert len(s.mask_radii) == len(view.path) and s.mask_policy.startswith("raem_fisherrf")
            # the captured views so far are the frames' cameras, in order
            n = sum(len(x["chosen_poses"]) for x in records[: r["step"] + 1])
            np.testing.assert_allclose(s.captured.positions, [_position(c["camera"]["w2c"]) for c in frames[:n]], rtol=0, atol=1e-6)
            assert s.map.means.shape == (r["num_gaussians"], 3) and s.map.obstacle.sum() == r["obstacle_gaussians"]
        # the last step's map is map.ply, all of it
        np.testing.assert_allclose(view.steps[-1].map.means, np.asarray(load_ply(run / "map.ply").means), atol=1e-6)
        assert view.frame_image(0) == run / "frames" / "rgb" / "000000.png"


def test_two_runs_sharing_stage1_compare_side_by_side(run_pair, tmp_path):
    a, b = (load_run(r) for r in run_pair)
    check_comparable(a, b)
    off = side_by_side_offset(a, b, gap=1.0)
    a_hi = max(a.path[:, 0].max(), np.percentile(a.steps[-1].map.means[:, 0], 99))
    b_lo = min(b.path[:, 0].min(), np.percentile(b.steps[-1].map.means[:, 0], 1))
    assert off[0] == pytest.approx(a_hi - b_lo + 1.0) and off[1] == off[2] == 0
    position, target = home_camera([a, b], [np.zeros(3), off])
    assert position[2] > target[2]  # from above
    # a run of another seed does not share stage 1
    other = tmp_path / "other"
    shutil.copytree(run_pair[1], other)
    cfg = other / "config.toml"
    cfg.write_text(cfg.read_text().replace("seed = 0", "seed = 1", 1))
    with pytest.raises(ViewerError, match="do not share stage 1"):
        check_comparable(a, load_run(other))


def _broken(run, tmp_path, how):
    out = tmp_path / "broken"
    if how == "absent":
        return out
    if how == "file":
        out.write_text("x")
        return out
    if how == "empty":
        out.mkdir()
        return out
    shutil.copytree(run, out)
    if how == "unfinished":
        (out / "metrics.json").unlink()
        lines = (out / "steps.jsonl").read_text().splitlines(keepends=True)
        (out / "steps.jsonl").write_text("".join(lines[:-1]))
    elif how == "no maps":
        shutil.rmtree(out / "maps")
    elif how == "lost map":
        snapshots.snapshot_path(out, 1).unlink()
    elif how == "bad log":
        (out / "steps.jsonl").write_text("{not json\n")
    return out


ERRORS = [
    ("absent", "not a directory"),
    ("file", "not a directory"),
    ("empty", "not a run directory (no config.toml)"),
    ("unfinished", "the run has not finished (2 of 3 steps recorded, no metrics.json)"),
    ("no maps", "the run has no per-step maps (maps/)"),
    ("lost map", "the map of step 1 is missing"),
    ("bad log", "cannot be read"),
]


@pytest.mark.parametrize(("how", "match"), ERRORS)
def test_a_bad_run_directory_is_one_line(run_pair, tmp_path, how, match):
    bad = _broken(run_pair[0], tmp_path, how)
    with pytest.raises(ViewerError, match=re.escape(match)) as e:
        load_run(bad)
    assert "\n" not in str(e.value) and str(bad) in str(e.value)


# ------------------------------------------------------------------------------------ the command line
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(("how", "match"), [e for e in ERRORS if e[0] in ("absent", "empty", "unfinished", "no maps")])
def test_view_of_a_bad_run_directory_exits_2_with_one_line(run_pair, tmp_path, capsys, how, match):
    bad = _broken(run_pair[0], tmp_path, how)
    assert cli.main(["view", str(bad), "--port", str(_free_port())]) == 2
    err = capsys.readouterr().err
    assert err.startswith("raem: error: ") and match in err and err.count("\n") == 1


def test_view_on_a_port_in_use_exits_2_with_one_line(run_pair, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        assert cli.main(["view", str(run_pair[0]), "--port", str(port)]) == 2
    err = capsys.readouterr().err
    assert err == f"raem: error: port {port} on localhost is in use (Address already in use); choose another with --port N\n"


def test_view_of_runs_that_cannot_be_compared_exits_2(run_pair, tmp_path, capsys):
    other = tmp_path / "other"
    shutil.copytree(run_pair[1], other)
    (other / "config.toml").write_text((other / "config.toml").read_text().replace("seed = 0", "seed = 1", 1))
    for args, match in (([run_pair[0], other], "do not share stage 1"), ([run_pair[0]] * 3, "one run directory or compares two, got 3")):
        assert cli.main(["view", *map(str, args), "--port", str(_free_port())]) == 2
        err = capsys.readouterr().err
        assert match in err and err.count("\n") == 1


# ------------------------------------------------------------------------------------ in a browser
#: The longest wait for the viewer to start and for the page to show the scene (a loaded 2-core CI machine).
START_TIMEOUT, RENDER_TIMEOUT = 240.0, 240.0
#: viser's notice that WebGL runs in software (SwiftShader here) would cover part of the scene.
HIDE_TOASTS = ".mantine-Notifications-root { display: none !important; }"


def _near(image, colors, tol: float = 40.0):
    """Per color (C, 3): how many pixels of ``image`` lie within ``tol`` of it (Euclidean RGB; lighting,
    antialiasing and the blend along the path's segments move the drawn colors by up to about 30)."""
    px = image.reshape(-1, 1, 3).astype(np.float64)
    return (np.linalg.norm(px - np.asarray(colors, np.float64)[None], axis=-1) <= tol).sum(0)


def _scene_region(image):
    """The screenshot without viser's control panel (the right 30 %) and its axes widget (bottom left)."""
    h, w = image.shape[:2]
    scene = image[:, : int(w * 0.7)].copy()
    scene[int(h * 0.85) :, : int(w * 0.1)] = 255
    return scene


def _start_viewer(runs, port):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "raem_jax.cli", "view", *map(str, runs), "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)  # fmt: skip
    deadline, seen = time.monotonic() + START_TIMEOUT, []
    os.set_blocking(proc.stdout.fileno(), False)
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line:
            seen.append(line)
            if line.startswith("raem view: http://"):
                return proc
        elif proc.poll() is not None:
            break
        else:
            time.sleep(0.2)
    proc.kill()
    proc.wait()
    pytest.fail(f"raem view did not start within {START_TIMEOUT:.0f} s: {''.join(seen)[-2000:]}")


def test_the_viewer_shows_the_scene_in_chromium(run_pair, tmp_path):
    """The served page in headless Chromium: the scene rendered (not a blank page), the path in its risk colors."""
    chromium = find_chromium()
    if chromium is None:
        if os.environ.get("CI") == "true":
            pytest.fail("chromium is not installed (CI=true needs it: apt-get install chromium, as dev.sh does)")
        pytest.skip("chromium is not installed (apt-get install chromium, as dev.sh does)")
    views = [load_run(r) for r in run_pair]
    path_colors = np.unique(np.concatenate([v.steps[-1].alpha_rgb for v in views]), axis=0)
    port = _free_port()
    proc = _start_viewer(run_pair, port)
    try:
        with Chromium(chromium) as page:
            page.goto(f"http://localhost:{port}")
            page.add_style(HIDE_TOASTS)

            def shows_scene(image):  # on the scene itself: the panel's buttons and the axes widget have near colors
                found = _near(_scene_region(image), path_colors)
                return image.std() > 10 and (found >= 20).sum() >= min(3, len(path_colors))

            image = page.wait_for(shows_scene, timeout=RENDER_TIMEOUT, what="the scene with the path's risk colors",
                                  keep=tmp_path / "last.png")  # fmt: skip
    finally:
        proc.terminate()
        proc.wait(30)
    from PIL import Image

    Image.fromarray(image).save(tmp_path / "viewer.png")
    assert proc.returncode == 0
    # not uniform, and the path's colors are there, most of them on the scene (left of the panel)
    assert image.std() > 10 and len(np.unique(image.reshape(-1, 3), axis=0)) > 500
    assert (_near(_scene_region(image), path_colors) >= 20).sum() >= min(3, len(path_colors))
