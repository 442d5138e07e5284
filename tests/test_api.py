"""The public surface: every package front lists its public names in ``__all__``, and only those."""

import importlib
import importlib.util
import inspect
import types
from pathlib import Path

import pytest

import raem_jax

FRONTS = ["raem_jax", "raem_jax.rendering", "raem_jax.risk", "raem_jax.fisher", "raem_jax.mapping", "raem_jax.scenes", "raem_jax.viewer"]
#: Speed and memory settings: importable from the private modules beside the code they tune, never public.
TUNING = {"FINE_TILE", "TILE", "CHUNK", "VJP_CHUNK", "BLOCKS", "BLOCK_PIXELS", "MIN_PAIR_CAPACITY", "MIN_CAPACITY", "DEFAULT_PAIRS_PER_SLOT",
          "DEFAULT_CHUNK", "CONCURRENT_CHUNKS", "FORWARD_CHUNK", "REVERSE_CHUNK", "SCORE_CHUNK"}  # fmt: skip


@pytest.mark.parametrize("front", FRONTS)
def test_every_public_name_resolves_and_none_is_private_or_a_tuning_constant(front):
    module = importlib.import_module(front)
    names = module.__all__
    assert len(names) == len(set(names)), "a name is listed twice"
    for name in names:
        assert not name.startswith("_"), name
        assert name not in TUNING, f"{front}.{name} is a tuning constant"
        value = getattr(module, name)
        if isinstance(value, types.ModuleType):
            assert not value.__name__.rsplit(".", 1)[-1].startswith("_"), f"{front}.{name} is a private module"


@pytest.mark.parametrize("front", FRONTS[1:])
def test_a_package_front_lists_every_public_function_and_class_it_defines(front):
    module = importlib.import_module(front)
    own = [n for n, v in vars(module).items() if not n.startswith("_") and (inspect.isfunction(v) or inspect.isclass(v)) and v.__module__ == front]
    assert set(own) <= set(module.__all__), set(own) - set(module.__all__)


def test_render_is_the_function_and_rendering_its_package():
    assert callable(raem_jax.render) and not isinstance(raem_jax.render, types.ModuleType)
    assert isinstance(raem_jax.rendering, types.ModuleType) and raem_jax.rendering.render is raem_jax.render
    assert importlib.util.find_spec("raem_jax.rendering") is not None


@pytest.mark.parametrize(
    ("gone", "private"),
    [("raem_jax.config", "raem_jax._toml"), ("raem_jax.risk.search", "raem_jax.risk._search"), ("raem_jax.risk.stats", "raem_jax.risk._stats"),
     ("raem_jax.risk.validate", "raem_jax.risk._validate"), ("raem_jax.fisher.moments", "raem_jax.fisher._moments"),
     ("raem_jax.fisher.views", "raem_jax.fisher._views"), ("raem_jax.mapping.mapper", "raem_jax.mapping._mapper"),
     ("raem_jax.scenes.load", "raem_jax.scenes._load")],
)  # fmt: skip
def test_engine_modules_are_private(gone, private):
    root = Path(raem_jax.__file__).parent
    assert importlib.import_module(private).__file__.startswith(str(root))
    old = root.joinpath(*gone.split(".")[1:])
    assert not old.with_suffix(".py").exists() and not old.is_dir()


def test_every_loaded_module_is_the_package_s_own():
    """No import reaches a module path that is gone (an editable install elsewhere would still answer it)."""
    import sys

    import raem_jax.cli  # noqa: F401  (the last module of the import order: it imports every stage)

    root = str(Path(raem_jax.__file__).parent)
    strays = [name for name, m in list(sys.modules.items()) if name.split(".")[0] == "raem_jax" and not (getattr(m, "__file__", None) or root).startswith(root)]
    assert not strays, strays


def test_the_config_loader_is_public_at_the_top():
    from raem_jax import _toml

    for name in ("ConfigError", "dump_config", "load_config", "read_toml"):
        assert getattr(raem_jax, name) is getattr(_toml, name) and name in raem_jax.__all__


@pytest.mark.own_checks
def test_one_expected_gaussians_error():
    from raem_jax import _checks, fisher

    for call in (lambda: raem_jax.render(None, None), lambda: fisher.accumulate("map", []), lambda: _checks.check_gaussians("f", 3)):
        with pytest.raises(TypeError, match=r"^\w+: expected Gaussians, got \w+$"):
            call()
