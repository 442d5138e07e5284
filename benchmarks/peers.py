"""Adapters that time two public pure-JAX Gaussian splatting renderers on our scenes.

The peers' code is never vendored: the user clones them and passes the checkout path, which is put
on ``sys.path`` at run time. ``load_peer(name, path)`` returns ``render(gaussians, camera) -> rgb``
(``(H, W, 3)``, jit-compiled) that converts our isotropic (or anisotropic) ``raem_jax.Gaussians``
and OpenCV ``raem_jax.Camera`` to the peer's types.

Peers (their extra packages, from PyPI, are in brackets):

- ``jax-gs`` (github ``ghif/jax-gs``; path = the repo root holding ``jax_gs/``) [chex]:
  ``jax_gs.renderer.renderer.render``. Complete 16 x 16-tile rasterizer (up to 4096 splats per
  tile), EWA covariance ``J W Sigma W^T J^T + 0.3 I`` (0.3 px^2 low-pass), bounding radius
  ``3 sqrt(lambda_max)``, ``alpha = min(0.99, o g)`` cut where the exponent is below -10 (no 1/255
  skip), stops a pixel once ``T <= 1e-4`` (after compositing the splat that crosses it), depth
  keys quantized to 13 bits (ties inside 1/16 of an octave, e.g. 12.5 cm at 2-4 m, keep index
  order), culls ``z <= 0.01`` only, black background. Scales are log-scales, opacities logits
  ``(N, 1)``, colors SH (DC only here: ``rgb = 0.5 + C0 f_dc``, clipped to [0, 1]); same pixel
  convention as ours (centers at +0.5, ``u = fx x / z + cx``).
- ``splax`` (github ``chungmin99/splax``; path = the repo root holding ``src/splax/``)
  [jax-dataclasses, jaxlie]: ``Camera.project`` then ``rasterize``. 40 x 40 tiles keep only the
  first ``max_intersects`` = 100 splats (front to back) whose 3-sigma box touches the tile: an
  incomplete render at any real density. EWA covariance without low-pass but 2D eigenvalues
  clipped to >= 0.1 px^2, no 0.99 cap, no 1/255 skip, no transmittance stop, culls ``z <= 0``,
  black background, per-tile clip to [0, 1]. Its camera ``pose`` is camera-to-world, colors and
  opacities are stored as logits, scales as logs. Its projection puts the center at
  ``fx x / z + cx + 0.5`` and evaluates pixel ``j`` at ``j`` (not ``j + 0.5``), so the adapter
  passes ``cx - 1, cy - 1`` to land splats where ours are.

Our ``near``/``far`` culling and inactive slots are honored: jax-gs through its ``mask``; splax by
sending those splats behind the camera (``depth <= 0`` is not rendered there).

Self-check (a small convention scene, then the synthetic benchmark volume)::

    .venv/bin/python benchmarks/peers.py --peer-jax-gs PATH --peer-splax PATH [--n 50000 10000]
"""

from __future__ import annotations

import argparse
import functools
import importlib
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

SH_C0 = 0.28209479177387814
PEERS = ("jax-gs", "splax")

#: Per peer: (folder put on sys.path, relative to the checkout; top-level package; its packages).
_LAYOUT = {
    "jax-gs": ((".",), "jax_gs", "chex"),
    "splax": (("src", "."), "splax", "jax-dataclasses, jaxlie"),
}


class PeerError(RuntimeError):
    """A peer checkout that is missing, has an unexpected layout, or fails to import."""


def _import_peer(name: str, path: str):
    if name not in _LAYOUT:
        raise ValueError(f"load_peer: unknown peer {name!r}; expected one of {PEERS}")
    if not path:
        raise PeerError(f"peer {name}: no checkout path given")
    root = os.path.abspath(os.path.expanduser(path))
    if not os.path.isdir(root):
        raise PeerError(f"peer {name}: checkout path {root} does not exist or is not a directory")
    subdirs, package, deps = _LAYOUT[name]
    base = next((os.path.join(root, s) for s in subdirs if os.path.isdir(os.path.join(root, s, package))), None)
    if base is None:
        if os.path.basename(root) == package and os.path.isfile(os.path.join(root, "__init__.py")):
            base = os.path.dirname(root)  # the package folder itself was given
        else:
            where = " or ".join(os.path.normpath(os.path.join(root, s, package)) for s in subdirs)
            raise PeerError(f"peer {name}: no package {package!r} under {root} (looked for {where})")
    base = os.path.normpath(base)
    loaded = sys.modules.get(package)
    if loaded is not None:
        loaded_from = os.path.dirname(os.path.dirname(os.path.abspath(getattr(loaded, "__file__", "") or "")))
        if os.path.normpath(loaded_from) != base:
            raise PeerError(f"peer {name}: {package!r} is already imported from {loaded_from}, not {base}")
    if base not in sys.path:
        sys.path.insert(0, base)
    try:
        if name == "jax-gs":
            names = ("jax_gs.renderer.renderer", "jax_gs.core.gaussians", "jax_gs.core.camera")
            mods = [importlib.import_module(m) for m in names]
        else:
            mods = [importlib.import_module("splax"), importlib.import_module("jaxlie")]
    except Exception as e:  # noqa: BLE001 - the peer's own import errors, reported with context
        raise PeerError(
            f"peer {name}: importing {package!r} from {base} failed: {type(e).__name__}: {e} "
            f"(it needs these PyPI packages in this environment: {deps})"
        ) from e
    return mods


