"""Test-wide settings: float64 available (references run in float64), offscreen EGL for pyrender."""

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
