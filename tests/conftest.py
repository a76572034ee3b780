"""Test-session settings and the objects many test files share (no test here).

JAX's persistent compilation cache: every compiled program is kept on disk, so that a program
compiled once (the rollout kernel, the walk, the gait's Newton step) is loaded, not compiled
again, by the next jit object or file that needs it, and by the commands the tests start as
subprocesses (they inherit the environment). A fresh folder per session (removed at its end), as
on a clean CI machine, unless ``JAX_COMPILATION_CACHE_DIR`` is set already (then that folder is
used and kept). Each xdist worker has its own sub-folder (``gw0``, ``gw1``, …), shared with the
commands it starts (which it waits for): JAX writes an entry in place and reads entries without
a lock, so two workers compiling the same program at once (both build the session fixtures
first) made one read the other's half-written entry ("Error reading persistent compilation cache
entry": a warning, then a compile of its own). Within a worker, entries are written and read
one process at a time.

Session fixtures: the default reference step, its μ samples, the default gait: built once per
worker with the library alone (tests/lib imports only jaxacro). tests/experiments/conftest.py
overrides ``paper_ref`` and ``gait_256`` there with the experiments' own cached objects
(``experiments.common.reference``, ``experiments.common.walk.default_gait``: the same calls), so
that the commands those tests run in-process reuse them.

Order (``pytest -n 2 --dist loadfile``): the files that take minutes (the largest compiled
programs, the quick main job) are handed to the workers first, longest first (``LONGEST_FIRST``,
from a full run's ``--durations``), the others after them in collection order, so that no long
file is left running alone at the end; xdist's own reordering (by the number of tests in a file)
is turned off for that. The tests of a file keep their order.

Layout: tests/lib/ (imports only jaxacro), tests/experiments/ (imports experiments or runs the
commands), tests/support/ (the independent references and helpers both use).
"""

import atexit
import os
import shutil
import tempfile

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    # set by the first process (the xdist controller, or a plain pytest); workers inherit it
    _cache = tempfile.mkdtemp(prefix="jaxacro-tests-jaxcache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
if os.environ.get("PYTEST_XDIST_WORKER"):  # set by xdist before this file is imported
    _own = os.path.join(os.environ["JAX_COMPILATION_CACHE_DIR"], os.environ["PYTEST_XDIST_WORKER"])
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _own
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_numpy_rank_promotion", "raise")


# files whose tests take minutes in all, longest first (``--durations`` of a full run on 2 cores)
LONGEST_FIRST = (
    "tests/lib/test_hybrid.py",
    "tests/experiments/test_simulate.py",
    "tests/lib/test_rollout.py",
    "tests/lib/test_library_hostile.py",
    "tests/lib/test_refine.py",
    "tests/lib/test_walking.py",
    "tests/lib/test_montecarlo.py",
    "tests/lib/test_proof.py",
    "tests/experiments/test_experiment_certify_walking.py",
    "tests/experiments/test_experiment_walk.py",
    "tests/lib/test_evidence.py",
    "tests/experiments/test_rollout_grid.py",
)


def pytest_configure(config):
    missing = [f for f in LONGEST_FIRST if not (config.rootpath / f).is_file()]
    if missing:
        raise pytest.UsageError(f"tests/conftest.py: LONGEST_FIRST names no file {missing}")
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist: keep the order set below
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    """The files of ``LONGEST_FIRST`` first, in that order; the rest after them as collected."""
    rank = {f: i for i, f in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))


@pytest.fixture(scope="session")
def paper_ref():
    """The default pseudo-passive step (``pseudo_passive_step()``, 4096 RK4 steps)."""
    from jaxacro import reference

    return reference.pseudo_passive_step()


@pytest.fixture(scope="session")
def paper_mu(paper_ref):
    """μ(t) of the default step at the registry's 279 samples, shape (279, 3)."""
    from jaxacro import designs, reference

    return reference.mu_samples(paper_ref, designs.N_SAMPLES)[1]


@pytest.fixture(scope="session")
def ref_1024():
    """The default step on a 1024-step grid (``pseudo_passive_step(n_steps=1024)``)."""
    from jaxacro import reference

    return reference.pseudo_passive_step(n_steps=1024)


@pytest.fixture(scope="session")
def gait_256():
    """The default walker's gait on a 256-step RK4 grid (``solve_gait(n_steps=256)``)."""
    from jaxacro.walking import gait

    return gait.solve_gait(n_steps=256)


@pytest.fixture(scope="session")
def gait_mu(gait_256):
    """μ(t) of the 256-step gait at 100 samples, shape (100, 3)."""
    from jaxacro.walking import gait

    return gait.mu_samples(gait_256, 100)[1]
