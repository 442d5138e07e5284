"""The report on a small synthetic results set: tables against hand-computed means, t-intervals and pairs."""

import csv
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from raem_jax import cli
from raem_jax.report import collect_runs, stage1_disagreements, table1, table2, write_report, write_scale_report

#: Student t quantiles t_{0.975, df} (tables), so that the expected intervals do not use scipy.
T975 = {1: 12.706204736174707, 2: 4.302652729911275, 5: 2.570581835636314}

# synthetic W2 means: scene -> column -> per seed (0, 1, 2)
W2 = {
    "alpha": {
        "fisherrf": [0.30, 0.26, 0.34],
        "raem_fisherrf": [0.20, 0.24, 0.25],
        "random": [0.50, 0.55, 0.45],
        "ray_entropy": [0.40, 0.30, 0.35],
    },
    "beta": {
        "fisherrf": [0.10, 0.12, 0.11],
        "raem_fisherrf": [0.11, 0.09, 0.08],
        "random": [0.60, 0.61, 0.62],
    },
}


def _run(root: Path, scene, policy, seed, w2_mean, *, beta1=0.2, radius=1.0, empty=(), status="ok"):
    d = root / f"scene={scene},policy={policy},b={beta1},r={radius},seed={seed}"
    d.mkdir(parents=True)
    (d / "config.toml").write_text(
        f'seed = {seed}\n\n[scene]\nname = "{scene}"\n\n[capture]\nwidth = 64\n\n'
        f'[policy]\nname = "{policy}"\nbeta1 = {beta1}\nbeta2 = 1.0\nradius = {radius}\n'
    )
    if status != "ok":
        return d
    m = {
        "scene": scene, "policy": policy, "seed": seed, "steps": 3, "views": 3,
        "w2_mean": w2_mean, "w2_joint": "inf" if w2_mean == "inf" else 2 * w2_mean,
        "alpha": [0.5, 0.4, 0.3], "d_hat": [0.6, 0.45, 0.2], "w2_per_waypoint": [w2_mean] * 3, "closest": [0, 1, 2],
        "mu": [0.5, 0.4, 0.3], "sigma": [0.01] * 3, "sigma_hat": 1e-3, "eps": 0.1, "num_gaussians": 100,
        "w2_mean_per_step": [0.9, 0.5, w2_mean],
        "mask_sizes_stage2": [5, 0], "mask_empty_steps": list(empty),
    }
    (d / "metrics.json").write_text(json.dumps(m))
    return d


@pytest.fixture
def results(tmp_path):
    root = tmp_path / "sweep"
    for scene, cols in W2.items():
        for col, values in cols.items():
            for seed, v in enumerate(values):
                _run(root, scene, col, seed, v)
    # Table II: two radius-3 runs (one with an empty mask), one beta1 = 1 run
    _run(root, "alpha", "uniform_radius", 0, 0.40, radius=3.0, empty=[2])
    _run(root, "alpha", "uniform_radius", 1, 0.44, radius=3.0)
    _run(root, "alpha", "raem_fisherrf", 0, 0.22, beta1=1.0, empty=[1, 2])
    # a failed run (sweep.json has its error), an unfinished one, a non-finite one
    failed = _run(root, "beta", "ray_entropy", 0, None, status="failed")
    _run(root, "beta", "ray_entropy", 1, None, status="unfinished")
    _run(root, "beta", "ray_entropy", 2, "inf")
    (root / "sweep.json").write_text(json.dumps({"runs": [
        {"run": failed.name, "status": "failed", "error": "RuntimeError: boom"},
        {"run": "scene=gamma,policy=random,seed=0", "status": "failed", "scene": "gamma", "policy": "random", "seed": 0,
         "error": "ValueError: scene.mesh: file not found"},
    ]}))
    return root


def _mean_ci(x):
    x = np.asarray(x, float)
    n = len(x)
    sd = math.sqrt(sum((v - x.mean()) ** 2 for v in x) / (n - 1))
    return x.mean(), T975[n - 1] * sd / math.sqrt(n)


