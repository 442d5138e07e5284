"""Test-only stand-in for raem_jax.mapping.Mapper until the mapping issue lands (removed then)."""

import dataclasses
import pickle
import time

import numpy as np

from raem_jax import mapping


@dataclasses.dataclass(frozen=True)
class MappingConfig:
    iterations: int = 60
    stride: int = 1
    window: int = 3


@dataclasses.dataclass(frozen=True)
class MappingStep:
    view: int
    losses: tuple
    result: str
    added: int
    pruned: int
    num_gaussians: int
    wall_s: float

    def to_dict(self):
        return dataclasses.asdict(self)


class Mapper:
    def __init__(self, config=None, seed=0):
        self.config = config or MappingConfig()
        self.seed = seed
        self._frames = []
        self._steps = []
        self._g = None

    def add_frame(self, frame, *, on_iteration=None):
        t0 = time.perf_counter()
        new = mapping.unproject(frame.rgb, frame.depth, frame.camera, stride=self.config.stride)
        self._g = new if self._g is None else self._g.append(new)
        self._frames.append(frame)
        n = int(np.asarray(self._g.active_bool).sum())
        step = MappingStep(len(self._frames) - 1, tuple(float(i) for i in range(self.config.iterations)), "successful",
                           int(new.capacity), 0, n, time.perf_counter() - t0)
        self._steps.append(step)
        return step

    @property
    def gaussians(self):
        return self._g

    @property
    def frames(self):
        return tuple(self._frames)

    @property
    def steps(self):
        return tuple(self._steps)

    def save(self, path):
        with open(path, "wb") as f:
            pickle.dump((self.config, self.seed, self._frames, self._steps, self._g), f)

    @classmethod
    def restore(cls, path):
        with open(path, "rb") as f:
            config, seed, frames, steps, g = pickle.load(f)
        m = cls(config, seed)
        m._frames, m._steps, m._g = frames, steps, g
        return m


def install():
    if not hasattr(mapping, "Mapper"):
        mapping.MappingConfig = MappingConfig
        mapping.MappingStep = MappingStep
        mapping.Mapper = Mapper