def _check_single(camera) -> None:
    if camera.batch_shape:
        raise ValueError(f"peer render: one camera at a time, got a batch {camera.batch_shape}")


def _axes_params(g):
    """Per-axis log-scales (N, 3) and quaternions (N, 4, w first) of our scene."""
    n = g.capacity
    if g.is_anisotropic:
        return g.log_scales_xyz.astype(jnp.float32), g.quats.astype(jnp.float32)
    log_s = jnp.broadcast_to(g.log_scales.astype(jnp.float32)[:, None], (n, 3))
    quats = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32), (n, 4))
    return log_s, quats


def _keep_mask(g, camera):
    """Active slots inside our clip range (near < z < far)."""
    w2c = camera.w2c.astype(jnp.float32)
    z = g.means.astype(jnp.float32) @ w2c[2, :3] + w2c[2, 3]
    return (g.mask > 0.5) & (z > camera.near) & (z < camera.far)


def _jax_gs_renderer(mods, background=None):
    renderer, gmod, cmod = mods
    bg = jnp.zeros(3, jnp.float32) if background is None else jnp.asarray(background, jnp.float32)

    @jax.jit
    def render(g, camera):
        log_s, quats = _axes_params(g)
        f_dc = (g.rgb.astype(jnp.float32) - 0.5) / SH_C0
        peer_g = gmod.Gaussians(
            means=g.means.astype(jnp.float32),
            scales=log_s,  # jax-gs exponentiates
            quaternions=quats,  # (w, x, y, z)
            opacities=g.logit_opacities.astype(jnp.float32)[:, None],  # jax-gs applies the sigmoid
            sh_coeffs=f_dc[:, None, :],  # DC only; sh_degree=0 reads [:, 0]
        )
        peer_cam = cmod.Camera(
            W=camera.width, H=camera.height,
            fx=camera.fx.astype(jnp.float32), fy=camera.fy.astype(jnp.float32),
            cx=camera.cx.astype(jnp.float32), cy=camera.cy.astype(jnp.float32),
            W2C=camera.w2c.astype(jnp.float32), full_proj=jnp.eye(4, dtype=jnp.float32),
        )  # fmt: skip
        image, _ = renderer.render(peer_g, peer_cam, background=bg, mask=_keep_mask(g, camera), sh_degree=0)
        return image

    def call(g, camera):
        _check_single(camera)
        return render(g, camera)

    return call


def _splax_renderer(mods, tile_size: int = 40, max_intersects: int = 100):
    splax, jaxlie = mods

    @jax.jit
    def render(g, camera):
        log_s, quats = _axes_params(g)
        keep = _keep_mask(g, camera)
        w2c = camera.w2c.astype(jnp.float32)
        c2w = jnp.linalg.inv(w2c)
        # Dropped splats go 1 m behind the camera: splax skips depth <= 0.
        behind = c2w[:3, :3] @ jnp.array([0.0, 0.0, -1.0], jnp.float32) + c2w[:3, 3]
        means = jnp.where(keep[:, None], g.means.astype(jnp.float32), behind)
        rgb = jnp.clip(g.rgb.astype(jnp.float32), 1e-6, 1.0 - 1e-6)
        peer_g = splax.Gaussian3D(
            means,
            jaxlie.SO3(quats),  # wxyz
            log_s,  # _scale: log
            jnp.log(rgb) - jnp.log1p(-rgb),  # _colors: logit
            g.logit_opacities.astype(jnp.float32),  # _opacity: logit
        )
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        peer_cam = splax.Camera(
            f32(camera.fx), f32(camera.fy),
            f32(camera.cx) - 1.0, f32(camera.cy) - 1.0,  # splax: center at fx x/z + cx + 0.5, pixel j at j
            f32(camera.near), f32(camera.far),
            camera.width, camera.height,
            jaxlie.SE3.from_matrix(c2w),  # splax's pose is camera-to-world
        )  # fmt: skip
        g2d, depth = peer_cam.project(peer_g)
        return splax.rasterize(
            g2d, depth, img_height=camera.height, img_width=camera.width,
            tile_size=tile_size, max_intersects=max_intersects,
        )  # fmt: skip

    def call(g, camera):
        _check_single(camera)
        return render(g, camera)

    return call


def load_peer(name: str, path: str, **options):
    """``render(gaussians, camera) -> rgb (H, W, 3)`` of peer ``name`` imported from checkout ``path``.

    ``name`` is ``"jax-gs"`` (option ``background``) or ``"splax"`` (options ``tile_size=40``,
    ``max_intersects=100``, its defaults). Raises :class:`PeerError` naming the problem when the
    path is missing, has no peer package, or its import fails (e.g. a missing dependency).
    """
    mods = _import_peer(name, path)
    if name == "jax-gs":
        return _jax_gs_renderer(mods, **options)
    return _splax_renderer(mods, **options)


