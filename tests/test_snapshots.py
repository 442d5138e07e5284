"""The per-step map snapshots (raem_jax.experiment.snapshots): the writer, the reader, and what a run writes."""

import json
import shutil

import numpy as np
import pytest

from raem_jax import Gaussians, load_ply
from raem_jax.experiment import load_run_config, snapshots
from raem_jax.policies import RaEMFisherRF, UniformRadius

pytestmark = pytest.mark.user_precision  # as a user's process runs it (conftest)


def _map(n: int, seed: int, floor_share: float = 0.3):
    rng = np.random.default_rng(seed)
    floor = rng.random(n) < floor_share
    g = Gaussians.create(rng.normal(size=(n, 3)) * 2, np.exp(rng.uniform(-5, -1, n)), rng.uniform(0.01, 0.99, n),
                         rng.random((n, 3)), capacity="bucket", floor=floor)  # fmt: skip
    return g, floor


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("n", [0, 1, 700])
def test_a_snapshot_round_trips_with_its_quantization(tmp_path, n, masked):
    g, floor = _map(n, seed=n)
    rng = np.random.default_rng(1)
    obstacles = np.zeros(g.capacity, bool)
    obstacles[:n] = ~floor & (rng.random(n) < 0.9)
    path = rng.normal(size=(5, 3))
    mask = (RaEMFisherRF(beta1=0.5), rng.uniform(0, 1, 5), rng.normal(size=(12, 3))) if masked else None
    snap = snapshots.snapshot_of(3, g, obstacles, path, -0.25, mask)
    p = snapshots.write_snapshot(tmp_path, snap)
    assert p == tmp_path / "maps" / "step_003.npz" and not list(p.parent.glob(".*"))  # no temporary file left
    back = snapshots.read_snapshot(tmp_path, 3)
    # the quantization against the float64 map: float32 centers, float16 sigma, 8-bit opacity and color
    np.testing.assert_allclose(back.means, np.asarray(g.means)[:n], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(back.sigma.astype(np.float64), np.asarray(g.sigmas)[:n], rtol=1e-3)
    np.testing.assert_allclose(back.opacity / 255.0, np.asarray(g.opacities)[:n], atol=0.5 / 255 + 1e-12)
    np.testing.assert_allclose(back.rgb / 255.0, np.asarray(g.rgb)[:n], atol=0.5 / 255 + 1e-12)
    np.testing.assert_array_equal(back.obstacle, obstacles[:n])
    np.testing.assert_array_equal(back.floor, floor)
    np.testing.assert_array_equal(back.path, path)
    assert back.floor_height == -0.25 and back.step == 3 and back.num_gaussians == n
    if masked:
        assert back.mask_policy == "raem_fisherrf" and back.mask_params == {"beta1": 0.5, "beta2": 1.0}
        np.testing.assert_allclose(back.mask_radii, mask[1], rtol=1e-7)
        np.testing.assert_allclose(back.mask_means, mask[2], rtol=1e-7)
    else:
        assert back.mask_policy is None and back.mask_radii is None and back.mask_means is None
    # 19 bytes a Gaussian before compression, the budget docs/viewer.md states
    with np.load(p) as data:
        per = sum(data[k].nbytes for k in ("means", "sigma", "opacity", "rgb", "labels"))
    assert per == 19 * n


def _rewrite(p, **change):
    with np.load(p) as data:
        arrays = {k: data[k] for k in data.files}
    for k, v in change.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    with open(p, "wb") as fh:
        np.savez(fh, **arrays)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (None, "the map of step 2 is missing"),
        ("text", "not a map snapshot"),
        ({"meta": np.array(json.dumps({"format": "x", "version": 1, "step": 2}))}, "not a raem_jax.map_snapshot file"),
        ({"extra": np.zeros(3)}, "unknown arrays extra"),
        ({"rgb": None}, "missing arrays rgb"),
        ({"sigma": np.zeros(4, np.float32)}, "sigma has shape"),
        ({"mask_means": None}, "mask_radii and mask_means must come together"),
    ],
)  # fmt: skip
def test_a_bad_snapshot_is_named_with_its_problem(tmp_path, change, match):
    g, floor = _map(4, 0)
    snap = snapshots.snapshot_of(2, g, ~np.asarray(g.floor_bool), np.zeros((2, 3)), 0.0, (UniformRadius(), 1.0, np.zeros((1, 3))))
    p = snapshots.write_snapshot(tmp_path, snap)
    if change is None:
        p.unlink()
    elif change == "text":
        p.write_text("not a zip")
    else:
        _rewrite(p, **change)
    with pytest.raises(ValueError, match=match) as e:
        snapshots.read_snapshot(tmp_path, 2)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


def _records(run):
    return [json.loads(line) for line in (run / "steps.jsonl").read_text().splitlines()]


def test_a_run_writes_each_steps_map_and_its_mask(run_pair):
    """The snapshots against the run's own records, its final map.ply and a brute-force mask."""
    for run in run_pair:
        records = _records(run)
        config = load_run_config(run / "config.toml")
        snaps = [snapshots.read_snapshot(run, r["step"]) for r in records]
        assert sorted(p.name for p in (run / "maps").iterdir()) == [f"step_{r['step']:03d}.npz" for r in records]
        for r, s in zip(records, snaps):
            assert s.num_gaussians == r["num_gaussians"] and s.obstacle.sum() == r["obstacle_gaussians"]
            assert not (s.obstacle & s.floor).any()  # floor-born Gaussians are never obstacles under the floor rule
        final = load_ply(run / "map.ply")
        np.testing.assert_allclose(snaps[-1].means, np.asarray(final.means), rtol=0, atol=1e-6)
        np.testing.assert_allclose(snaps[-1].sigma.astype(np.float64), np.asarray(final.sigmas), rtol=1e-3)
        assert snaps[0].mask_radii is None
        for prev, r, s in zip(snaps, records[1:], snaps[1:]):
            # the mask the step selected with: RaEM's radius on the previous map's alpha, its obstacle
            # Gaussians within it (RaEM-FisherRF as the run's command set it up, for an unmasked policy)
            alpha = np.array([float(a) for a in records[r["step"] - 1]["alpha"]])
            b = s.mask_params
            np.testing.assert_allclose(s.mask_radii, b["beta1"] * np.exp(-b["beta2"] * alpha), rtol=1e-6)
            d = np.linalg.norm(prev.means[:, None].astype(np.float64) - s.path[None], axis=-1)
            inside = prev.obstacle & (d <= s.mask_radii[None].astype(np.float64) * (1 + 1e-6)).any(1)
            assert len(s.mask_means) == inside.sum()
            np.testing.assert_allclose(np.sort(s.mask_means, 0), np.sort(prev.means[inside], 0), atol=1e-6)
            assert s.mask_policy == "raem_fisherrf"
            if r["masked_policy"]:  # the policy's own mask, as the run's config records it
                assert len(s.mask_means) == r["mask_size"]
                assert b == config.policy.policy().params


def test_a_shared_stage1_copies_its_snapshots_and_force_removes_them(run_pair, tmp_path):
    fisher, raem = run_pair
    n1 = 1 + sum(r["stage"] == 1 for r in _records(raem))
    for step in range(n1):
        assert (raem / "maps" / f"step_{step:03d}.npz").read_bytes() == (fisher / "maps" / f"step_{step:03d}.npz").read_bytes()
    from raem_jax.experiment import rundir

    copy = tmp_path / "copy"
    shutil.copytree(raem, copy)
    rundir.start(copy, (copy / "config.toml").read_text())  # what --force does first
    assert not (copy / "maps").exists()
