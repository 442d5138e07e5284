"""Run records (steps.jsonl, metrics.json): one reader, one writer, the committed files read and written back unchanged."""

import json
import time
from pathlib import Path

import pytest

from raem_jax.experiment import rundir
from raem_jax.experiment.records import Evaluation, RunMetrics, SelectionRecord, StepRecord, phase_timer
from raem_jax.policies import UNSEEN_MASK

ROOT = Path(__file__).resolve().parents[1]
#: Run directories committed by earlier sweeps (written by the code before the typed records).
COMMITTED = sorted(p.parent for p in (ROOT / "results").glob("*/*/metrics.json"))


def _same(written: dict, read: dict) -> None:
    """``written`` holds ``read``'s keys in its order with its values; a key older records lack is None."""
    assert [k for k in written if k in read] == list(read)
    assert rundir.dumps({k: written[k] for k in read}) == rundir.dumps(read)  # the writer spells -inf "-inf"
    assert all(written[k] is None for k in set(written) - set(read))


@pytest.mark.parametrize("run", COMMITTED[:: max(1, len(COMMITTED) // 12)], ids=lambda p: f"{p.parent.name}/{p.name}")
def test_committed_records_read_and_write_back_unchanged(run):
    lines = (run / "steps.jsonl").read_text().splitlines() if (run / "steps.jsonl").is_file() else []  # summaries only: no log
    for line in lines:
        d = json.loads(line)
        rec = StepRecord.from_dict(d)
        _same(rec.to_dict(), d)
        assert (rec.selection is None) == (rec.stage == 0) and rec.evaluation.w2_mean == d["w2_mean"]
    text = (run / "metrics.json").read_text()
    m = rundir.read_metrics(run)
    d = json.loads(text)
    _same(m.to_dict(), d)
    if set(d) == set(m.to_dict()):  # a file of today's keys: written back byte for byte
        assert rundir.dumps(m.to_dict(), indent=1) + "\n" == text
    steps = rundir.read_steps(run)
    assert not lines or (m.w2_mean_per_step == [s.evaluation.w2_mean for s in steps] and m.steps == len(steps))


def test_metrics_of_a_run_by_hand():
    ev = [Evaluation(alpha=[0.1], closest=[3], mu=[0.2], sigma=[0.01], w2=[w], w2_mean=w, w2_joint=2 * w, num_gaussians=9)
          for w in (0.3, 0.2, 0.1)]  # fmt: skip
    sel = [SelectionRecord(candidates={}, scores=[1.0], choice=0, mask_size=4, mask_empty=False, fallback=None, mask_seen=2),
           SelectionRecord(candidates={}, scores=[1.0], choice=0, mask_size=0, mask_empty=True, fallback=UNSEEN_MASK)]  # fmt: skip
    recs = [StepRecord(step=k, stage=k, policy=None if k == 0 else "p", chosen_poses=[], selection=None if k == 0 else sel[k - 1],
                       mapping=[], evaluation=ev[k], wall_s={"total": 1.0, "fit": 0.5}) for k in range(3)]  # fmt: skip
    m = RunMetrics.of_run(recs, scene="s", policy="p", stage1_policy="q", seed=1, views=3, d_hat=[0.1], sigma_hat=1e-3,
                          eps=0.1, stage1_views=1, aim={"stage1": "random", "stage2": "anchor"})  # fmt: skip
    assert (m.w2_mean, m.w2_joint, m.w2_mean_per_step, m.w2_mean_after_stage1) == (0.1, 0.2, [0.3, 0.2, 0.1], 0.2)
    assert (m.mask_sizes_stage2, m.mask_seen_stage2, m.mask_empty_steps, m.mask_unseen_steps, m.fallback_steps) == ([0], [None], [2], [2], [2])
    assert m.wall_s["steps"] == 3.0 and m.wall_s["fit"] == 1.5 and m.wall_s["oracle"] == 0.0
    assert RunMetrics.from_dict(json.loads(json.dumps(m.to_dict()))) == m


@pytest.mark.parametrize("cls, d, match", [
    (StepRecord, {"step": 0, "stage": 0, "w2_mean": 0.1, "colour": 1}, "step record: unknown key 'colour'"),
    (RunMetrics, {"scene": "s", "w2_men": 0.1}, "metrics: unknown key 'w2_men'"),
])  # fmt: skip
def test_unknown_keys_are_named(cls, d, match):
    with pytest.raises(ValueError, match=match):
        cls.from_dict(d)


def test_a_corrupt_metrics_file_is_named(tmp_path):
    (tmp_path / "metrics.json").write_text('{"scene": "s", "bogus": 1}')
    with pytest.raises(rundir.RunDirError, match="metrics.json: cannot be read .*'bogus'"):
        rundir.read_metrics(tmp_path)


def test_phase_timer_adds_up():
    wall = {}
    for _ in range(2):
        with phase_timer(wall, "fit"):
            time.sleep(0.01)
    with pytest.raises(RuntimeError), phase_timer(wall, "score"):  # an error still records the time
        raise RuntimeError
    assert wall["fit"] >= 0.02 and "score" in wall


def test_a_step_log_missing_a_key_is_named(tmp_path):
    (tmp_path / "steps.jsonl").write_text(json.dumps({"step": 0, "stage": 0, "chosen_poses": [], "mapping": [], "wall_s": {}}) + "\n")
    assert rundir.finished_steps(tmp_path) == 1  # the log's length needs no record read
    with pytest.raises(rundir.RunDirError, match="steps.jsonl: evaluation: missing keys 'alpha'.*force=True"):
        rundir.read_steps(tmp_path)


@pytest.mark.parametrize("steps, state, done", [(3, True, True), (4, True, True), (2, True, False), (3, False, False), (0, False, False)])
def test_stage1_finished_needs_the_state_and_every_stage1_step(tmp_path, steps, state, done):
    # stage 1 of 2 views is 3 steps (the initial view, then 2); its state file is the stage-1 mapper
    (tmp_path / "steps.jsonl").write_text("".join(json.dumps({"step": k}) + "\n" for k in range(steps)))
    if state:
        rundir.state_path(tmp_path, None).parent.mkdir()
        rundir.state_path(tmp_path, None).write_bytes(b"")
    assert rundir.stage1_finished(tmp_path, 2) is done
