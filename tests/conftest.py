"""Test-wide settings: float64 available (references run in float64), offscreen EGL for pyrender,
one compilation cache for the whole run, the ``own_checks`` and ``user_precision`` markers (see
``pyproject.toml``), and how the files are shared out among pytest-xdist's workers (``bash dev.sh
test`` runs ``--dist loadfile``)."""

import os
import shutil
import tempfile
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

# ------------------------------------------------------------------------------ compiling
# Most of the suite's time is XLA compiling the same programs in many processes: both xdist
# workers, the notebook's kernel, the subprocesses of the CLI and README tests, the sweeps' pools.
# They share JAX's persistent compilation cache in one folder for the run (set here, in the
# controller, before the workers start; inherited by every process below it). JAX caches no program
# with a host callback, so the suite takes the plain sort (RAEM_HOST_SORT=0, the same results);
# tests/test_backend.py tests the host sort itself. Set either variable to keep your own.
_OWN_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _OWN_CACHE = tempfile.mkdtemp(prefix="raem-tests-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("RAEM_HOST_SORT", "0")


def pytest_unconfigure(config):
    """The run's compilation cache goes with the process that made it (the controller)."""
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)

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


# ------------------------------------------------------------------------------ scheduling
#: Files that run the quick protocol's experiment in this process: one xdist scope, so that they
#: run on one worker and share its compiled functions (compiling is most of their time).
SHARED_COMPILES = ("test_experiment.py", "test_sweep.py", "test_cli.py", "test_snapshots.py", "test_viewer.py")
#: The name of their one scope.
QUICK_SCOPE = "quick protocol"
#: Scopes that start first, the slowest first (their times: docs/benchmarks.md, "The test suite's
#: time"), so that no worker is left with a long file at the end. The rest keep their file order;
#: an outdated list costs time, never a result.
SLOWEST_FIRST = (QUICK_SCOPE, "test_render.py", "test_fisher.py", "test_mapping.py", "test_notebooks.py",
                 "test_risk.py", "test_readme.py", "test_policies.py")


def _scope(nodeid: str) -> str:
    """The scheduling unit of a test: its file's name, or :data:`QUICK_SCOPE` for the files that share compiles."""
    name = Path(nodeid.split("::", 1)[0]).name
    return QUICK_SCOPE if name in SHARED_COMPILES else name


def _rank(scope: str) -> int:
    return SLOWEST_FIRST.index(scope) if scope in SLOWEST_FIRST else len(SLOWEST_FIRST)


def pytest_collection_modifyitems(items):
    """Slowest scopes first, each scope's tests together and in their file order (a stable sort)."""
    items.sort(key=lambda item: _rank(_scope(item.nodeid)))


def pytest_xdist_make_scheduler(config, log):
    """Under ``--dist loadfile``: whole scopes per worker (:func:`_scope`) in collection order."""
    if config.getoption("dist", None) != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class ScopeScheduling(LoadFileScheduling):
        def _split_scope(self, nodeid: str) -> str:
            return _scope(nodeid)

    config.option.loadscopereorder = False  # keep the order above, not xdist's by test count
    return ScopeScheduling(config, log)


# ------------------------------------------------------------------------------ shared runs
#: One view per stage on the quick config (its compiled functions), 4 candidates a step.
PAIR_STEPS = ["protocol.stage1_views=1", "protocol.stage2_views=1", "protocol.stage1_candidates=4", "protocol.stage2_candidates=4"]


@pytest.fixture(scope="session")
def run_pair(tmp_path_factory):
    """Two finished run directories sharing stage 1, ``(fisherrf, raem_fisherrf)``: the quick config with
    one view per stage, run as a user's process runs it (x64 off). The viewer's and the snapshots' tests read them."""
    from raem_jax.experiment import load_experiment_config, run_experiment

    root = tmp_path_factory.mktemp("pair")
    quick = Path(__file__).resolve().parents[1] / "experiments" / "configs" / "quick.toml"
    was = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    try:
        run_experiment(load_experiment_config(quick, [*PAIR_STEPS, 'policy.name="fisherrf"']), root / "fisherrf")
        run_experiment(load_experiment_config(quick, PAIR_STEPS), root / "raem_fisherrf", stage1_from=root / "fisherrf")
    finally:
        jax.config.update("jax_enable_x64", was)
    return root / "fisherrf", root / "raem_fisherrf"
