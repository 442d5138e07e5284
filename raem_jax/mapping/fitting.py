"""Fitting the Gaussians to a window of RGB-D views with optimistix (SPEC 5).

The loss of one iteration over the views ``V`` of its keyframe window is

    L(g) = sum_{v in V} [ sum_pixels |rgb_v(g) - rgb_v| + gamma sum_{valid pixels} |depth_v(g) - depth_v| ]

with ``rgb_v(g)``, ``depth_v(g)`` the complete renders of :func:`raem_jax.render` (depth
``sum w z``, unnormalized, as in SplaTAM) and valid pixels those with observed depth > 0. Color
counts on every pixel, so a view without valid depth is still fitted on color (black where the
ray hits nothing); depth only where it was observed.

The minimiser is ``optimistix.OptaxMinimiser`` wrapping Adam with per-parameter learning rates
(``rtol = atol = 0``, so it runs its full budget and reports ``max_steps_reached``). Each
iteration's loss sees a different window, so the solver is stepped by hand through its
``init`` / ``step`` / ``terminate`` interface (the loop ``optimistix.minimise`` runs, with the
window as the per-step ``args``); one jit-compiled step serves every iteration of a capacity
bucket, window size and pair capacity.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx
from jaxtyping import Array, Float, Int

from ..camera import Camera, stack_cameras
from ..gaussians import Gaussians
from ..render import render_rgbd
from .config import MappingConfig

__all__ = ["FitResult", "NonFiniteLoss", "Objective", "View", "Window", "compiled_steps", "fit", "loss_terms", "make_solver", "window_views"]

class View(eqx.Module):
    """One captured view as the loss reads it: camera, rgb in [0, 1], z-depth and its validity."""

    camera: Camera
    rgb: Float[Array, "h w 3"]
    depth: Float[Array, "h w"]
    valid: Float[Array, "h w"]


class Window(eqx.Module):
    """The stacked views of one iteration's loss (batch V), each with a weight (0 for padding)."""

    cameras: Camera
    rgb: Float[Array, "v h w 3"]
    depth: Float[Array, "v h w"]
    valid: Float[Array, "v h w"]
    weight: Float[Array, " v"]

    @classmethod
    def of(cls, views: Sequence[View], size: int | None = None) -> "Window":
        """Stack views of one image size, padded to ``size`` slots with weight-0 copies of the last view.

        A fixed size lets one compiled step serve the first views too (fewer than ``window``
        earlier views exist there); a weight-0 slot adds nothing to the loss or its gradient.
        """
        views = list(views)
        n = len(views)
        size = n if size is None else size
        if size < n:
            raise ValueError(f"Window.of: {n} views do not fit {size} slots")
        views += [views[-1]] * (size - n)
        dtype = views[0].rgb.dtype
        return cls(
            stack_cameras([v.camera for v in views]),
            jnp.stack([v.rgb for v in views]),
            jnp.stack([v.depth for v in views]),
            jnp.stack([v.valid for v in views]),
            jnp.asarray([1.0] * n + [0.0] * (size - n), dtype),
        )


def loss_terms(g: Gaussians, window: Window, pair_capacity: int) -> tuple[Array, Array, Int[Array, ""]]:
    """The weighted color and depth L1 sums over the window's views, and the truncated tiles of their renders.

    The views are rendered one after another (``lax.map``), not batched with ``vmap``: the
    gradient of a batched render was slower on the CPU backend (``docs/benchmarks.md``); the
    silhouette, which the loss does not read, is not rendered (:func:`raem_jax.render.render_rgbd`). A
    padding slot (weight 0) is not rendered at all (``lax.cond``): its terms are exactly 0.
    """

    def terms(view):
        rgb, depth, overflow = render_rgbd(g, view.cameras, pair_capacity=pair_capacity)
        l_rgb = jnp.sum(jnp.abs(rgb - view.rgb))
        l_depth = jnp.sum(view.valid * jnp.abs(depth - view.depth))
        return l_rgb, l_depth, overflow

    def padding(view):
        zero = jnp.zeros((), g.dtype)
        return zero, zero, jnp.zeros((), jnp.int32)

    def one(view):
        l_rgb, l_depth, overflow = jax.lax.cond(view.weight > 0, terms, padding, view)
        return view.weight * l_rgb, view.weight * l_depth, overflow

    l_rgb, l_depth, overflow = jax.lax.map(one, window)
    return jnp.sum(l_rgb), jnp.sum(l_depth), jnp.sum(overflow)


class Objective(eqx.Module):
    """``L(g; window)`` of the module docstring, with the overflow count as auxiliary output."""

    pair_capacity: int = eqx.field(static=True)
    depth_weight: float = eqx.field(static=True)

    def __call__(self, g: Gaussians, window: Window) -> tuple[Array, Int[Array, ""]]:
        l_rgb, l_depth, overflow = loss_terms(g, window, self.pair_capacity)
        return l_rgb + self.depth_weight * l_depth, overflow


def _labels(g: Gaussians) -> Gaussians:
    """The field name of every leaf (optax's parameter labels); ``active`` is frozen."""
    return jax.tree_util.tree_map_with_path(lambda path, _: path[-1].name, g)


