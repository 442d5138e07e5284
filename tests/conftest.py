"""Test-wide settings: float64 available (references run in float64), offscreen EGL for pyrender,
and the ``own_checks`` and ``user_precision`` markers (see ``pyproject.toml``)."""

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import jax  # noqa: E402
import jaxtyping  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True)
def _own_checks_without_jaxtyping(request):
    """Under the ``own_checks`` marker, turn jaxtyping's run-time checks off for the test's duration."""
    if request.node.get_closest_marker("own_checks") is None:
        yield
        return
    was = jaxtyping.config.jaxtyping_disable
    jaxtyping.config.update("jaxtyping_disable", True)
    try:
        yield
    finally:
        jaxtyping.config.update("jaxtyping_disable", was)


@pytest.fixture(autouse=True, scope="module")
def _user_precision(request):
    """Under a module's ``user_precision`` marker, run it with JAX's default precision (x64 off).

    The experiment, the sweeps, the CLI and the README run the way a user's process does: their maps
    take JAX's default float, float32, as in ``raem run``; with x64 on they would be float64 maps.
    """
    if request.node.get_closest_marker("user_precision") is None:
        yield
        return
    was = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", was)
