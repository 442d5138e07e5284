"""Test-wide settings: float64 available (references run in float64), offscreen EGL for pyrender,
and the ``own_checks`` and ``user_precision`` markers (see ``pyproject.toml``)."""

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import jax  # noqa: E402
import jaxtyping  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)


def _under_marker(request, marker: str, option: str, value: bool, config):
    """While the test (or module) carries ``marker``, set ``config``'s ``option`` to ``value``."""
    if request.node.get_closest_marker(marker) is None:
        yield
        return
    was = getattr(config, option)
    config.update(option, value)
    try:
        yield
    finally:
        config.update(option, was)


@pytest.fixture(autouse=True)
def _own_checks_without_jaxtyping(request):
    """Under the ``own_checks`` marker, turn jaxtyping's run-time checks off for the test's duration."""
    yield from _under_marker(request, "own_checks", "jaxtyping_disable", True, jaxtyping.config)


@pytest.fixture(autouse=True, scope="module")
def _user_precision(request):
    """Under a module's ``user_precision`` marker, run it with JAX's default precision (x64 off).

    The experiment, the sweeps, the CLI and the README run the way a user's process does: their maps
    take JAX's default float, float32, as in ``raem run``; with x64 on they would be float64 maps.
    """
    yield from _under_marker(request, "user_precision", "jax_enable_x64", False, jax.config)
