"""The staged risk-aware NBV protocol (docs/method.md#protocol): capture, fit, select, capture again, evaluate.

:func:`run_experiment` runs one :class:`~raem_jax.experiment.config.ExperimentConfig` into a run
directory (:mod:`raem_jax.experiment.rundir`):

- **Step 0**, the initial view: the config's ``initial_views``, or by default a camera above the
  path's first waypoint at ``initial_height`` over the floor (clamped to the camera heights) that
  looks at the path's centroid. Each view is captured (pyrender) and fitted
  (:class:`raem_jax.mapping.Mapper`, ``mapping.iterations`` per view).
- **Stage 1**, ``stage1_views`` steps: ``stage1_candidates`` fresh candidates within
  ``stage1_radius`` of the path; the stage-1 policy (the unmasked member of the policy's family,
  or ``policy.stage1``) picks one; it is captured and fitted.
- **Stage 2**, ``stage2_views`` steps: candidates within ``stage2_radius`` of the explored map's
  center (the mean of the active obstacle Gaussians' centers); the policy under test picks,
  applying its mask. An empty mask falls back to the unmasked score, and the record says so.

Candidates of step k are drawn with ``numpy.random.default_rng([seed, k])`` and the random policy
uses ``jax.random.fold_in(PRNGKey(seed), k)``, so a step's randomness does not depend on the
history and a resumed run draws what an uninterrupted one draws. The mapper is seeded with
``seed``. After every step the map is evaluated (docs/method.md#evaluation): alpha_k and the AV@R-closest Gaussian
per waypoint, the W2 per waypoint against ``N(d_hat_k, sigma_hat^2)``, ``w2_mean``, ``w2_joint``,
the Gaussian count, the size of the RaEM mask with the paper's beta1 = 0.2, beta2 = 1 on the
map the step selected on (``raem_mask_size_paper``, whatever the config's radius), and the
coverage (the fraction of obstacle-surface samples within
``coverage_radius`` of the path seen by at least one captured view: projected inside a view, in
front of it, and within 2 cm + 2 % of its depth there).

Resume: a rerun on the same directory restores the mapper saved after the last finished step and
continues; on the CPU it ends with bitwise the same records and metrics as an uninterrupted run
(wall times aside). On a GPU, XLA's reductions may be ordered differently between runs, so the
last bits of losses and scores may differ, and a near-tie between candidates may then pick another.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..camera import Camera, look_at, stack_cameras
from ..frames import Frame, camera_to_dict, write_frame
from ..gaussians import Gaussians
from ..mapping import Mapper
from ..ply import save_ply
from ..policies import BETA1, BETA2, RaEMFisherRF, policy_mask, policy_mask_radii
from . import plots, rundir, snapshots
from .config import ExperimentConfig, ProtocolConfig, dump_experiment_config, load_run_config, stage1_policy, upgrade_record
from .evaluation import Evaluator
from .records import RunMetrics, SelectionRecord, StepRecord, phase_timer

__all__ = ["Results", "build_scene", "initial_cameras", "run_experiment", "stage1_key"]

#: Progress callback: ``progress(step, total_steps, phase, detail=None)``; phase e.g. "stage 1: score
#: 250 candidates", detail e.g. "iteration 12/60" (frequent updates within a phase).
Progress = Callable[..., None]


@dataclasses.dataclass(frozen=True, eq=False)
class Results:
    """A finished run: its directory, config, metrics (``metrics.json``), step records and final map."""

    out_dir: Path
    config: ExperimentConfig
    metrics: RunMetrics
    steps: tuple[StepRecord, ...]
    gaussians: Gaussians


def build_scene(config: ExperimentConfig):
    """The :class:`raem_jax.scenes.Scene` of ``config.scene`` (procedural by name, or a user mesh with its path)."""
    from ..scenes import by_name, load_scene

    sc = config.scene
    if sc.mesh is None:
        scene = by_name(sc.name)
    else:
        scene = load_scene(sc.mesh, scale=sc.scale, up=sc.up, path_file=sc.path, floor_height=sc.floor_height)
    if len(scene.path) == 0:
        raise ValueError(f"scene {scene.name!r} has no path")
    return scene


def initial_cameras(config: ExperimentConfig, scene) -> list[Camera]:
    """The initial views (docs/method.md#protocol): the config's poses, or the default view above the first waypoint."""
    cap, prot = config.capture, config.protocol
    kw = dict(width=cap.width, height=cap.height, fov_deg=cap.fov_deg)
    if prot.initial_views:
        return [look_at(v[:3], v[3:], (0.0, 0.0, 1.0), **kw) for v in prot.initial_views]
    path = np.asarray(scene.path, float)
    h = float(np.clip(prot.initial_height, *prot.heights))
    eye = np.array([path[0, 0], path[0, 1], scene.floor_height + h])
    return [look_at(eye, path.mean(0), (0.0, 0.0, 1.0), **kw)]


def stage1_key(config: ExperimentConfig) -> str:
    """The part of ``config`` that stage 1 depends on, as TOML: runs with equal keys share stage 1.

    The policy section becomes the stage-1 policy's (only its own table is written) and the
    stage-2 protocol fields are set to neutral values.
    """
    pol = dataclasses.replace(config.policy, name=stage1_policy(config), stage1=None)
    d = ProtocolConfig()
    prot = dataclasses.replace(
        config.protocol, stage2_views=d.stage2_views, stage2_candidates=d.stage2_candidates, stage2_radius=d.stage2_radius,
        stage2_aim=d.stage2_aim,
    )
    return dump_experiment_config(dataclasses.replace(config, policy=pol, protocol=prot))


# --------------------------------------------------------------------------------- the run
class _Run:
    """The state of one run while it steps: scene, renderer, mapper, evaluator, output directory."""

    def __init__(self, config: ExperimentConfig, out: Path, progress: Progress | None):
        self.config, self.out = config, out
        self.progress = progress or (lambda step, total, phase, detail=None: None)
        self.scene = build_scene(config)
        self.pc = config.policy.policy_config(self.scene.floor_height)
        self.total = config.protocol.num_steps
        self.evaluate = Evaluator(config, self.scene, self.pc)
        self.mapper: Mapper | None = None
        self._gt = None
        self.step_mask = None  # the mask M(p) the latest selection used, for its snapshot (snapshots.snapshot_of)

    @property
    def gt(self):
        if self._gt is None:
            from ..groundtruth import RGBDRenderer

            self._gt = RGBDRenderer(self.scene)
        return self._gt

    def close(self):
        if self._gt is not None:
            self._gt.close()
            self._gt = None

    def new_mapper(self) -> Mapper:
        """An empty mapper for this run: seeded with the run's seed; with the floor rule on, it labels
        Gaussians born on the scene's floor (``docs/mapping.md``), which the risk then leaves out."""
        floor = self.scene.floor_height if self.config.policy.floor_rule else None
        return Mapper(self.config.mapping, seed=self.config.seed, floor_height=floor)

    def stage(self, step: int) -> int:
        return 0 if step == 0 else (1 if step <= self.config.protocol.stage1_views else 2)

    def capture(self, camera: Camera) -> Frame:
        rgb, depth = self.gt.render(camera)
        return Frame(rgb, depth, camera)

    def fit(self, frame: Frame, step: int, phase: str):
        """Add ``frame`` to the map; write it into ``frames/`` (its index is its place in the mapper)."""
        index = len(self.mapper.frames)
        n = self.config.mapping.iterations

        def on_iteration(i, loss):
            self.progress(step, self.total, phase, f"iteration {i + 1}/{n}, loss {float(loss):.4g}")

        ms = self.mapper.add_frame(frame, on_iteration=on_iteration)
        write_frame(self.out / "frames", index, frame)
        return ms

    def commit(self, record: StepRecord, *, snapshot: bool = True) -> None:
        """Save the mapper and the map's snapshot after this step, then log the step (the commit point), then drop older states."""
        step = record.step
        if snapshot:
            g = self.mapper.gaussians
            snap = snapshots.snapshot_of(step, g, self.evaluate.obstacles(g), self.scene.path, self.scene.floor_height, self.step_mask)
            snapshots.write_snapshot(self.out, snap)
        self.step_mask = None
        (self.out / rundir.STATE_DIR).mkdir(parents=True, exist_ok=True)
        self.mapper.save(rundir.state_path(self.out, step))
        if step == self.config.protocol.stage1_views:
            shutil.copyfile(rundir.state_path(self.out, step), rundir.state_path(self.out, None))
        rundir.append_step(self.out, record)
        for old in (self.out / rundir.STATE_DIR).glob("step_*.mapper"):
            if old.name != rundir.state_path(self.out, step).name:
                old.unlink()

    def try_candidates(self, cands: Camera, indices, step: int, tried: dict, wall: dict) -> np.ndarray:
        """The oracle's ground truth: capture and fit each candidate on a copy of the map; its mean W2.

        Each fit is what :meth:`fit` would do with that view (the mapper is deterministic), so the
        chosen candidate's copy is kept as the step's result (``tried[i] = (frame, mapper, step, w2)``).
        The time it takes is the step's ``oracle`` phase.
        """
        import copy

        import jax

        out = []
        with phase_timer(wall, "oracle"):
            for n, i in enumerate(indices):
                self.progress(step, self.total, f"oracle: capture and fit candidate {n + 1}/{len(indices)}")
                frame = self.capture(jax.tree.map(lambda x: x[i], cands))
                mapper = copy.deepcopy(self.mapper)
                ms = mapper.add_frame(frame)
                w2 = self.evaluate(mapper.gaussians, mapper.frames).w2_mean
                tried[int(i)] = (frame, mapper, ms, w2)
                out.append(w2)
        return np.asarray(out, np.float64)

    # ------------------------------------------------------------------ steps
    def initial_step(self) -> StepRecord:
        wall = {"capture": 0.0, "fit": 0.0}
        with phase_timer(wall, "total"):
            cams = initial_cameras(self.config, self.scene)
            mapping_steps, poses = [], []
            for cam in cams:
                self.progress(0, self.total, "initial view: capture")
                with phase_timer(wall, "capture"):
                    frame = self.capture(cam)
                phase = f"initial view: fit ({self.config.mapping.iterations} iterations)"
                self.progress(0, self.total, phase)
                with phase_timer(wall, "fit"):
                    mapping_steps.append(self.fit(frame, 0, phase).to_dict())
                poses.append(camera_to_dict(cam))
            with phase_timer(wall, "evaluate"):
                ev = self.evaluate(self.mapper.gaussians, self.mapper.frames)
        return StepRecord(step=0, stage=0, policy=None, chosen_poses=poses, mapping=mapping_steps, evaluation=ev, wall_s=wall)

    def selection_step(self, step: int, h_train=None) -> tuple[StepRecord, object]:
        """One NBV step; returns its record and H_train on the new map (reused by the next step)."""
        wall: dict[str, float] = {}
        with phase_timer(wall, "total"):
            record, h_next = self._selection_step(step, h_train, wall)
        return dataclasses.replace(record, wall_s=wall), h_next

    def _selection_step(self, step: int, h_train, wall: dict) -> tuple[StepRecord, object]:
        import jax

        from ..candidates import sample_candidate_cameras
        from ..fisher import accumulate, uncertainty_image
        from ..policies import GroundTruth, TrainState, select

        cfg, prot, cap = self.config, self.config.protocol, self.config.capture
        stage = self.stage(step)
        name = stage1_policy(cfg) if stage == 1 else cfg.policy.name
        policy = cfg.policy.policy(name)
        g = self.mapper.gaussians

        self.progress(step, self.total, f"stage {stage}: sample candidates")
        with phase_timer(wall, "sample"):
            if stage == 1:
                around, n_cand, radius, aim = "path", prot.stage1_candidates, prot.stage1_radius, prot.stage1_aim
            else:
                obst = np.asarray(self.evaluate.obstacles(g))
                means = np.asarray(g.means, np.float64)[obst]
                around = means.mean(0) if len(means) else np.asarray(self.scene.path, float).mean(0)
                n_cand, radius, aim = prot.stage2_candidates, prot.stage2_radius, prot.stage2_aim
            cands = sample_candidate_cameras(
                self.scene, n_cand, around=around, radius=radius, heights=prot.heights, clearance=prot.clearance,
                seed=np.random.default_rng([cfg.seed, step]), width=cap.width, height=cap.height, fov_deg=cap.fov_deg,
                aim=aim, pitch_deg=prot.pitch_deg,
            )

        self.progress(step, self.total, f"stage {stage}: score {n_cand} candidates ({name})")
        with phase_timer(wall, "score"):  # the oracle's captures and fits are its own phase, taken out below
            cams = stack_cameras([f.camera for f in self.mapper.frames])
            if h_train is None:
                h_train = accumulate(g, cams, depth_weight=self.pc.depth_weight, chunk=self.pc.chunk)
            key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), step)
            tried: dict[int, tuple] = {}  # the oracle's fits, by candidate index
            picks = tuple(cfg.policy.policy(p) for p in type(policy).uses)
            truth = GroundTruth(self.scene.path, lambda idx: self.try_candidates(cands, idx, step, tried, wall), picks)
            depths = np.stack([f.depth for f in self.mapper.frames])  # the coverage of the risk_eig policies reads them
            state = TrainState(h_train, cams, truth, depths=depths)
            sel = select(policy, g, self.scene.path, cands, state, key, config=self.pc)
            scores = np.asarray(sel.scores, np.float64)
        wall["score"] -= wall.get("oracle", 0.0)

        chosen = jax.tree.map(lambda x: x[sel.index], cands)
        before = np.asarray(uncertainty_image(g, chosen, h_train, lam=self.pc.lam))
        phase = f"stage {stage}: fit ({cfg.mapping.iterations} iterations)"
        if sel.index in tried:  # the oracle captured and fitted it already, on a copy of this map
            frame, self.mapper, ms, _ = tried[sel.index]
            write_frame(self.out / "frames", len(self.mapper.frames) - 1, frame)
            wall["capture"] = wall["fit"] = 0.0
        else:
            self.progress(step, self.total, f"stage {stage}: capture")
            with phase_timer(wall, "capture"):
                frame = self.capture(chosen)
            self.progress(step, self.total, phase)
            with phase_timer(wall, "fit"):
                ms = self.fit(frame, step, phase)

        self.progress(step, self.total, f"stage {stage}: evaluate")
        with phase_timer(wall, "evaluate"):
            g2 = self.mapper.gaussians
            ev = self.evaluate(g2, self.mapper.frames)
            h_next = accumulate(g2, stack_cameras([f.camera for f in self.mapper.frames]), depth_weight=self.pc.depth_weight, chunk=self.pc.chunk)
            after = np.asarray(uncertainty_image(g2, chosen, h_next, lam=self.pc.lam))
        if cfg.evaluation.plots:
            plots.plot_uncertainty(
                self.out / "plots" / "uncertainty" / f"step_{step:03d}.png", before, after, frame.rgb,
                title=f"step {step} (stage {stage}, {name}): the chosen view",
            )
        self.step_mask = self.mask_of(policy if policy.masked else cfg.policy.policy("raem_fisherrf"), g)
        paper = RaEMFisherRF(beta1=BETA1, beta2=BETA2)
        selection = SelectionRecord(
            candidates={
                "around": around if isinstance(around, str) else np.asarray(around, float).tolist(),
                "radius": radius,
                "aim": aim,
                "w2c": np.asarray(cands.w2c, np.float64).tolist(),
            },
            scores=scores.tolist(),
            choice=sel.index,
            masked_policy=policy.masked,
            mask_size=sel.mask_size,
            mask_seen=sel.mask_seen,
            mask_empty=bool(policy.masked and sel.mask_size == 0),
            fallback=sel.fallback,
            oracle_w2={str(i): v[3] for i, v in sorted(tried.items())} if tried else None,
            raem_mask_size_paper=int(np.asarray(policy_mask(paper, g, self.scene.path, self.pc)).sum()),
            uncertainty_sum={"before": float(before.sum()), "after": float(after.sum())},
        )
        record = StepRecord(
            step=step, stage=stage, policy=name, chosen_poses=[camera_to_dict(chosen)], selection=selection,
            mapping=[ms.to_dict()], evaluation=ev, wall_s=wall,
        )  # fmt: skip
        return record, h_next

    def mask_of(self, policy, g: Gaussians):
        """``(policy, radii (K,), centers (M, 3))`` of the mask M(p) of a masked ``policy`` on ``g`` (:func:`policies.policy_mask_radii`)."""
        radii, mask = policy_mask_radii(policy, g, self.scene.path, self.pc)
        return policy, np.asarray(radii, np.float64), np.asarray(g.means, np.float64)[np.asarray(mask)]

    # ------------------------------------------------------------------ stage-1 reuse
    def reuse_stage1(self, source: Path) -> list[StepRecord]:
        """Start from the saved stage 1 of the run in ``source``; returns the copied records."""
        records = [dataclasses.replace(r, reused_from=str(source)) for r in rundir.read_steps(source)[: self.config.protocol.stage1_views + 1]]
        self.mapper = Mapper.restore(rundir.state_path(source, None))
        for i, f in enumerate(self.mapper.frames):
            write_frame(self.out / "frames", i, f)
        plots_src = source / "plots" / "uncertainty"
        for r in records:
            png = plots_src / f"step_{r.step:03d}.png"
            if png.is_file():
                dst = self.out / "plots" / "uncertainty" / png.name
                rundir.atomic_write(dst, lambda tmp, png=png: shutil.copyfile(png, tmp))
        for r in records:  # the source's map snapshots (a source written before them has none)
            snap = snapshots.snapshot_path(source, r.step)
            if snap.is_file():
                rundir.atomic_write(snapshots.snapshot_path(self.out, r.step), lambda tmp, snap=snap: shutil.copyfile(snap, tmp))
        for r in records[:-1]:
            rundir.append_step(self.out, r)
        self.commit(records[-1], snapshot=not snapshots.snapshot_path(self.out, records[-1].step).is_file())
        return records

    # ------------------------------------------------------------------ the end
    def finish(self, records: list[StepRecord], t_run: float) -> Results:
        g = self.mapper.gaussians
        save_ply(self.out / "map.ply", g)
        prot = self.config.protocol
        metrics = RunMetrics.of_run(
            records, scene=self.scene.name, policy=self.config.policy.name, stage1_policy=stage1_policy(self.config),
            seed=self.config.seed, views=len(self.mapper.frames), d_hat=np.asarray(self.evaluate.d_hat, float).tolist(),
            sigma_hat=self.config.evaluation.sigma_hat, eps=self.pc.eps, stage1_views=prot.stage1_views,
            aim={"stage1": prot.stage1_aim, "stage2": prot.stage2_aim},
        )  # fmt: skip
        if self.config.evaluation.plots:
            with phase_timer(metrics.wall_s, "plots"):
                self._plots(g, records, metrics)
        metrics.wall_s["run"] = time.perf_counter() - t_run  # this invocation (a resumed run counts its own part)
        rundir.atomic_write_text(self.out / rundir.METRICS_FILE, rundir.dumps(metrics.to_dict(), indent=1) + "\n")
        return Results(self.out, self.config, metrics, tuple(records), g)

    def _plots(self, g: Gaussians, records: list[StepRecord], metrics: RunMetrics) -> None:
        title = f"{self.scene.name}, {self.config.policy.name} (stage 1: {metrics.stage1_policy})"
        plots.plot_risk(self.out / "plots" / "risk.png", metrics.alpha, metrics.mu, metrics.d_hat, eps=self.pc.eps, title=title)
        policy = self.config.policy.policy()
        if not policy.masked:
            policy = self.config.policy.policy("raem_fisherrf")
        name = policy.name
        mask = policy_mask(policy, g, self.scene.path, self.pc)
        act = np.asarray(g.active_bool)
        obst = np.asarray(self.evaluate.obstacles(g))
        views = []
        for r in records:
            for pose in r.chosen_poses:
                c2w = np.linalg.inv(np.asarray(pose["w2c"]))
                views.append((c2w[:3, 3], c2w[:3, 2], r.stage))
        plots.plot_environment(
            self.out / "plots" / "environment.png", np.asarray(g.means)[act], obst[act], np.asarray(mask)[act],
            self.scene.path, views, title=f"{title}; mask M(p) of {name} on the final map",
        )
        plots.plot_w2_steps(
            self.out / "plots" / "w2_steps.png", [r.step for r in records], [r.evaluation.w2_mean for r in records],
            [r.stage for r in records], title=title,
        )


