"""Test-session setup (the repository-wide conftest.py sets the persistent compilation cache).

With ENDOJAX_JAX_CACHE="" (CI: a cold start) there is no persistent cache, and every test that
builds the same program again (a new `jax.jit` of an equal function, e.g. the same physics chunk
in test_contact.py and test_physics.py, or one evaluation rollout in several experiment scripts)
would compile it again. A compilation cache local to this session removes those repeats and
nothing else: it starts empty, so nothing is reused from earlier runs, and it is deleted at the
end. Subprocesses get the same folder (tests/test_agents_sharding.py). Under pytest-xdist (the
suite runs in two workers: pyproject.toml) the workers share it: the controller makes the folder
before it starts them and passes it on in the environment (_SESSION_CACHE_ENV), so a program one
worker compiled is not compiled again by the other.
"""

import copy
import importlib.util
import os
import shutil
import sys
import tempfile
from pathlib import Path

import jax
import pytest

_SESSION_CACHE = None  # the folder this process made (and deletes); a worker's shared folder is not its own
_SESSION_CACHE_ENV = "ENDOJAX_TEST_SESSION_JAX_CACHE"


@pytest.fixture(scope="session")
def experiment_script():
    """`experiment_script("show_vessel")`: experiments/show_vessel.py as a module (the scripts are not a package)."""

    def load(name):
        path = Path(__file__).parents[1] / "experiments" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(f"experiments_{name}", path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod  # dataclasses resolve string annotations through sys.modules
        spec.loader.exec_module(mod)
        return mod

    return load


@pytest.fixture(scope="session")
def train_bank(experiment_script):
    """experiments/train.py's gpu-random-arch preset without building it: (its bank's ArchConfigs, the keywords
    it gives make_env), read from the script's own builder with make_bank and make_env stubbed out."""
    import endojax.anatomy.arch as arch

    kwargs = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(arch, "make_bank", lambda configs: configs)
        mp.setattr("endojax.env.navigation.make_env", lambda configs, **kw: kwargs.update(kw) or configs)
        configs = experiment_script("train").PRESETS["gpu-random-arch"].make_env()
    return configs, kwargs


@pytest.fixture(scope="session")
def quick_preset_exact_lumen():
    """The quick experiment preset with the analytic SDF (the full preset's) instead of its 0.5 mm grid: for tests
    of held-out banks that check geometry, where building a grid per arch (~18 s each) would be all the cost."""
    from endojax import evaluation as E

    return E.with_env_overrides(E.experiment_preset(True), ["sdf=tree"])


def pytest_configure(config):
    global _SESSION_CACHE
    if jax.config.jax_compilation_cache_dir is None and _SESSION_CACHE is None:
        folder = os.environ.get(_SESSION_CACHE_ENV)  # set: an xdist worker of a session that made it
        if not folder or not os.path.isdir(folder):
            folder = _SESSION_CACHE = tempfile.mkdtemp(prefix="endojax-session-jax-cache-")
            os.environ[_SESSION_CACHE_ENV] = folder  # (inherited by the workers xdist starts after this)
        jax.config.update("jax_compilation_cache_dir", folder)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def pytest_unconfigure(config):
    global _SESSION_CACHE
    if _SESSION_CACHE is not None:
        jax.config.update("jax_compilation_cache_dir", None)
        shutil.rmtree(_SESSION_CACHE, ignore_errors=True)
        os.environ.pop(_SESSION_CACHE_ENV, None)
        _SESSION_CACHE = None


# Files whose tests share compiled programs run in one pytest-xdist worker, one after another, so that the
# second finds the first's program in the session's compilation cache instead of compiling it at the same
# time in the other worker: the session's QuickExperiments (one env, one compiled evaluator per rollout
# program; test_target_population trains on its env), and the MJX physics of the arch and tube envs
# (test_physics's levered-wire test steps test_navigation_env's arch env; test_image_obs wraps its tube env;
# test_contact and test_physics run the same physics chunk). Every other file is a unit of its own, so that
# its module-scoped fixtures (an env, a trained policy) are built once.
_SHARED_GROUPS = {
    "test_evaluation.py": "quick_experiments", "test_experiments_quick.py": "quick_experiments",
    "test_target_population.py": "quick_experiments",
    "test_navigation_env.py": "mjx_envs", "test_physics.py": "mjx_envs", "test_contact.py": "mjx_envs",
    "test_image_obs.py": "mjx_envs",
}
# The two shared groups are the longest units (~10 and ~8 of the suite's ~40 CPU minutes in CI): handed out
# first, one to each worker, they do not leave one worker running alone at the end.
_FIRST_GROUPS = ("quick_experiments", "mjx_envs")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            name = item.path.name
            item.add_marker(pytest.mark.xdist_group(_SHARED_GROUPS.get(name, name)))
    # (a stable sort: file order is kept otherwise)
    rank = {g: i for i, g in enumerate(_FIRST_GROUPS)}
    items.sort(key=lambda item: rank.get(_SHARED_GROUPS.get(item.path.name), len(rank)))


class QuickExperiments:
    """The quick experiment preset's env, built once, and one evaluator per rollout program.

    tests/test_evaluation.py and the experiment scripts run by tests/test_experiments_quick.py
    evaluate on the same env with the same policy network, NMPC and block, i.e. one compiled
    rollout program. Building it anew in every script means tracing and lowering the MJX + NMPC
    program again (tens of seconds on CPU) only to find it in the compilation cache; here every
    request for an equal evaluator gets a copy of the first one (its own timers, the shared
    compiled program).
    """

    def __init__(self):
        from endojax import evaluation as E

        self._make_evaluator = E.make_evaluator
        self.preset = E.experiment_preset(quick=True)
        self.env = E.experiment_env(self.preset)
        self._evaluators = {}

    def make_evaluator(self, env, spec, nmpc_config=None, *, block=64, max_steps=None, record=False):
        key = (id(env), spec, nmpc_config, int(block), max_steps, bool(record))
        if key not in self._evaluators:  # (the env is kept, so its id is not reused)
            ev = self._make_evaluator(env, spec, nmpc_config, block=block, max_steps=max_steps, record=record)
            self._evaluators[key] = (env, ev)
        ev = copy.copy(self._evaluators[key][1])
        ev.compile_s, ev.run_s = 0.0, 0.0
        return ev


@pytest.fixture(scope="session")
def quick_experiments():
    return QuickExperiments()
