"""Fisher diagonal and EIG scoring benchmark (issue 5): N = 5e4 synthetic volume and the 4e5 surface map, 256 x 256, float32.

    .venv/bin/python benchmarks/bench_fisher.py [--n 50000] [--candidates 250] [--chunks 1,2,4,8]
        [--scales 0.5,0.25] [--repeats 3] [--score-repeats 2] [--surface-n 400000] [--surface-candidates 250]
        [--risk-eig | --no-risk-eig]

Reports one view's diagonal as a ratio to one forward render in the same run, the time to score
the candidates after compilation for each chunk size, peak RSS, and the Spearman rank correlation
of lower-resolution scores with full-resolution ones; then, for the realistic surface map of the
renderer benchmark (``--surface-n 0`` skips it), the diagonal's ratio and the time to score
candidate poses sampled inside the room (the protocol's sampler). With ``--risk-eig`` (the
default) it also times this project's ``risk_eig`` policy on the same candidates, alternated with
FisherRF's score in the same process: each term alone and both together, as ratios to FisherRF
(the target is 1.5x), for a 20-waypoint path through the volume and the identity view captured.
"""

from __future__ import annotations

import argparse
import math
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import spearmanr

from common import surface_map, synthetic_volume  # the renderer benchmark's scenes (benchmarks/ is on sys.path)
from raem_jax import fisher, policies
from raem_jax.camera import Camera, look_at, stack_cameras
from raem_jax.candidates import sample_candidate_cameras
from raem_jax.rendering import pair_capacity, render
from raem_jax.scenes import procedural


def candidates(k: int, seed: int = 1) -> list[Camera]:
    """Cameras around the origin looking into the volume from varied positions and directions."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(k):
        eye = rng.uniform([-0.8, -0.8, -0.5], [0.8, 0.8, 0.8])
        target = np.array([rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2), 3.5])
        out.append(look_at(eye, target, (0.0, -1.0, 0.0), width=256, height=256, fov_deg=90.0))
    return out


def best_time(fn, repeats: int) -> tuple[float, float]:
    """(first call incl. compilation, best of ``repeats`` later calls; inf if none), seconds."""
    t = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t
    times = [math.inf]
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return first, min(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50_000)
    ap.add_argument("--candidates", type=int, default=250)
    ap.add_argument("--chunks", default="1,4")
    ap.add_argument("--scales", default="0.5,0.25")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--score-repeats", type=int, default=2, help="timed runs of each 250-candidate scoring (best kept)")
    ap.add_argument("--surface-n", type=int, default=400_000, help="Gaussians of the surface map (0: skip it)")
    ap.add_argument("--surface-candidates", type=int, default=250)
    ap.add_argument("--risk-eig", action=argparse.BooleanOptionalAction, default=True, help="time risk_eig against FisherRF")
    args = ap.parse_args()

    g = synthetic_volume(args.n)
    cam = Camera(128.0, 128.0, 128.0, 128.0, 256, 256, np.eye(4, dtype=np.float32))
    cam = fisher.canonical_camera(cam, jnp.float32)
    cap = pair_capacity(g, cam)
    print(f"N = {args.n}, 256 x 256, float32, {jax.devices()[0].platform}, pair capacity {cap}")

    diagonal_ratio(g, cam, args.repeats)

    cands = stack_cameras(candidates(args.candidates))
    h_train = fisher.accumulate(g, [cam], chunk=1)
    cap_all = pair_capacity(g, cands)
    print(f"{args.candidates} candidates, pair capacity {cap_all}")
    full = None
    for chunk in [int(c) for c in args.chunks.split(",")]:
        score = lambda: fisher.eig_scores(g, cands, h_train, chunk=chunk, pair_capacity=cap_all)  # noqa: E731
        first, best = best_time(score, args.score_repeats)
        full = np.asarray(score())
        print(f"score {args.candidates} candidates, chunk {chunk}: {best:7.2f} s   (first call incl. compile {first:.1f} s)")
    if args.risk_eig:
        risk_eig_ratio(g, cam, cands, h_train, cap_all, int(args.chunks.split(",")[-1]), args.score_repeats)
    for scale in [float(s) for s in args.scales.split(",") if s]:
        small = cands.scaled(scale)
        cap_s = pair_capacity(g, small)
        chunk = int(args.chunks.split(",")[-1])
        score = lambda: fisher.eig_scores(g, small, h_train, chunk=chunk, pair_capacity=cap_s)  # noqa: E731
        first, best = best_time(score, args.score_repeats)
        rho = spearmanr(full, np.asarray(score())).statistic
        top = int(np.argmax(full)) == int(np.argmax(np.asarray(score())))
        print(
            f"scale {scale:4.2f} ({small.width} x {small.height}): {best:7.2f} s   Spearman rho {rho:.4f}   "
            f"same best view: {top}"
        )
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    if args.surface_n:
        surface(args)


def diagonal_ratio(g, cam, repeats: int) -> None:
    """One view's diagonal against one forward render of the same view, timed alternately (best of each)."""
    cap = pair_capacity(g, cam)
    fwd = lambda: render(g, cam, pair_capacity=cap).rgb  # noqa: E731
    diag = lambda: fisher.view_fisher_diagonal(g, cam, pair_capacity=cap).means  # noqa: E731
    (r_first, r_best), (f_first, f_best) = best_time(fwd, 0), best_time(diag, 0)
    for _ in range(repeats):  # alternating, so that the machine's speed drifts alike for both
        r_best, f_best = min(r_best, best_time(fwd, 1)[1]), min(f_best, best_time(diag, 1)[1])
    print(f"forward render      : {r_best * 1e3:8.1f} ms   (first call {r_first:.1f} s)")
    print(f"view Fisher diagonal: {f_best * 1e3:8.1f} ms   (first call {f_first:.1f} s)   ratio {f_best / r_best:.2f}x")


