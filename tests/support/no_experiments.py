"""A pytest plugin that makes ``experiments`` unimportable, so that tests/lib is seen to need
only jaxacro (and the helpers of tests/support that import only jaxacro):

    python -m pytest -q -p tests.support.no_experiments tests/lib

Any ``import experiments`` (or of one of its modules) then fails with ModuleNotFoundError.
tests/experiments/test_layout.py collects tests/lib this way (every module imported) and checks
the imports inside functions by parsing them.
"""

from __future__ import annotations

import importlib.abc
import sys


class _NoExperiments(importlib.abc.MetaPathFinder):
    """Refuses ``experiments`` and ``experiments.*``; leaves every other name to the finders."""

    def find_spec(self, name, path=None, target=None):
        if name == "experiments" or name.startswith("experiments."):
            raise ModuleNotFoundError(
                f"{name!r} is blocked (tests/lib imports only jaxacro)", name=name
            )
        return None


for _name in [m for m in sys.modules if m == "experiments" or m.startswith("experiments.")]:
    del sys.modules[_name]
sys.meta_path.insert(0, _NoExperiments())
