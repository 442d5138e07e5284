"""Renderer benchmark (issue 3): synthetic worst-case volume and a realistic surface map, 256 x 256.

    .venv/bin/python benchmarks/bench_render.py                     # the full table
    .venv/bin/python benchmarks/bench_render.py --sizes 10000 --no-surface
    .venv/bin/python benchmarks/bench_render.py --peer-jax-gs PATH --peer-splax PATH

Each case runs in its own process (so peak RSS is that case's): forward time, forward + backward
of the mapping loss (L1 rgb + 0.5 L1 depth against a fixed target), first-call (compile) time,
the fraction of 16 x 16 tiles truncated, and for capped renders the mean absolute rgb error
against the complete render. Peers are timed on the same scene when a checkout path is given.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def run_case(kind: str, n: int, cap: int | None, repeats: int) -> dict:
    sys.path.insert(0, HERE)
    import jax
    import jax.numpy as jnp

    from common import benchmark_camera, best_time, peak_rss_mb, surface_map, synthetic_volume, timed_first_call
    from raem_jax import pair_capacity, render

    if kind == "surface":
        g, cam = surface_map(n)
    else:
        g, cam = synthetic_volume(n), benchmark_camera()
    pairs = pair_capacity(g, cam)
    fwd = jax.jit(lambda g: render(g, cam, tile_capacity=cap, pair_capacity=pairs))
    complete = jax.jit(lambda g: render(g, cam, pair_capacity=pairs))
    target = complete(g)
    target_rgb, target_depth = jax.lax.stop_gradient(target.rgb) * 0.9, jax.lax.stop_gradient(target.depth) * 1.1

    def loss(g):
        out = render(g, cam, tile_capacity=cap, pair_capacity=pairs)
        return jnp.sum(jnp.abs(out.rgb - target_rgb)) + 0.5 * jnp.sum(jnp.abs(out.depth - target_depth))

    grad = jax.jit(jax.value_and_grad(loss))
    compile_s, out = timed_first_call(fwd, g)
    grad_compile_s, _ = timed_first_call(grad, g)
    n_tiles = (cam.width // 16) * (cam.height // 16)
    return {
        "case": kind,
        "n": n,
        "cap": cap,
        "fwd_ms": 1e3 * best_time(fwd, g, repeats=repeats),
        "fwdbwd_ms": 1e3 * best_time(grad, g, repeats=max(2, repeats // 2)),
        "compile_s": compile_s,
        "grad_compile_s": grad_compile_s,
        "overflow": int(out.overflow) / n_tiles,
        "rgb_err": float(jnp.mean(jnp.abs(out.rgb - target.rgb))),
        "rss_mb": peak_rss_mb(),
    }


def run_peer(name: str, path: str, n: int, repeats: int) -> dict:
    sys.path.insert(0, HERE)
    import jax.numpy as jnp

    from common import benchmark_camera, best_time, peak_rss_mb, synthetic_volume, timed_first_call
    from peers import load_peer
    from raem_jax import render

    g, cam = synthetic_volume(n), benchmark_camera()
    peer = load_peer(name, path)
    compile_s, rgb = timed_first_call(peer, g, cam)
    ours = render(g, cam).rgb
    return {
        "case": f"peer {name}",
        "n": n,
        "cap": "its own" if name == "splax" else "complete",
        "fwd_ms": 1e3 * best_time(peer, g, cam, repeats=repeats),
        "fwdbwd_ms": float("nan"),
        "compile_s": compile_s,
        "grad_compile_s": float("nan"),
        "overflow": float("nan"),
        "rgb_err": float(jnp.mean(jnp.abs(jnp.asarray(rgb) - ours))),
        "rss_mb": peak_rss_mb(),
    }


def subprocess_case(args: list[str]) -> dict:
    out = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"case {args} failed:\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="*", default=[10_000, 50_000, 200_000])
    p.add_argument("--cap", type=int, default=256, help="tile capacity of the capped renders")
    p.add_argument("--surface-n", type=int, default=400_000)
    p.add_argument("--no-surface", action="store_true")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--peer-jax-gs", metavar="PATH")
    p.add_argument("--peer-splax", metavar="PATH")
    p.add_argument("--peer-n", type=int, default=50_000)
    p.add_argument("--one", nargs=3, metavar=("KIND", "N", "CAP"), help=argparse.SUPPRESS)
    p.add_argument("--one-peer", nargs=3, metavar=("NAME", "PATH", "N"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.one:
        kind, n, cap = a.one
        print(json.dumps(run_case(kind, int(n), None if cap == "none" else int(cap), a.repeats)))
        return
    if a.one_peer:
        name, path, n = a.one_peer
        print(json.dumps(run_peer(name, path, int(n), a.repeats)))
        return

    sys.path.insert(0, HERE)
    from common import machine

    rows = []
    for n in a.sizes:
        for cap in (str(a.cap), "none"):
            rows.append(subprocess_case(["--one", "synthetic", str(n), cap, "--repeats", str(a.repeats)]))
            print(f"# done synthetic n={n} cap={cap}", file=sys.stderr)
    if not a.no_surface:
        rows.append(subprocess_case(["--one", "surface", str(a.surface_n), "none", "--repeats", str(a.repeats)]))
    for name, path in (("jax-gs", a.peer_jax_gs), ("splax", a.peer_splax)):
        if path:
            rows.append(subprocess_case(["--one-peer", name, path, str(a.peer_n), "--repeats", str(a.repeats)]))

    print(f"machine: {machine()}")
    print("| scene | N | tile cap | forward (ms) | fwd+bwd (ms) | compile fwd / grad (s) | tiles truncated | mean abs rgb err vs complete | peak RSS (MB) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        cap = "complete" if r["cap"] is None else str(r["cap"])
        nan = lambda x, fmt: "-" if x != x else format(x, fmt)  # noqa: E731
        print(
            f"| {r['case']} | {r['n']:,} | {cap} | {r['fwd_ms']:.1f} | {nan(r['fwdbwd_ms'], '.1f')} | "
            f"{r['compile_s']:.1f} / {nan(r['grad_compile_s'], '.1f')} | {nan(100 * r['overflow'], '.1f')} % | "
            f"{r['rgb_err']:.2e} | {r['rss_mb']:.0f} |"
        )


if __name__ == "__main__":
    main()