def run_experiment(
    config: ExperimentConfig,
    out_dir,
    *,
    force: bool = False,
    stage1_from=None,
    progress: Progress | None = None,
) -> Results:
    """Run the staged protocol of ``config`` into ``out_dir`` (resuming an earlier run there).

    **Arguments:**

    - ``config``: the experiment.
    - ``out_dir``: the run directory. An earlier run of the same config there is resumed
      after its last finished step; a run of another config is an error unless ``force``.
    - ``force``: start afresh on a run directory of another config, or on an earlier run that cannot
      resume (its ``config.toml``, step log or saved mapper state cannot be read).
    - ``stage1_from``: a run directory whose finished stage 1 this run starts from (same
      :func:`stage1_key`); the result equals running stage 1 again.
    - ``progress``: called as ``progress(step, total_steps, phase)`` before each phase, and with
      ``detail=`` within a phase (every mapping iteration).

    **Returns:** :class:`Results`. Raises ``ValueError`` (:class:`~raem_jax.experiment.rundir.RunDirError`,
    :class:`~raem_jax.ConfigError`, scene errors) for bad input, before any work.
    """
    if not isinstance(config, ExperimentConfig):
        raise TypeError(f"run_experiment: expected an ExperimentConfig, got {type(config).__name__}")
    t_run = time.perf_counter()
    out = Path(out_dir)
    if stage1_from is not None:
        stage1_from = Path(stage1_from)
        if not (stage1_from / rundir.CONFIG_FILE).is_file():
            raise rundir.RunDirError(f"stage1_from {stage1_from}: not a run directory (no {rundir.CONFIG_FILE})")
        if stage1_from.resolve() == out.resolve():
            raise rundir.RunDirError("stage1_from: the source must be another run directory")
        source_config = load_run_config(stage1_from / rundir.CONFIG_FILE)
        if stage1_key(source_config) != stage1_key(config):
            raise rundir.RunDirError(
                f"stage1_from {stage1_from}: its stage 1 differs from this config's "
                "(scene, capture, protocol, mapping, stage-1 policy or seed)"
            )
        if not rundir.stage1_finished(stage1_from, config.protocol.stage1_views):
            raise rundir.RunDirError(f"stage1_from {stage1_from}: the run has not finished stage 1")
    for what, f in (("mesh", config.scene.mesh), ("path", config.scene.path)):
        if f is not None and not Path(f).is_file():
            raise ValueError(f"scene.{what}: file not found: {f}")

    def restore(step: int) -> Mapper:
        """The mapper saved after ``step``; a RunDirError naming the file when it is missing or unreadable."""
        import zipfile

        from ..mapping import MappingError

        state = rundir.state_path(out, step)
        if not state.is_file():
            raise rundir.RunDirError(f"{state}: the saved mapper state of step {step} is missing; {rundir.FORCE_HINT}")
        try:
            return Mapper.restore(state)
        except (MappingError, EOFError, OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
            reason = (str(e) or type(e).__name__).splitlines()[0]
            raise rundir.RunDirError(f"{state}: the saved mapper state of step {step} cannot be read ({reason}); {rundir.FORCE_HINT}") from None

    # Nothing is written before the run directory, its saved state and the scene are known good.
    text = dump_experiment_config(config)
    upgrade_record(out, config)
    resume = rundir.inspect(out, text, force=force)
    records, mapper = [], None
    if resume:
        try:
            records = rundir.read_steps(out)
            if records:
                mapper = restore(len(records) - 1)
        except rundir.RunDirError:
            if not force:
                raise
            resume, records = False, []  # force: an earlier run that cannot resume starts afresh
    run = _Run(config, out, progress)  # builds the scene: an unknown or unreadable one fails here
    try:
        if not resume:
            rundir.start(out, text)
        if records:
            run.mapper = mapper
        elif stage1_from is not None:
            records = run.reuse_stage1(stage1_from)
        else:
            run.mapper = run.new_mapper()
            record = run.initial_step()
            run.commit(record)
            records = [record]
        h_train = None
        for step in range(len(records), run.total):
            record, h_train = run.selection_step(step, h_train)
            run.commit(record)
            records.append(record)
        run.progress(run.total, run.total, "metrics and plots")
        return run.finish(records, t_run)
    finally:
        run.close()
