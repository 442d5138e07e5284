"""Strict TOML configs: round trip, and every kind of bad key or value is a named error."""

import dataclasses

import pytest

from raem_jax import ConfigError, dump_config, load_config
from raem_jax.policies import PolicyConfig


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    width: int = 256
    height: int = 256
    near: float = 0.01
    far: float = 100.0

    def __post_init__(self):
        if not 0.0 < self.near < self.far:
            raise ValueError(f"camera: need 0 < near < far, got near={self.near}, far={self.far}")


@dataclasses.dataclass(frozen=True)
class Inner:
    radii: tuple[float, ...] = (3.0, 2.0)
    name: str = "uniform"


@dataclasses.dataclass(frozen=True)
class Outer:
    seed: int
    risk: PolicyConfig = PolicyConfig()
    camera: CameraConfig = CameraConfig()
    inner: Inner = Inner()
    tag: str | None = None
    verbose: bool = False


def test_defaults_and_round_trip(tmp_path):
    cfg = Outer(seed=3, risk=PolicyConfig(eps=0.05, lam=2.0, floor_height=0.5), inner=Inner(radii=(1.0, 0.5, 0.1)), tag="x")
    path = tmp_path / "run.toml"
    path.write_text(dump_config(cfg))
    assert load_config(Outer, path) == cfg
    assert load_config(Outer, dump_config(cfg)) == cfg
    assert load_config(PolicyConfig) == PolicyConfig()


def test_section_and_mapping():
    text = "[risk]\neps = 0.2\nlam = 1\n"
    assert load_config(PolicyConfig, text, section="risk") == PolicyConfig(eps=0.2, lam=1.0)
    assert load_config(CameraConfig, {"width": 64, "height": 48}).height == 48


@pytest.mark.parametrize(
    "text,match",
    [
        ("seed = 1\nsed = 2\n", "unknown key 'sed'"),
        ("seed = 1\n[risk]\nesp = 0.1\n", r"risk: unknown key 'esp'"),
        ("seed = 1.5\n", "seed: expected an integer"),
        ("seed = true\n", "seed: expected an integer"),
        ("seed = 1\n[risk]\neps = 'a'\n", "risk.eps: expected a number"),
        ("seed = 1\n[risk]\neps = 1.5\n", r"risk: eps must be a finite number in \(0, 1\), got 1.5"),
        ("seed = 1\n[risk]\nfloor_height = 'low'\n", "risk.floor_height: 'low' matches none of float"),
        ("seed = 1\n[flags]\nverbose = 1\n", "unknown key 'flags'"),
        ("seed = 1\nverbose = 1\n", "verbose: expected true or false"),
        ("seed = 1\n[inner]\nradii = 3\n", "inner.radii: expected a list"),
        ("seed = 1\n[inner]\nradii = [1, 'b']\n", r"inner.radii\[1\]: expected a number"),
        ("seed = 1\nrisk = 3\n", "risk: expected a table"),
        ("[risk]\neps = 0.1\n", "seed: required key is missing"),
        ("seed = = 1\n", "not valid TOML"),
        ("seed = 1\n[camera]\nnear = 2.0\nfar = 1.0\n", "near < far"),
    ],
)
def test_bad_configs_name_the_problem(text, match):
    with pytest.raises(ConfigError, match=match):
        load_config(Outer, text)


def test_missing_file_and_section(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(Outer, tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match=r"no \[risk\] table"):
        load_config(PolicyConfig, "x = 1\n", section="risk")
    with pytest.raises(TypeError):
        load_config(dict, {})