@functools.lru_cache(maxsize=16)
def make_solver(config: MappingConfig) -> optx.OptaxMinimiser:
    """Adam with per-parameter rates inside ``OptaxMinimiser(rtol=0, atol=0)`` (cached per config,
    so that jit-compiled steps are reused across views and mappers)."""
    transforms = {name: optax.adam(lr, eps=config.adam_eps) for name, lr in config.learning_rates().items()}
    transforms["active"] = optax.set_to_zero()
    adam = optax.multi_transform(transforms, _labels)
    return optx.OptaxMinimiser(adam, rtol=0.0, atol=0.0)


#: The config fields that shape a compiled step (the optimizer and the loss).
_STEP_FIELDS = ("depth_weight", "lr_means", "lr_rgb", "lr_logit_opacities", "lr_log_scales", "adam_eps")


def compiled_steps(config: MappingConfig, pair_capacity: int):
    """The jit-compiled ``(init, step)`` of a fit, cached per config and pair capacity.

    ``init(g, window)`` is the solver's fresh state; ``step(g, state, window)`` takes one Adam
    step on ``window``'s loss and returns (new map, state, loss before the step, overflow, done).
    The solver and objective are closed over rather than passed, so a call hashes no optax
    closures; the map's capacity and the window's shapes select the compiled variant. Configs
    that differ only outside the optimizer and loss (iterations, window, densification) share them.
    """
    return _compiled_steps(MappingConfig(**{f: getattr(config, f) for f in _STEP_FIELDS}), int(pair_capacity))


@functools.lru_cache(maxsize=32)
def _compiled_steps(config: MappingConfig, pair_capacity: int):
    solver = make_solver(config)
    objective = Objective(int(pair_capacity), float(config.depth_weight))

    @jax.jit
    def init(g: Gaussians, window: Window):
        f_struct = jax.ShapeDtypeStruct((), g.dtype)
        aux_struct = jax.ShapeDtypeStruct((), jnp.int32)
        return solver.init(objective, g, window, {}, f_struct, aux_struct, frozenset())

    @jax.jit
    def step(g: Gaussians, state, window: Window):
        g, state, overflow = solver.step(objective, g, window, {}, state, frozenset())
        done, _ = solver.terminate(objective, g, window, {}, state, frozenset())
        return g, state, state.f, overflow, done

    return init, step


class FitResult(eqx.Module):
    """A fit's map, the loss before every iteration, its result name and the largest overflow seen."""

    gaussians: Gaussians
    losses: tuple[float, ...]
    result: str
    overflow: int


class NonFiniteLoss(ValueError):
    """The loss of a fit became NaN or inf; ``iteration`` says where."""

    def __init__(self, iteration: int, value: float):
        super().__init__(f"the loss became {value} at iteration {iteration}")
        self.iteration = iteration


def fit(
    g: Gaussians,
    window_at: Callable[[int], Window],
    config: MappingConfig,
    pair_capacity: int,
    *,
    on_iteration: Callable[[int, float], None] | None = None,
) -> FitResult:
    """Minimise the window loss for ``config.iterations`` Adam steps from a fresh Adam state.

    **Arguments:**

    - `g`: the map to start from (its capacity and active mask stay fixed).
    - `window_at`: the keyframe window of iteration ``i`` (0-based).
    - `config`: learning rates, depth weight and iteration budget.
    - `pair_capacity`: the static size of the renders' tile lists.
    - `on_iteration`: called with ``(i, loss)`` after every iteration (progress reports).

    **Returns:**

    A :class:`FitResult`. Raises :class:`NonFiniteLoss` at the first non-finite loss.
    """
    if config.iterations == 0:
        return FitResult(g, (), "max_steps_reached", 0)
    init, step = compiled_steps(config, int(pair_capacity))
    state = init(g, window_at(0))
    losses: list[float] = []
    overflow, result = 0, optx.RESULTS.nonlinear_max_steps_reached
    for i in range(config.iterations):
        g, state, loss, over, done = step(g, state, window_at(i))
        loss = float(loss)
        if not np.isfinite(loss):
            raise NonFiniteLoss(i, loss)
        losses.append(loss)
        overflow = max(overflow, int(over))
        if on_iteration is not None:
            on_iteration(i, loss)
        if bool(done):
            result = optx.RESULTS.successful
            break
    name = "successful" if result == optx.RESULTS.successful else "max_steps_reached"
    return FitResult(g, tuple(losses), name, overflow)


def window_views(seed: int, view: int, iteration: int, window: int) -> list[int]:
    """The views in iteration ``iteration``'s loss while fitting view ``view``: the seeded keyframe rule.

    The newest view always; beside it every earlier view while there are at most ``window`` of
    them, else ``window`` earlier views drawn uniformly without replacement by
    ``numpy.random.default_rng([seed, view, iteration])`` (so a restored mapper draws the same
    windows). Returned in increasing order, the newest last.
    """
    if view <= window:
        return list(range(view + 1))
    rng = np.random.default_rng([int(seed), int(view), int(iteration)])
    earlier = np.sort(rng.choice(view, size=window, replace=False))
    return [int(i) for i in earlier] + [view]
