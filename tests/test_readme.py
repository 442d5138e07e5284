"""The README's API tour runs as written."""

import re
from pathlib import Path

import jax.numpy as jnp
import pytest

pytestmark = pytest.mark.user_precision  # as a user's process runs it (conftest)

README = Path(__file__).resolve().parents[1] / "README.md"


def test_api_tour_runs(tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python block"
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(blocks[0], str(README), "exec"), namespace)
    assert (tmp_path / "map.ply").stat().st_size > 0
    ns = namespace
    assert ns["scores"].shape == (9,)
    assert 0 <= ns["pick"].index < 9
    # each step does its work: the rendered view sees the map, its gradients are not 0, the RaEM
    # mask at the paper's defaults is not empty, and the policy used it (no fallback)
    assert float(ns["out"].silhouette[ns["best"]].mean()) > 0.2
    assert float(jnp.max(jnp.abs(ns["grads"].means))) > 0
    assert int(ns["mask"].sum()) > 0 and float(jnp.max(ns["scores"])) > 0
    assert not ns["pick"].fell_back and ns["pick"].mask_size == int(ns["mask"].sum())