def test_collect_runs_lists_every_status(results):
    runs = collect_runs([results])
    status = sorted(r.status for r in runs)
    assert status.count("ok") == 21 + 3
    assert status.count("failed") == 2 and status.count("unfinished") == 1 and status.count("non-finite") == 1
    failed = {r.error for r in runs if r.status == "failed"}
    assert failed == {"RuntimeError: boom", "ValueError: scene.mesh: file not found"}
    with pytest.raises(ValueError, match="holds no run"):
        (results.parent / "empty").mkdir()
        collect_runs([results.parent / "empty"])


def test_table1_against_hand_computed_statistics(results):
    rows = {(r["metric"], r["scene"], r["baseline"]): r for r in table1(collect_runs([results]))}
    for scene in ("alpha", "beta"):
        r = rows[("w2_mean", scene, "fisherrf")]
        assert r["raem"] == "raem_fisherrf b1=0.2"  # the paper's beta1, not the beta1 = 1 run
        b, x = W2[scene]["fisherrf"], W2[scene]["raem_fisherrf"]
        for stats, values in ((r["baseline_stats"], b), (r["raem_stats"], x), (r["random_stats"], W2[scene]["random"])):
            m, h = _mean_ci(values)
            assert stats["n"] == 3 and stats["mean"] == pytest.approx(m, rel=1e-12) and stats["ci"] == pytest.approx(h, rel=1e-9)
        d = np.subtract(b, x)
        md, hd = _mean_ci(d)
        p = r["paired"]
        assert p["n"] == 3 and p["diff"] == pytest.approx(md, rel=1e-12) and p["diff_ci"] == pytest.approx(hd, rel=1e-9)
        assert p["wins"] == int(np.sum(np.asarray(x) < np.asarray(b)))
        assert p["reduction_pct"] == pytest.approx(100 * md / np.mean(b), rel=1e-12)
        # the paired t-test with 2 degrees of freedom: p = 1 - |t| / sqrt(t^2 + 2)
        t = md / (np.std(d, ddof=1) / math.sqrt(3))
        assert p["p"] == pytest.approx(1 - abs(t) / math.sqrt(t * t + 2), rel=1e-9)
        # W2 joint is twice W2 mean in this set
        assert rows[("w2_joint", scene, "fisherrf")]["paired"]["diff"] == pytest.approx(2 * md, rel=1e-12)
    assert rows[("w2_mean", "alpha", "fisherrf")]["paired"]["wins"] == 3
    assert rows[("w2_mean", "beta", "fisherrf")]["paired"]["wins"] == 2
    # overall: the six (scene, seed) pairs pooled
    o = rows[("w2_mean", "overall", "fisherrf")]
    b = W2["alpha"]["fisherrf"] + W2["beta"]["fisherrf"]
    x = W2["alpha"]["raem_fisherrf"] + W2["beta"]["raem_fisherrf"]
    m, h = _mean_ci(b)
    assert o["baseline_stats"]["n"] == 6 and o["baseline_stats"]["mean"] == pytest.approx(m) and o["baseline_stats"]["ci"] == pytest.approx(h)
    md, hd = _mean_ci(np.subtract(b, x))
    assert o["paired"]["n"] == 6 and o["paired"]["diff"] == pytest.approx(md) and o["paired"]["diff_ci"] == pytest.approx(hd)
    assert o["paired"]["wins"] == 5
    # ray entropy: the baseline on alpha only; its RaEM column never ran: absent, not 0
    r = rows[("w2_mean", "alpha", "ray_entropy")]
    assert r["baseline_stats"]["n"] == 3 and r["baseline_stats"]["mean"] == pytest.approx(0.35)
    assert r["raem_stats"] == {"n": 0, "mean": None, "ci": None} and r["paired"] is None
    # the failed / unfinished / non-finite ray_entropy runs on beta are left out
    assert rows[("w2_mean", "beta", "ray_entropy")]["baseline_stats"]["n"] == 0