def risk_eig_ratio(g, cam, cands, h_train, cap, chunk: int, repeats: int) -> None:
    """risk_eig's scoring time on the candidates against FisherRF's, timed alternately (best of each)."""
    path = np.linspace([-1.0, -0.5, 3.0], [1.0, 0.5, 4.0], 20)
    out = render(g, cam, pair_capacity=pair_capacity(g, cam))
    depth = np.where(out.silhouette >= 0.5, out.depth / np.maximum(out.silhouette, 1e-6), 0.0)[None]  # the captured view
    state = policies.TrainState(h_train, stack_cameras([cam]), depths=np.asarray(depth), path=path)
    config = policies.PolicyConfig(chunk=chunk)
    fisherrf = lambda: fisher.eig_scores(g, cands, h_train, chunk=chunk, pair_capacity=cap)  # noqa: E731
    pol = policies.RiskEIG()
    timed = {
        "risk_eig variance term": lambda: pol.variance_term(g, cands, state, config),
        "risk_eig coverage term": lambda: pol.coverage_term(g, cands, state, config),
        "risk_eig (both terms)": lambda: pol.score(g, cands, state, None, None, config),
    }
    best = {"fisherrf": best_time(fisherrf, 0)[0]}
    first = {k: best_time(f, 0)[0] for k, f in timed.items()}
    best.update({k: math.inf for k in timed})
    for _ in range(max(1, repeats)):
        best["fisherrf"] = min(best["fisherrf"], best_time(fisherrf, 1)[1])
        for k, f in timed.items():
            best[k] = min(best[k], best_time(f, 1)[1])
    sens = pol.sensitivity(g, path, config)
    kept = int(np.sum(np.any(np.asarray(fisher.pack_parameters(sens)) > 0, -1)))
    print(f"risk_eig on the same {cands.batch_shape[0]} candidates, chunk {chunk} ({kept} Gaussians with a sensitivity > 0):")
    print(f"  fisherrf (eig_scores)        : {best['fisherrf']:7.2f} s")
    for k in timed:
        print(f"  {k:29s}: {best[k]:7.2f} s   ratio {best[k] / best['fisherrf']:.2f}x   (first call incl. compile {first[k]:.1f} s)")


def surface(args) -> None:
    """The realistic surface map: the diagonal's ratio and scoring candidate poses inside the room."""
    g, cam = surface_map(args.surface_n)
    cam = fisher.canonical_camera(cam, jnp.float32)
    print(f"surface map, N = {g.capacity}, 256 x 256, float32")
    diagonal_ratio(g, cam, args.repeats)
    cands = sample_candidate_cameras(procedural("default"), args.surface_candidates, seed=1, aim="anchor")
    cands = fisher.canonical_camera(cands, jnp.float32)
    h_train = fisher.accumulate(g, [cam], chunk=1)
    cap_all = pair_capacity(g, cands)
    chunk = int(args.chunks.split(",")[-1])
    score = lambda: fisher.eig_scores(g, cands, h_train, chunk=chunk, pair_capacity=cap_all)  # noqa: E731
    first, best = best_time(score, args.score_repeats)
    print(
        f"score {args.surface_candidates} candidates in the room, chunk {chunk}: {best:7.2f} s   "
        f"(first call incl. compile {first:.1f} s; pair capacity {cap_all})"
    )
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
