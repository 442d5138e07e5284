"""Shared test references: dense renderers (every pixel against every Gaussian) and small scenes.

Two dense references with the renderer's constants (docs/method.md#rendering), never the code under test:

* :func:`dense_numpy` -- float64 NumPy composite (rgb, depth, silhouette), for forward checks;
* :func:`dense_weights` -- the same composite in JAX as per-pixel compositing weights, so that
  ``jax.grad`` / ``jax.jacfwd`` through it are the references of the custom VJP, the Fisher
  diagonals and the ray entropy (:func:`dense_image`, :func:`dense_render`, :func:`dense_entropy`).
"""

import jax
import jax.numpy as jnp
import numpy as np

from raem_jax.camera import Camera
from raem_jax.gaussians import Gaussians
from raem_jax.rendering import ALPHA_MIN


def dense_numpy(g: Gaussians, cam: Camera, subset=None) -> np.ndarray:
    """Float64 dense composite (H, W, 5: rgb, depth, silhouette) with the renderer's constants.

    ``subset`` (bool (N,)) composites only those Gaussians.
    """
    means = np.asarray(g.means, np.float64)
    w2c = np.asarray(cam.w2c, np.float64)
    fx, fy, cx, cy = (float(np.asarray(x)) for x in (cam.fx, cam.fy, cam.cx, cam.cy))
    pc = means @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2]
    ok = (z > cam.near) & (z < cam.far) & (np.asarray(g.mask) > 0.5)
    o = 1.0 / (1.0 + np.exp(-np.asarray(g.logit_opacities, np.float64)))
    ok &= o > ALPHA_MIN
    if subset is not None:
        ok &= subset
    order = np.argsort(np.where(ok, z, np.inf), kind="stable")
    uu, vv = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    trans = np.ones_like(uu)
    out = np.zeros(uu.shape + (5,))
    alive = np.ones(uu.shape, bool)
    f = 0.5 * (fx + fy)
    rgb = np.asarray(g.rgb, np.float64)
    sig = np.exp(np.asarray(g.log_scales, np.float64))
    for i in order:
        if not ok[i]:
            continue
        u, v, r = fx * pc[i, 0] / z[i] + cx, fy * pc[i, 1] / z[i] + cy, f * sig[i] / z[i]
        a = np.minimum(0.99, o[i] * np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * r * r)))
        hit = alive & (a >= ALPHA_MIN)
        t_next = trans * (1 - a)
        stop = hit & (t_next < 1e-4)
        comp = hit & ~stop
        w = np.where(comp, a * trans, 0.0)
        out += w[..., None] * np.concatenate([rgb[i], [z[i], 1.0]])
        trans = np.where(comp, t_next, trans)
        alive &= ~stop
    return out


def params_of(g: Gaussians):
    return {"means": g.means, "log_scales": g.log_scales, "logit_opacities": g.logit_opacities, "rgb": g.rgb}


def dense_weights(params, cam: Camera, keep=None):
    """Per-pixel compositing weights (H*W, N) and depths (N,) of a dense front-to-back composite.

    Differentiable (the autodiff reference of the custom VJP and of the Fisher diagonals).
    ``params`` holds ``means, log_scales, logit_opacities`` (see :func:`params_of`); ``keep``
    (bool (N,)) composites only those Gaussians (e.g. the active ones).
    """
    means, log_scales, logits = params["means"], params["log_scales"], params["logit_opacities"]
    rot, trans = cam.w2c[:3, :3], cam.w2c[:3, 3]
    pc = means @ rot.T + trans
    z = pc[:, 2]
    valid = (z > cam.near) & (z < cam.far)
    if keep is not None:
        valid = valid & jnp.asarray(keep)
    zs = jnp.where(valid, z, 1.0)
    u = cam.fx * pc[:, 0] / zs + cam.cx
    v = cam.fy * pc[:, 1] / zs + cam.cy
    r = 0.5 * (cam.fx + cam.fy) * jnp.exp(log_scales) / zs
    o = jax.nn.sigmoid(logits)
    order = jnp.argsort(jnp.where(valid, jax.lax.stop_gradient(z), jnp.inf), stable=True)
    yy, xx = np.mgrid[0 : cam.height, 0 : cam.width]
    px = jnp.asarray(xx.reshape(-1) + 0.5)
    py = jnp.asarray(yy.reshape(-1) + 0.5)

    def step(state, i):
        trans_, alive = state
        d2 = (px - u[i]) ** 2 + (py - v[i]) ** 2
        alpha = jnp.minimum(0.99, o[i] * jnp.exp(-d2 / (2.0 * r[i] ** 2)))
        hit = alive & valid[i] & (alpha >= 1.0 / 255.0)
        t_next = trans_ * (1.0 - alpha)
        stop = hit & (t_next < 1e-4)
        comp = hit & ~stop
        w = jnp.where(comp, alpha * trans_, 0.0)
        return (jnp.where(comp, t_next, trans_), alive & ~stop), w

    n_pix = px.shape[0]
    _, w_sorted = jax.lax.scan(step, (jnp.ones(n_pix), jnp.ones(n_pix, bool)), order)
    w = jnp.zeros((means.shape[0], n_pix)).at[order].set(w_sorted)
    return w.T, z


def dense_image(g: Gaussians, cam: Camera):
    """(H, W, 5) rgb, depth, silhouette of the active Gaussians from :func:`dense_weights` (differentiable)."""
    w, z = dense_weights(params_of(g), cam, keep=g.mask > 0.5)
    feats = jnp.concatenate([g.rgb, z[:, None], jnp.ones_like(z)[:, None]], 1)
    return (w @ feats).reshape(cam.height, cam.width, 5)


def dense_render(params, cam: Camera):
    w, z = dense_weights(params, cam)
    rgb = (w @ params["rgb"]).reshape(cam.height, cam.width, 3)
    depth = (w @ z).reshape(cam.height, cam.width)
    return rgb, depth


def dense_entropy(g, cam, keep):
    """Per-pixel entropy of the kept Gaussians' normalized weights, from the dense reference weights."""
    w, _ = dense_weights(params_of(g), cam)
    w = np.asarray(w) * np.asarray(keep, float)[None]
    s = w.sum(1, keepdims=True)
    p = np.where(s > 0, w / np.where(s > 0, s, 1.0), 0.0)
    h = -np.sum(np.where(p > 0, p * np.log(np.where(p > 0, p, 1.0)), 0.0), 1)
    return h.reshape(cam.height, cam.width)