def test_table2_columns_and_empty_masks(results):
    rows = {(r["column"], r["scene"]): r for r in table2(collect_runs([results]))}
    assert [c for c, s in rows if s == "overall"][:11] == [
        "uniform_radius r=3", "uniform_radius r=2", "uniform_radius r=1", "uniform_radius r=0.5", "uniform_radius r=0.1",
        "raem_fisherrf b1=0.2", "raem_fisherrf b1=0.5", "raem_fisherrf b1=1", "raem_fisherrf b1=2", "raem_fisherrf b1=3",
        "expected_distance"]
    r3 = rows[("uniform_radius r=3", "alpha")]
    m, h = _mean_ci([0.40, 0.44])
    assert r3["w2_mean"]["n"] == 2 and r3["w2_mean"]["mean"] == pytest.approx(m) and r3["w2_mean"]["ci"] == pytest.approx(h)
    assert (r3["empty_steps"], r3["stage2_steps"], r3["runs_with_empty"]) == (1, 4, 1)
    b1 = rows[("raem_fisherrf b1=1", "overall")]
    assert b1["w2_mean"] == {"n": 1, "mean": 0.22, "ci": None} and (b1["empty_steps"], b1["stage2_steps"]) == (2, 2)
    absent = rows[("uniform_radius r=0.1", "overall")]
    assert absent["w2_mean"]["n"] == 0 and absent["empty_steps"] is None
    r02 = rows[("raem_fisherrf b1=0.2", "beta")]
    assert r02["w2_mean"]["mean"] == pytest.approx(np.mean(W2["beta"]["raem_fisherrf"]))


def test_table2_pairs_each_column_with_the_paper_radius(tmp_path):
    """Δ = column − RaEM b1 = 0.2 over the scenes and seeds both ran; p from the t statistic (2 df, closed form)."""
    root = tmp_path / "t2"
    raem = {("alpha", 0): 0.20, ("alpha", 1): 0.24, ("beta", 0): 0.11, ("beta", 1): 0.30}
    r3 = {("alpha", 0): 0.40, ("alpha", 1): 0.44, ("beta", 0): 0.15}  # beta seed 1 did not run: 3 pairs
    for (scene, seed), v in raem.items():
        _run(root, scene, "raem_fisherrf", seed, v)
    for (scene, seed), v in r3.items():
        _run(root, scene, "uniform_radius", seed, v, radius=3.0)
    _run(root, "alpha", "uniform_radius", 2, 0.50, radius=2.0)  # no RaEM run of seed 2: no pair
    rows = {(r["column"], r["scene"]): r for r in table2(collect_runs([root]))}
    d = np.array([0.20, 0.20, 0.04])
    m, h = _mean_ci(d)
    t = m / (d.std(ddof=1) / math.sqrt(3))
    p = rows[("uniform_radius r=3", "overall")]["paired"]
    assert (p["n"], p["wins"]) == (3, 3)
    assert p["diff"] == pytest.approx(m) and p["diff_ci"] == pytest.approx(h)
    assert p["p"] == pytest.approx(1.0 - abs(t) / math.sqrt(t * t + 2.0))
    assert p["reduction_pct"] == pytest.approx(100.0 * m / np.mean([0.40, 0.44, 0.15]))
    assert rows[("uniform_radius r=3", "beta")]["paired"]["n"] == 1
    assert rows[("raem_fisherrf b1=0.2", "overall")]["paired"] is None  # the reference itself
    assert rows[("uniform_radius r=2", "overall")]["paired"] is None
    write_report([root])
    md = (root / "report" / "table2.md").read_text()
    assert f"| {m:+.4f} ± {h:.4f} | {p['p']:.3g} | 3 / 3 |" in md
    row = next(r for r in csv.DictReader((root / "report" / "table2.csv").open())
               if r["column"] == "uniform_radius r=3" and r["scene"] == "overall")
    assert row["pairs_n"] == "3" and float(row["diff_mean"]) == pytest.approx(m)


