"""The errors a user meets, each one clear line from the entry point called (issue 14's list)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import raem_jax as rj
from raem_jax import ConfigError, _checks, load_config, metrics, risk
from raem_jax.policies import PolicyConfig
from raem_jax.scenes import load_scene


def _one_line(excinfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg, msg
    return msg


def test_rendering_a_map_of_zero_gaussians():
    g = rj.Gaussians.create(np.zeros((0, 3)), 0.1)
    with pytest.raises(ValueError, match="0 Gaussian slots") as e:
        rj.render(g, rj.look_at([0, 0, -3], [0, 0, 0], [0, -1, 0], width=16, height=16))
    assert _one_line(e).startswith("render:")


def test_waypoints_as_a_list_of_lists():
    means, sigmas = np.array([[1.0, 0.0, 0.5], [0.0, 2.0, 0.5]]), np.array([0.1, 0.2])
    path = [[0.0, 0.0, 0.5], [1.0, 1.0, 0.5]]
    alpha, index = risk.path_risk(path, means.tolist(), sigmas.tolist(), 0.1)
    want = risk.path_risk(np.asarray(path), means, sigmas, 0.1)
    np.testing.assert_array_equal(alpha, want[0])
    np.testing.assert_array_equal(index, want[1])
    assert risk.environment_mask(path, means.tolist(), 2.0).shape == (2,)
    mu, sigma = metrics.closest_distance(path, means.tolist(), sigmas.tolist())
    assert mu.shape == (2,)
    with pytest.raises(ValueError, match="waypoints") as e:
        risk.path_risk([[0.0, 0.0], [1.0, 1.0, 0.5]], means, sigmas)
    _one_line(e)


def test_gaussians_in_risk_and_metrics_keep_the_covariances():
    rng = np.random.default_rng(0)
    n = 6
    g = rj.Gaussians(
        jnp.asarray(rng.uniform(-1, 1, (n, 3))), jnp.zeros(n), jnp.zeros(n), jnp.full((n, 3), 0.5),
        None, jnp.asarray(np.log(rng.uniform(0.02, 0.5, (n, 3)))), jnp.asarray(rng.normal(size=(n, 4))),
    )  # fmt: skip
    path = rng.uniform(-1, 1, (4, 3))
    by_map = risk.path_risk(path, g, eps=0.1)
    by_cov = risk.path_risk(path, g.means, g.covariances(), 0.1)
    np.testing.assert_array_equal(by_map[0], by_cov[0])
    np.testing.assert_array_equal(risk.path_risk(path, g, 0.1)[0], by_cov[0])  # third positional = eps
    np.testing.assert_array_equal(metrics.closest_distance(path, g)[1], metrics.closest_distance(path, g.means, g.covariances())[1])
    with pytest.raises(ValueError, match="sigmas_or_covariances"):
        risk.path_risk(path, g, g.sigmas)
    iso = g.astype(jnp.float64)
    iso = rj.Gaussians(iso.means, iso.log_scales, iso.logit_opacities, iso.rgb)
    np.testing.assert_array_equal(risk.path_risk(path, iso)[0], risk.path_risk(path, iso.means, iso.sigmas)[0])


def test_save_ply_into_a_missing_folder(tmp_path):
    g = rj.Gaussians.create(np.zeros((2, 3)), 0.1)
    target = tmp_path / "no" / "such" / "map.ply"
    with pytest.raises(_checks.MissingFileError, match="does not exist") as e:
        rj.save_ply(target, g)
    msg = _one_line(e)
    assert ".tmp" not in msg and str(tmp_path / "no" / "such") in msg


def test_missing_ply_and_missing_mesh_raise_the_same_type(tmp_path):
    with pytest.raises(_checks.MissingFileError) as a:
        rj.load_ply(tmp_path / "nope.ply")
    with pytest.raises(_checks.MissingFileError) as b:
        load_scene(tmp_path / "nope.obj")
    assert isinstance(a.value, FileNotFoundError) and isinstance(a.value, ValueError)
    _one_line(a), _one_line(b)
    assert rj.frames.MissingFileError is rj.scenes.MissingFileError is _checks.MissingFileError


def test_config_error_prefix_is_not_doubled():
    with pytest.raises(ConfigError) as e:
        load_config(PolicyConfig, {"eps": 2.0})
    msg = _one_line(e)
    assert msg.count("PolicyConfig") == 1 and "eps" in msg

    @dataclasses.dataclass(frozen=True)
    class Outer:
        policy: PolicyConfig = PolicyConfig()

    with pytest.raises(ConfigError) as e:
        load_config(Outer, {"policy": {"eps": 2.0}})
    assert _one_line(e).startswith("policy: eps")


@pytest.mark.own_checks  # a str or None where the field says float: PolicyConfig's own error, not beartype's
@pytest.mark.parametrize("kwargs", [{"eps": "x"}, {"scale": "1"}, {"lam": None}, {"chunk": 0}, {"eps": float("nan")}])
def test_policy_config_built_directly(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))) as e:
        PolicyConfig(**kwargs)
    assert _one_line(e).startswith("PolicyConfig:")


def test_load_config_of_a_file_name_that_is_not_toml(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match="not found: x.cfg") as e:
        load_config(PolicyConfig, "x.cfg")
    _one_line(e)
    (tmp_path / "x.cfg").write_text("eps = 0.2\n")
    assert load_config(PolicyConfig, "x.cfg").eps == 0.2
    assert load_config(PolicyConfig, "eps = 0.3").eps == 0.3


def test_num_active_is_a_property():
    g = rj.Gaussians.create(np.zeros((3, 3)), 0.1, capacity=8)
    assert g.num_active == 3 and g.capacity == 8


def test_under_filter_jit_python_numbers_are_checked_eagerly():
    import equinox as eqx

    with pytest.raises(ValueError, match="eps") as e:
        eqx.filter_jit(lambda eps: risk.avar(1.0, 0.1, eps))(1.5)
    _one_line(e)


def test_checked_jit_turns_a_failed_run_time_check_into_the_eager_error():
    w = np.array([[0.0, 0.0, 0.5], [1.0, 1.0, 0.5]])
    means, sigmas = np.array([[1.0, 0.0, 0.5], [0.0, 2.0, 0.5]]), np.array([0.1, 0.2])
    f = rj.checked_jit(lambda w, s, e: risk.path_risk(w, means, s, e))
    np.testing.assert_allclose(f(jnp.asarray(w), jnp.asarray(sigmas), jnp.asarray(0.1))[0], risk.path_risk(w, means, sigmas, 0.1)[0], rtol=1e-6)
    bad_w = w.copy()
    bad_w[0, 1] = np.nan
    cases = [  # (traced arguments, the eager call's message)
        ((bad_w, sigmas, 0.1), "path_risk: waypoints contains NaN"),
        ((w, -sigmas, 0.1), "path_risk: sigmas_or_covariances"),
        ((w, sigmas, 1.5), "path_risk: eps must lie in the open interval (0, 1)"),
    ]
    for args, want in cases:
        with pytest.raises(ValueError) as eager:
            risk.path_risk(args[0], means, args[1], args[2])
        assert _one_line(eager).startswith(want)
        with pytest.raises(ValueError) as compiled:
            f(*(jnp.asarray(a) for a in args))
        assert _one_line(compiled) == str(eager.value)
    with pytest.raises(ValueError, match="^avar: eps") as e:  # a Python number stays static: checked at trace time
        rj.checked_jit(lambda eps: risk.avar(1.0, 0.1, eps))(1.5)
    _one_line(e)
    with pytest.raises(ZeroDivisionError):  # other errors pass through unchanged
        rj.checked_jit(lambda x: x / 0)(1)


def test_equinox_runtime_errors_still_carry_the_check_message():
    """What checked_jit relies on: equinox's run-time error holds the check's message verbatim
    (if this fails, equinox changed how it reports error_if, and checked_jit must follow)."""
    import equinox as eqx

    short, long = "test_errors: x is bad", "test_errors: x is bad, and worse"
    f = eqx.filter_jit(lambda x, p: _checks.error_if(_checks.error_if(x, p == 1, short), p == 2, long))
    for flag, want in ((1, short), (2, long)):
        with pytest.raises(eqx.EquinoxRuntimeError) as e:
            jax.block_until_ready(f(jnp.ones(3), jnp.asarray(flag)))
        assert want in str(e.value)
        assert _checks.failed_check(e.value) == want  # the longest recorded message that occurs
    with pytest.raises(ValueError, match=r"^test_errors: x is bad, and worse$"):
        rj.checked_jit(lambda x, p: _checks.error_if(_checks.error_if(x, p == 1, short), p == 2, long))(jnp.ones(3), jnp.asarray(2))
    # a caller's own equinox check is not one of the package's: it passes through unchanged
    with pytest.raises(eqx.EquinoxRuntimeError, match="my own check"):
        rj.checked_jit(lambda x: eqx.error_if(x, x > 0, "my own check"))(jnp.ones(2))
