"""The raem console script: `raem demo` on the default scene and `raem demo --toy`."""

import json

import numpy as np
import pytest

from raem_jax import cli, load_ply, read_frames, risk
from raem_jax.groundtruth import surface_distance
from raem_jax.scenes import procedural


def _rows(out: str):
    lines = out.strip().splitlines()
    start = next(i for i, line in enumerate(lines) if line.split()[:1] == ["k"])
    return [line.split() for line in lines[start + 1 : start + 11]], lines


def test_demo_prints_per_waypoint_table(capsys):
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
    # the masked count is the brute-force ball count over obstacle Gaussians
    means = np.asarray(g.means, np.float64)
    d = np.linalg.norm(means[None] - np.asarray(wp, np.float64)[:, None], axis=-1)
    counts = ((d <= radius[:, None]) & np.asarray(obst)[None]).sum(1)
    assert [int(r[7]) for r in rows] == counts.tolist()
    assert counts.sum() > 0, "the demo path must have safety-critical waypoints"
    assert np.all(np.asarray(obst)[np.asarray(index)]), "the floor is never the closest obstacle"
    assert "masked environment" in lines[-1]


def test_demo_options_and_errors(capsys):
    assert cli.main(["demo", "--toy", "--beta1", "3", "--eps", "0.05"]) == 0
    rows, _ = _rows(capsys.readouterr().out)
    assert sum(int(r[7]) for r in rows) > 10
    assert cli.main(["demo", "--toy", "--eps", "1.5"]) == 2
    assert "eps" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main([])


def test_scene_demo_writes_consistent_results(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["demo", "--size", "48", "--views", "2", "--candidates", "4", "--beta1", "3", "--out", str(out)]
    assert cli.main(args) == 0
    text = capsys.readouterr().out
    assert "next-best view among 4 candidates" in text and "raem_fisherrf" in text
    r = json.loads((out / "results.json").read_text())
    frames = read_frames(out / "frames")
    assert len(frames) == 2 and frames[0].depth.shape == (48, 48)
    # the saved map reproduces the risk table, and d_hat is the exact clearance
    g = load_ply(out / "map.ply")
    scene = procedural("default")
    obst = risk.obstacle_mask(g, scene.floor_height)
    alpha, index = risk.path_risk(scene.path, g.means, g.sigmas, 0.1, obstacle_mask=obst)
    np.testing.assert_allclose(r["alpha"], np.asarray(alpha), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(r["d_hat"], surface_distance(scene, scene.path), atol=1e-9)
    assert r["gaussians"] == g.capacity
    picks = r["policies"]
    assert set(picks) == {"fisherrf", "raem_fisherrf", "random"}
    assert all(0 <= p["index"] < 4 for p in picks.values())
    assert picks["raem_fisherrf"]["mask_size"] > 0 and not picks["raem_fisherrf"]["fell_back"]
    # an existing, non-empty output directory is refused, not overwritten
    assert cli.main(args) == 2
    assert "not empty" in capsys.readouterr().err
