"""raem_jax: risk-aware active view acquisition (RaEM + FisherRF) on Gaussian splatting maps."""

from .camera import OPENGL_FROM_OPENCV, Camera, look_at, stack_cameras, unstack_cameras
from .gaussians import MIN_CAPACITY, Gaussians, bucket_capacity

__all__ = [
    "Camera",
    "Gaussians",
    "MIN_CAPACITY",
    "OPENGL_FROM_OPENCV",
    "bucket_capacity",
    "look_at",
    "stack_cameras",
    "unstack_cameras",
]