def test_write_report_files(results, tmp_path):
    # the plot of the masked environment is linked from the run directory, when the run drew it
    env = results / "scene=alpha,policy=fisherrf,b=0.2,r=1.0,seed=0" / "plots" / "environment.png"
    env.parent.mkdir()
    env.write_bytes(b"\x89PNG")
    report = write_report([results])
    out = results / "report"
    assert report == out / "report.md"
    for f in ("table1.csv", "table1.md", "table2.csv", "table2.md", "runs.csv", "w2_table1.png", "w2_table2.png",
              "w2_views.png", "risk_alpha.png", "risk_beta.png"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    text = report.read_text()
    copy = "environment/scene_alpha_policy_fisherrf_b_0.2_r_1.0_seed_0.png"  # copied: the report folder stands alone
    assert f"]({copy})" in text and (out / copy).read_bytes() == b"\x89PNG"
    assert "RuntimeError: boom" in text and "scene.mesh: file not found" in text and "non-finite" in text
    for f in ("w2_table1.png", "risk_alpha.png", "table1.csv"):
        assert f"({f})" in text
    # CSV: absent columns are empty cells, not zeros
    t1 = list(csv.DictReader((out / "table1.csv").open()))
    ray = next(r for r in t1 if r["metric"] == "w2_mean" and r["scene"] == "alpha" and r["baseline"] == "ray_entropy")
    assert ray["raem_n"] == "0" and ray["raem_mean"] == "" and ray["diff_mean"] == "" and ray["p_value"] == ""
    fish = next(r for r in t1 if r["metric"] == "w2_mean" and r["scene"] == "alpha" and r["baseline"] == "fisherrf")
    assert float(fish["baseline_mean"]) == pytest.approx(0.30) and fish["raem_wins"] == "3"
    md = (out / "table1.md").read_text()
    assert "| alpha | fisherrf: 0.3000 ± " in md and "| – |" in md
    t2 = (out / "table2.md").read_text()
    assert "| uniform_radius r=3 | 0.4200 ± " in t2 and "1 / 4 (25 %)" in t2
    assert "| uniform_radius r=0.1 | – | – |" in t2
    assert not list(out.glob("*.tmp"))


def test_cli_report(results, tmp_path, capsys):
    assert cli.main(["report", str(results), "--out", str(tmp_path / "rep")]) == 0
    out = capsys.readouterr().out
    assert "report.md" in out and (tmp_path / "rep" / "report.md").is_file()
    assert cli.main(["report", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("raem: error:") and "not a directory" in err[0]
    with pytest.raises(SystemExit) as e:
        cli.main(["report", "--help"])
    assert e.value.code == 0


def test_stage2_table_gains_fallbacks_and_the_oracle_share(tmp_path):
    """Stage-2 gains and the oracle share by hand: two scene-seeds, fisherrf and raem against the oracle."""
    from raem_jax.report import stage2_table

    root = tmp_path / "s2"
    # (scene, seed) -> W2 after stage 1 (shared), final per column
    s1 = {("a", 0): 0.30, ("a", 1): 0.20}
    final = {"fisherrf": [0.28, 0.21], "raem_fisherrf": [0.25, 0.18], "oracle": [0.20, 0.15], "risk_eig": [0.22, 0.19]}
    for col, values in final.items():
        for ((scene, seed), first), v in zip(s1.items(), values):
            d = _run(root, scene, col, seed, v)
            m = json.loads((d / "metrics.json").read_text())
            m.update(w2_mean_after_stage1=first, aim={"stage1": "random", "stage2": "random"},
                     mask_unseen_steps=[7] if col == "raem_fisherrf" else [], floor_scored=[2] if col == "fisherrf" else [])
            (d / "metrics.json").write_text(json.dumps(m))
    rows = {r["column"]: r for r in stage2_table(collect_runs([root]))}
    assert list(rows)[-1] == "oracle" and rows["oracle"]["diagnostic"] and not rows["fisherrf"]["diagnostic"]
    oracle_gain = (0.30 - 0.20) + (0.20 - 0.15)
    assert rows["fisherrf"]["oracle_share"] == pytest.approx(((0.30 - 0.28) + (0.20 - 0.21)) / oracle_gain)
    assert rows["raem_fisherrf b1=0.2"]["oracle_share"] == pytest.approx(((0.30 - 0.25) + (0.20 - 0.18)) / oracle_gain)
    assert rows["oracle"]["oracle_share"] == pytest.approx(1.0) and rows["fisherrf"]["oracle_pairs"] == 2
    assert rows["fisherrf"]["gain"]["mean"] == pytest.approx(((0.30 - 0.28) + (0.20 - 0.21)) / 2)
    assert rows["raem_fisherrf b1=0.2"]["unseen_steps"] == 2 and rows["fisherrf"]["floor_scored"] == 2
    assert rows["fisherrf"]["aim"] == "random / random" and rows["fisherrf"]["stage2_steps"] == 4
    assert rows["oracle"]["per_view"] == pytest.approx([0.9, 0.5, (0.20 + 0.15) / 2])  # _run's steps: 0.9, 0.5, final
    # paired against FisherRF and RaEM-FisherRF by hand: d = baseline - column over the two scene-seeds
    d = np.array([0.28 - 0.20, 0.21 - 0.15])
    against = rows["oracle"]["against"]["fisherrf"]
    assert against["diff"] == pytest.approx(d.mean()) and against["wins"] == 2 and against["n"] == 2
    assert against["diff_ci"] == pytest.approx(T975[1] * d.std(ddof=1) / math.sqrt(2))
    assert rows["raem_fisherrf b1=0.2"]["against"]["fisherrf"]["diff"] == pytest.approx(((0.28 - 0.25) + (0.21 - 0.18)) / 2)
    assert set(rows["fisherrf"]["against"]) == {"raem_fisherrf b1=0.2", "risk_eig"}  # never against itself; random did not run
    assert set(rows["oracle"]["against"]) == {"fisherrf", "raem_fisherrf b1=0.2", "risk_eig"}
    assert rows["oracle"]["against"]["risk_eig"]["diff"] == pytest.approx(((0.22 - 0.20) + (0.19 - 0.15)) / 2)
    assert rows["risk_eig"]["against"]["raem_fisherrf b1=0.2"]["wins"] == 1  # 0.22 < 0.25, 0.19 > 0.18
    assert rows["fisherrf"]["by_scene"]["a"]["mean"] == pytest.approx((0.28 + 0.21) / 2)
    assert rows["fisherrf"]["coverage"]["n"] == 0  # _run writes no coverage
    # _run's waypoints: d_hat 0.6, 0.45, 0.2 (the last critical), W2 equal at each: both classes hold the run's W2
    assert rows["oracle"]["critical"]["mean"] == pytest.approx((0.20 + 0.15) / 2)
    assert rows["oracle"]["rest"]["n"] == 2
    report = write_report([root]).read_text()
    assert "No run recorded its wall time." in report  # _run writes none
    assert "| oracle | 0.9000 | 0.5000 | 0.1750 |" in report
    assert f"| oracle | fisherrf | +{100 * d.mean() / 0.245:.1f} % | +{d.mean():.4f} ± " in report
    assert "oracle (diagnostic ceiling)" in report and "| fisherrf | random / random |" in report


def _cells(line: str) -> int:
    assert line.startswith("|") and line.endswith("|"), line
    return line.count("|") - 1


def test_table2_markdown_without_usable_runs_is_well_formed(tmp_path):
    """No finished run: Table II's header, delimiter and rows have one cell count (no empty scene cell)."""
    root = tmp_path / "sweep"
    _run(root, "alpha", "fisherrf", 0, None, status="unfinished")
    write_report([root])
    lines = (root / "report" / "table2.md").read_text().strip().splitlines()
    assert len(lines) > 2
    assert {_cells(line) for line in lines} == {6}, lines


@pytest.mark.parametrize("policy, table, column", [
    ("raem_fisherrf", "[policy.raem_fisherrf]\nbeta1 = 1.0\nbeta2 = 0.5\n", "raem_fisherrf b1=1,b2=0.5"),
    ("uniform_radius", "[policy.uniform_radius]\nradius = 3.0\n", "uniform_radius r=3"),
    ("expected_distance", "", "expected_distance"),
    ("raem_ray_entropy", "", "raem_ray_entropy b1=0.2"),
    ("oracle", "[policy.oracle]\nsubset = 4\n", "oracle"),
    ("not_registered_here", "[policy.not_registered_here]\nk = 1\n", "not_registered_here"),
])  # fmt: skip
def test_columns_of_todays_config_form(tmp_path, policy, table, column):
    """A run's column is its configured policy's, from the ``[policy.<name>]`` table of its config."""
    from raem_jax.report import column_of

    doc = tomllib.loads(f'seed = 0\n[scene]\nname = "alpha"\n[policy]\nname = "{policy}"\n{table}')
    assert column_of(doc) == column


def _scale_run(root: Path, width, scene, policy, seed, *, s1, final, masks, seen=None, candidates=10):
    d = root / f"w={width},scene={scene},policy={policy},seed={seed}"
    d.mkdir(parents=True)
    (d / "config.toml").write_text(
        f'seed = {seed}\n\n[scene]\nname = "{scene}"\n\n[capture]\nwidth = {width}\nheight = {width}\n\n'
        f'[protocol]\nstage2_candidates = {candidates}\n\n[policy]\nname = "{policy}"\n'
    )
    m = {
        "scene": scene, "policy": policy, "seed": seed, "steps": 4, "views": 4, "w2_mean": final, "w2_joint": 2 * final,
        "alpha": [0.5], "d_hat": [0.6], "w2_per_waypoint": [final], "closest": [0], "mu": [0.5], "sigma": [0.01],
        "sigma_hat": 1e-3, "eps": 0.1, "num_gaussians": 100, "w2_mean_after_stage1": s1,
        "w2_mean_per_step": [0.9, s1, (s1 + final) / 2, final], "raem_mask_sizes_paper_stage2": masks,
        "mask_sizes_stage2": masks, "mask_seen_stage2": seen if seen is not None else [None] * len(masks), "mask_empty_steps": [],
    }
    (d / "metrics.json").write_text(json.dumps(m))


def test_scale_table_by_hand(tmp_path):
    """Two resolutions, FisherRF and RaEM on two shared scene-seeds (a third only at one resolution is left out)."""
    from raem_jax.report import scale_table, write_scale_report

    root = tmp_path / "scale"
    # (width, scene, seed) -> (W2 after stage 1, FisherRF final, RaEM final)
    w2 = {(64, "a", 0): (0.30, 0.28, 0.25), (64, "b", 0): (0.20, 0.19, 0.20),
          (128, "a", 0): (0.10, 0.09, 0.07), (128, "b", 0): (0.12, 0.12, 0.10), (128, "c", 0): (0.5, 0.5, 0.1)}
    for (w, scene, seed), (s1, fr, ra) in w2.items():
        _scale_run(root, w, scene, "fisherrf", seed, s1=s1, final=fr, masks=[3, 5])
        _scale_run(root, w, scene, "raem_fisherrf", seed, s1=s1, final=ra, masks=[3, 5], seen=[2, 4] if w == 64 else [6, 8])
    t = scale_table(collect_runs([root]))
    assert t["scene_seeds"] == [("a", 0), ("b", 0)]
    rows = {(r["resolution"][0], r["column"]): r for r in t["rows"]}
    assert list(rows) == [(64, "fisherrf"), (64, "raem_fisherrf b1=0.2"), (128, "fisherrf"), (128, "raem_fisherrf b1=0.2")]
    r = rows[(128, "raem_fisherrf b1=0.2")]
    assert r["n"] == 2 and r["candidates"] == [10]
    assert r["final"]["mean"] == pytest.approx((0.07 + 0.10) / 2)
    assert r["gain"]["mean"] == pytest.approx(((0.10 - 0.07) + (0.12 - 0.10)) / 2)
    assert r["seen_share"]["mean"] == pytest.approx(np.mean([0.6, 0.8, 0.6, 0.8])) and r["mask_paper"]["mean"] == pytest.approx(4.0)
    assert rows[(64, "fisherrf")]["seen_share"]["n"] == 0
    assert r["per_view"] == pytest.approx([0.9, 0.11, np.mean([(0.10 + 0.07) / 2, (0.12 + 0.10) / 2]), 0.085])
    d = np.array([0.09 - 0.07, 0.12 - 0.10])
    p = t["paired"][(128, 128)]
    assert p["diff"] == pytest.approx(d.mean()) and p["wins"] == 2 and p["n"] == 2
    assert t["paired"][(64, 64)]["wins"] == 1  # 0.25 < 0.28, 0.20 = 0.20 is no win
    md = write_scale_report([root], tmp_path / "out").read_text()
    assert "| 128 x 128 | raem_fisherrf b1=0.2 | 10 |" in md and "a seed 0, b seed 0" in md
    assert (tmp_path / "out" / "scale_views.png").stat().st_size > 0
    with open(tmp_path / "out" / "scale.csv") as f:
        assert len(list(csv.DictReader(f))) == 4
    with pytest.raises(ValueError, match="two or more resolutions"):
        write_scale_report([root / "w=64,scene=a,policy=fisherrf,seed=0"], tmp_path / "out2")


def test_wall_table_means_per_phase(tmp_path):
    from raem_jax.report.tables import PHASES, wall_table

    root = tmp_path / "w"
    for seed, (run, fit) in enumerate([(100.0, 60.0), (140.0, 80.0)]):
        d = _run(root, "a", "fisherrf", seed, 0.1)
        m = json.loads((d / "metrics.json").read_text())
        m["wall_s"] = {"run": run, "fit": fit, "score": 10.0 * (seed + 1)}
        (d / "metrics.json").write_text(json.dumps(m))
    (row,) = wall_table(collect_runs([root]))
    assert row["run"]["mean"] == pytest.approx(120.0) and row["run"]["ci"] == pytest.approx(T975[1] * np.std([100, 140], ddof=1) / math.sqrt(2))
    assert row["fit"] == pytest.approx(70.0) and row["score"] == pytest.approx(15.0) and row["oracle"] == 0.0
    assert set(PHASES) <= set(row)
    assert "| fisherrf | 120.0 ± 254.1 (2) | 0.0 | 15.0 | 0.0 | 0.0 | 70.0 | 0.0 |" in write_report([root]).read_text()


def test_cli_report_scale_needs_out(results, capsys):
    assert cli.main(["report", str(results), "--scale"]) == 2
    assert "--out" in capsys.readouterr().err


def test_views_plot_has_one_legend_for_every_column(tmp_path, monkeypatch):
    """A column missing from the first panel (random on the second scene only) is still in the legend."""
    from types import SimpleNamespace

    from raem_jax.report import plots

    figs = []
    monkeypatch.setattr(plots, "_save", lambda plt, fig, path: figs.append(fig))

    def run(scene, column):
        return SimpleNamespace(scene=scene, column=column, metrics=SimpleNamespace(w2_mean_per_step=[0.3, 0.2, 0.1], views=3))

    runs = [run("a", "fisherrf"), run("b", "fisherrf"), run("b", "random")]
    plots.plot_views(tmp_path / "v.png", runs, ["a", "b"], ["fisherrf", "random", "oracle"])
    (fig,) = figs
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["fisherrf", "random"]
    assert all(ax.get_legend() is None for ax in fig.axes)
    lines = {line.get_label(): line for ax in fig.axes for line in ax.get_lines()}
    np.testing.assert_array_equal(lines["random"].get_xdata(), [1, 2, 3])  # views after each step


def test_scale_views_plot_keeps_one_color_per_column(tmp_path, monkeypatch):
    """A column has the same color in every resolution's panel, so the one legend reads right for all."""
    from raem_jax.report import plots

    figs = []
    monkeypatch.setattr(plots, "_save", lambda plt, fig, path: figs.append(fig))
    rows = [{"resolution": (64, 64), "column": "fisherrf", "per_view": [0.3, 0.2]},
            {"resolution": (64, 64), "column": "raem", "per_view": [0.3, 0.1]},
            {"resolution": (128, 128), "column": "raem", "per_view": [0.2, 0.1]}]  # raem first in this panel
    plots.plot_scale_views(tmp_path / "s.png", rows)
    (fig,) = figs
    colors = {}
    for ax in fig.axes:
        for line in ax.get_lines():
            colors.setdefault(line.get_label(), set()).add(line.get_color())
    assert colors == {"fisherrf": {"C0"}, "raem": {"C1"}}
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["fisherrf", "raem"]


@pytest.mark.parametrize("s1_raem, noted", [(0.3, False), (0.3000001, True)])
def test_runs_that_share_a_stage1_config_but_not_its_w2_are_noted(tmp_path, s1_raem, noted):
    root = tmp_path / "sweep"
    _scale_run(root, 64, "default", "fisherrf", 0, s1=0.3, final=0.2, masks=[None])
    _scale_run(root, 64, "default", "raem_fisherrf", 0, s1=s1_raem, final=0.1, masks=[3], seen=[4])
    # another seed and another resolution are other stage-1 configs: never grouped with these
    _scale_run(root, 64, "default", "raem_fisherrf", 1, s1=0.5, final=0.1, masks=[3], seen=[4])
    other = tmp_path / "sweep128"
    _scale_run(other, 128, "default", "fisherrf", 0, s1=0.25, final=0.2, masks=[None])
    _scale_run(other, 128, "default", "raem_fisherrf", 0, s1=0.25, final=0.1, masks=[3], seen=[4])
    notes = stage1_disagreements(collect_runs([root, other]))
    assert len(notes) == int(noted)
    if noted:
        assert "scene default, seed 0" in notes[0] and "0.3 to 0.3" in notes[0]
        assert "`w=64,scene=default,policy=fisherrf,seed=0`" in notes[0] and "`w=64,scene=default,policy=raem_fisherrf,seed=0`" in notes[0]
    report = write_report([root], tmp_path / "report").read_text()
    scale = write_scale_report([root, other], tmp_path / "scale").read_text()
    for text in (report, scale):
        assert ("share a stage-1 config but not its W2" in text) == noted


def test_per_run_table_lists_every_scene_seed(tmp_path):
    from raem_jax.report import per_run_table

    root = tmp_path / "sweep"
    _scale_run(root, 64, "zeta", "fisherrf", 1, s1=0.4, final=0.3, masks=[None, None])
    _scale_run(root, 64, "zeta", "raem_fisherrf", 1, s1=0.4, final=0.2, masks=[0, 7], seen=[None, 5])
    _scale_run(root, 64, "zeta", "random", 0, s1=0.5, final=0.45, masks=[None, None])
    _scale_run(root, 64, "eta", "fisherrf", 0, s1=0.1, final=0.05, masks=[None, None])
    t = per_run_table(collect_runs([root]))
    assert t["columns"] == ["fisherrf", "raem_fisherrf b1=0.2", "random"]
    # scenes in the order the runs were read (path order: eta first), then seeds
    assert [(r["scene"], r["seed"]) for r in t["rows"]] == [("eta", 0), ("zeta", 0), ("zeta", 1)]
    eta, zeta0, zeta1 = t["rows"]
    assert eta["final"] == {"fisherrf": 0.05} and eta["mask"] is None and eta["after_stage1"] == 0.1
    assert zeta0["final"] == {"random": 0.45} and zeta0["after_stage1"] == 0.5
    assert zeta1["final"] == {"fisherrf": 0.3, "raem_fisherrf b1=0.2": 0.2}
    assert zeta1["mask"] == [0, 7] and zeta1["seen"] == [None, 5]
    out = tmp_path / "report"
    text = write_report([root], out).read_text()
    assert "| zeta | 1 | 0.4000 | 0.3000 | 0.2000 | – | [0, 7] | [None, 5] |" in text
    assert "| eta | 0 | 0.1000 | 0.0500 | – | – | – | – |" in text
    rows = list(csv.DictReader((out / "per_run.csv").open()))
    assert rows[2]["raem_mask_paper"] == "0;7" and rows[2]["raem_mask_seen"] == ";5" and rows[0]["random"] == ""
    assert float(rows[1]["random"]) == 0.45