# ---------------------------------------------------------------------------------------- self-check
def _convention_scene():
    """A tilted off-center camera and five big Gaussians at known camera-frame positions."""
    from raem_jax import Camera, Gaussians

    ang = np.deg2rad(25.0)
    rot = np.array([[np.cos(ang), 0.0, np.sin(ang)], [0.0, 1.0, 0.0], [-np.sin(ang), 0.0, np.cos(ang)]])
    rot = rot @ np.array([[1.0, 0.0, 0.0], [0.0, np.cos(0.3), -np.sin(0.3)], [0.0, np.sin(0.3), np.cos(0.3)]])
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = rot, [0.3, -0.2, 0.5]
    cam = Camera(100.0, 110.0, 70.0, 65.0, 160, 120, w2c)
    p_cam = np.array([[0.0, 0.0, 3.0], [0.8, 0.0, 3.0], [0.0, -0.6, 3.0], [-0.9, 0.5, 4.0], [0.4, 0.3, 2.5]])
    means = (p_cam - w2c[:3, 3]) @ rot  # x_world = R^T (x_cam - t)
    sig = np.array([0.08, 0.06, 0.07, 0.1, 0.05])
    rgb = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1]], float)
    g = Gaussians.create(means, sig, 0.9, rgb, dtype=jnp.float32)
    uv = np.c_[100.0 * p_cam[:, 0] / p_cam[:, 2] + 70.0, 110.0 * p_cam[:, 1] / p_cam[:, 2] + 65.0]
    return g, cam, uv


def _centroid(img):
    """Intensity-weighted center of an image in our pixel coordinates (pixel j spans [j, j + 1])."""
    w = np.asarray(img, float).sum(-1)
    ys, xs = np.mgrid[0 : w.shape[0], 0 : w.shape[1]] + 0.5
    return np.array([(w * xs).sum(), (w * ys).sum()]) / max(w.sum(), 1e-12)


def _convention_check(renderers) -> None:
    g, cam, uv = _convention_scene()
    print("convention check: 160 x 120, fx=100 fy=110 cx=70 cy=65, tilted pose, 5 Gaussians (sigma 5-10 cm, o=0.9)")
    print("  centroid error of each blob rendered alone vs its projection (px), and mean |rgb - ours| of all five")
    imgs = {}
    for name, fn in renderers.items():
        errs = []
        for i in range(g.capacity):
            one = g._select(np.array([i]))
            errs.append(np.abs(_centroid(fn(one, cam)) - uv[i]).max())
        imgs[name] = np.asarray(fn(g, cam))
        diff = np.mean(np.abs(imgs[name] - imgs["ours"])) if name != "ours" else 0.0
        print(f"  {name:7s} max centroid error {max(errs):.3f} px   mean |rgb - ours| {diff:.4f}")


def _bench(renderers, n: int, repeats: int) -> None:
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from common import benchmark_camera, best_time, machine, synthetic_volume, timed_first_call
    from raem_jax import pair_capacity

    g, cam = synthetic_volume(n), benchmark_camera()
    print(f"\nsynthetic volume N = {n}, 256 x 256 ({machine()})")
    print(f"  {'renderer':8s} {'compile s':>9s} {'forward s':>9s} {'mean|rgb-ours|':>14s} {'mean rgb':>8s}")
    ref = None
    for name, fn in renderers.items():
        if name == "ours":  # the pair capacity is computed once per scene, outside the timing
            fn = _ours(pair_capacity(g, cam))
        compile_s, out = timed_first_call(fn, g, cam)
        fwd = best_time(fn, g, cam, repeats=repeats)
        out = np.asarray(out)
        if ref is None:
            ref = out
        print(f"  {name:8s} {compile_s:9.2f} {fwd:9.3f} {np.mean(np.abs(out - ref)):14.4f} {out.mean():8.4f}")


def _ours(pairs: int | None = None):
    """Our complete render's rgb; ``pairs`` fixes the pair capacity (else computed at each call)."""
    from raem_jax import pair_capacity, render

    @functools.lru_cache(maxsize=8)
    def compiled(pairs):
        return jax.jit(lambda g, cam: render(g, cam, pair_capacity=pairs).rgb)

    return lambda g, cam: compiled(pairs or pair_capacity(g, cam))(g, cam)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--peer-jax-gs", metavar="PATH", help="checkout of ghif/jax-gs")
    ap.add_argument("--peer-splax", metavar="PATH", help="checkout of chungmin99/splax")
    ap.add_argument("--n", type=int, nargs="+", default=[50_000], help="scene sizes (default 50000)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    renderers = {"ours": _ours()}
    for name, path in (("jax-gs", args.peer_jax_gs), ("splax", args.peer_splax)):
        if path:
            renderers[name] = load_peer(name, path)
    if len(renderers) == 1:
        print("no peer path given: timing ours only", file=sys.stderr)
    _convention_check(renderers)
    for n in args.n:
        _bench(renderers, n, args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
