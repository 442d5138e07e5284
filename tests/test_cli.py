"""The raem console script: `raem demo` prints the per-waypoint risk table."""

import numpy as np
import pytest

from raem_jax import cli, risk


def _rows(out: str):
    lines = out.strip().splitlines()
    start = next(i for i, line in enumerate(lines) if line.split()[:1] == ["k"])
    return [line.split() for line in lines[start + 1 : start + 11]], lines


def test_demo_prints_per_waypoint_table(capsys):
    assert cli.main(["demo"]) == 0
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
    assert cli.main(["demo", "--beta1", "3", "--eps", "0.05"]) == 0
    rows, _ = _rows(capsys.readouterr().out)
    assert sum(int(r[7]) for r in rows) > 10
    assert cli.main(["demo", "--eps", "1.5"]) == 2
    assert "eps" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main([])
