"""tests/experiments: the session fixtures of tests/conftest.py, here the experiments' own cached
objects (the same calls: ``pseudo_passive_step()``, ``solve_gait(n_steps=256)``), so that the
commands run in-process (tests/support/run_cli.py) reuse them instead of solving them again."""

import pytest


@pytest.fixture(scope="session")
def paper_ref():
    """The default pseudo-passive step, ``experiments.common.reference(DEFAULT_PARAMS)``."""
    from experiments import common as C
    from jaxacro.model import DEFAULT_PARAMS

    return C.reference(DEFAULT_PARAMS)


@pytest.fixture(scope="session")
def gait_256():
    """The default walker's 256-step gait, ``experiments.common.walk.default_gait(256)``."""
    from experiments.common import walk

    return walk.default_gait(256)
