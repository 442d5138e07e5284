"""Fitting the Gaussians to a window of RGB-D views with optimistix (docs/method.md#mapping).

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
window's loss as the per-step ``args``).

``L`` is a sum over views, and so is its gradient: every view's term and gradient is one
compiled call (``value_and_grad`` of :func:`compiled_steps`, shared by all views of a capacity
bucket and pair table), the window's views run from host threads (:func:`raem_jax._backend.run_chunks`), and the
solver's step receives their sum as its objective, a function whose value and gradient at the
current map are the summed ones (:class:`WindowLoss`). One compiled program per view, not one over
the whole window (the choice is in ``docs/benchmarks.md``, "Mapping").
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

from .._backend import run_chunks
from ..camera import Camera
from ..gaussians import Gaussians
from ..rendering import render_rgbd
from ._config import MappingConfig

__all__ = [
    "CONCURRENT_VIEWS",
    "FitResult",
    "NonFiniteLoss",
    "Evaluation",
    "Steps",
    "View",
    "WindowLoss",
    "compiled_steps",
    "fit",
    "make_solver",
    "view_terms",
    "window_value_and_grad",
    "window_views",
]

#: Views of a window whose gradients are computed at once, each from its own host thread (a CPU
#: speed path, :func:`raem_jax._backend.run_chunks`; results do not depend on it).
CONCURRENT_VIEWS = 2


class View(eqx.Module):
    """One captured view as the loss reads it: camera, rgb in [0, 1], z-depth and its validity."""

    camera: Camera
    rgb: Float[Array, "h w 3"]
    depth: Float[Array, "h w"]
    valid: Float[Array, "h w"]


def view_terms(g: Gaussians, view: View, pair_capacity: int) -> tuple[Array, Array, Int[Array, ""]]:
    """One view's color and depth L1 sums, and the truncated tiles of its render.

    The silhouette, which the loss does not read, is not rendered
    (:func:`raem_jax.rendering.render_rgbd`).
    """
    rgb, depth, overflow = render_rgbd(g, view.camera, pair_capacity=pair_capacity)
    l_rgb = jnp.sum(jnp.abs(rgb - view.rgb))
    l_depth = jnp.sum(view.valid * jnp.abs(depth - view.depth))
    return l_rgb, l_depth, overflow


class Evaluation(eqx.Module):
    """A loss value at a map, its gradient there (a :class:`Gaussians` of partials) and the truncated tiles."""

    value: Float[Array, ""]
    grad: Gaussians
    overflow: Int[Array, ""]


@jax.custom_vjp
def _supplied(g: Gaussians, value, grad):
    """``value``, whose gradient with respect to ``g`` is ``grad`` (both computed beforehand at this ``g``)."""
    return value


def _supplied_fwd(g, value, grad):
    return value, grad


def _supplied_bwd(grad, cotangent):
    zero = jax.tree.map(jnp.zeros_like, grad)
    return jax.tree.map(lambda x: cotangent * x, grad), jnp.zeros_like(cotangent), zero


_supplied.defvjp(_supplied_fwd, _supplied_bwd)


class WindowLoss(eqx.Module):
    """``L(g; window)`` as the solver's step evaluates it: the value and gradient at ``g`` summed over the views.

    ``args`` is the window's :class:`Evaluation` at the map the step starts from (the only point the
    step evaluates its objective at); a custom VJP returns its gradient. The overflow count is the
    auxiliary output.
    """

    def __call__(self, g: Gaussians, args: Evaluation) -> tuple[Array, Int[Array, ""]]:
        return _supplied(g, args.value, args.grad), args.overflow


def _labels(g: Gaussians) -> Gaussians:
    """The field name of every leaf (optax's parameter labels); ``active`` and ``floor`` are frozen."""
    return jax.tree_util.tree_map_with_path(lambda path, _: path[-1].name, g)


@functools.lru_cache(maxsize=16)
def make_solver(config: MappingConfig) -> optx.OptaxMinimiser:
    """Adam with per-parameter rates inside ``OptaxMinimiser(rtol=0, atol=0)`` (cached per config,
    so that jit-compiled steps are reused across views and mappers)."""
    transforms = {name: optax.adam(lr, eps=config.adam_eps) for name, lr in config.learning_rates().items()}
    transforms["active"] = transforms["floor"] = optax.set_to_zero()  # masks and labels, never trained
    adam = optax.multi_transform(transforms, _labels)
    return optx.OptaxMinimiser(adam, rtol=0.0, atol=0.0)


#: The config fields that shape a compiled step (the optimizer and the loss).
_STEP_FIELDS = ("depth_weight", "lr_means", "lr_rgb", "lr_logit_opacities", "lr_log_scales", "adam_eps")


class Steps(eqx.Module):
    """The jit-compiled parts of a fit (see :func:`compiled_steps`)."""

    value_and_grad: Callable = eqx.field(static=True)
    init: Callable = eqx.field(static=True)
    step: Callable = eqx.field(static=True)


def compiled_steps(config: MappingConfig, pair_capacity: int) -> Steps:
    """The jit-compiled parts of a fit, cached per optimizer and loss settings and pair capacity.

    ``value_and_grad(g, view)`` is one view's :class:`Evaluation` of ``L``; ``init(g, evaluation)``
    the solver's fresh state; ``step(g, state, evaluation)`` one Adam step on the window's summed
    evaluation, returning (new map, state, loss before the step, overflow, done). The solver and
    objective are closed over rather than passed, so a call hashes no optax closures; the map's
    capacity and the views' shapes select the compiled variant. Configs that differ only outside
    the optimizer and loss (iterations, window, densification) share them.
    """
    return _compiled_steps(MappingConfig(**{f: getattr(config, f) for f in _STEP_FIELDS}), int(pair_capacity))


@functools.lru_cache(maxsize=32)
def _compiled_steps(config: MappingConfig, pair_capacity: int) -> Steps:
    solver = make_solver(config)
    objective = WindowLoss()
    depth_weight = float(config.depth_weight)

    @jax.jit
    def value_and_grad(g: Gaussians, view: View) -> Evaluation:
        def loss(g):
            l_rgb, l_depth, overflow = view_terms(g, view, pair_capacity)
            return l_rgb + depth_weight * l_depth, overflow

        (value, overflow), grad = jax.value_and_grad(loss, has_aux=True)(g)
        return Evaluation(value, grad, overflow)

    @jax.jit
    def init(g: Gaussians, evaluation: Evaluation):
        f_struct = jax.ShapeDtypeStruct((), g.dtype)
        aux_struct = jax.ShapeDtypeStruct((), jnp.int32)
        return solver.init(objective, g, evaluation, {}, f_struct, aux_struct, frozenset())

    @jax.jit
    def step(g: Gaussians, state, evaluation: Evaluation):
        g, state, overflow = solver.step(objective, g, evaluation, {}, state, frozenset())
        done, _ = solver.terminate(objective, g, evaluation, {}, state, frozenset())
        return g, state, state.f, overflow, done

    return Steps(value_and_grad, init, step)


_add = jax.jit(lambda a, b: jax.tree.map(jnp.add, a, b))  # two evaluations, leaf by leaf, in one call


def window_value_and_grad(steps: Steps, g: Gaussians, views: Sequence[View], *, workers: int = CONCURRENT_VIEWS) -> Evaluation:
    """The window loss's :class:`Evaluation` at ``g``: the views' evaluations, summed in view order.

    The views are evaluated ``workers`` at a time from host threads; the sum's order is fixed, so the
    result does not depend on ``workers``.
    """
    views = list(views)
    if not views:
        raise ValueError("window_value_and_grad: the window holds no view")
    parts = run_chunks(lambda k: steps.value_and_grad(g, views[k]), len(views), workers)
    total = parts[0]
    for part in parts[1:]:
        total = _add(total, part)
    return total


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
    window_at: Callable[[int], Sequence[View]],
    config: MappingConfig,
    pair_capacity: int,
    *,
    on_iteration: Callable[[int, float], None] | None = None,
) -> FitResult:
    """Minimise the window loss for ``config.iterations`` Adam steps from a fresh Adam state.

    **Arguments:**

    - ``g``: the map to start from (its capacity and active mask stay fixed).
    - ``window_at``: the keyframe window of iteration ``i`` (0-based): its views, at least one.
    - ``config``: learning rates, depth weight and iteration budget.
    - ``pair_capacity``: the static size of the renders' tile lists.
    - ``on_iteration``: called with ``(i, loss)`` after every iteration (progress reports).

    **Returns:** a :class:`FitResult`. Raises :class:`NonFiniteLoss` at the first non-finite loss.
    """
    if config.iterations == 0:
        return FitResult(g, (), "max_steps_reached", 0)
    steps = compiled_steps(config, int(pair_capacity))
    state = None
    losses: list[float] = []
    overflow, result = 0, optx.RESULTS.nonlinear_max_steps_reached
    for i in range(config.iterations):
        evaluation = window_value_and_grad(steps, g, window_at(i))
        if state is None:
            state = steps.init(g, evaluation)
        g, state, loss, over, done = steps.step(g, state, evaluation)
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
