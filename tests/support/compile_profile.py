"""A pytest plugin that counts JAX's XLA compiles and their seconds per test, to find the tests
that compile the most (docs/performance.md §5):

    python -m pytest -q -p tests.support.compile_profile tests/lib/test_hybrid.py

At the end of the session each process (each xdist worker) writes ``compile-profile-<worker>.txt``
in ``JAXACRO_COMPILE_PROFILE_DIR`` (default: the current folder): the total, then per test its
compile seconds and number of compiles (largest first), then the most compiled program names.
It reads the "Finished XLA compilation of NAME in T sec" lines that ``jax_log_compiles`` logs
(programs loaded from the persistent cache are not compiles and are not counted).
"""

from __future__ import annotations

import collections
import logging
import os
import re

import jax
import pytest

_FINISHED = re.compile(r"Finished XLA compilation of (.*) in ([0-9.eE+-]+) sec")
_LOGGERS = ("jax._src.dispatch", "jax._src.interpreters.pxla")

_current = ["<collection>"]
_per_test = collections.defaultdict(lambda: [0, 0.0])
_names = collections.Counter()


class _Count(logging.Handler):
    def emit(self, record):
        m = _FINISHED.search(record.getMessage())
        if m:
            entry = _per_test[_current[0]]
            entry[0] += 1
            entry[1] += float(m.group(2))
            _names[m.group(1)] += 1


def pytest_configure(config):
    jax.config.update("jax_log_compiles", True)
    handler = _Count(level=logging.DEBUG)
    for name in _LOGGERS:
        logger = logging.getLogger(name)
        logger.addHandler(handler)
        logger.setLevel(logging.DEBUG)
        logger.propagate = False  # the compile lines would flood the output otherwise


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _current[0] = item.nodeid
    yield
    _current[0] = "<between tests>"


def pytest_sessionfinish(session):
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    folder = os.environ.get("JAXACRO_COMPILE_PROFILE_DIR", ".")
    total_n = sum(n for n, _ in _per_test.values())
    total_s = sum(s for _, s in _per_test.values())
    lines = [f"total: {total_n} compiles, {total_s:.1f} s"]
    for test, (n, secs) in sorted(_per_test.items(), key=lambda kv: -kv[1][1]):
        lines.append(f"{secs:9.1f} s {n:6d}  {test}")
    lines += ["", "most compiled programs (count, name):"]
    lines += [f"{n:6d}  {name}" for name, n in _names.most_common(40)]
    with open(os.path.join(folder, f"compile-profile-{worker}.txt"), "w") as f:
        f.write("\n".join(lines) + "\n")
