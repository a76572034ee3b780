"""A command run in the test process (no test here): ``cli.run(module.main, argv)`` as
``python -m experiments.NAME`` would run it, without starting another Python and jax.

tests/experiments/test_hostile.py checks that every ``python -m experiments.NAME`` goes through
``cli.run`` (and runs a few as real subprocesses), so the exit status and the stderr line seen
here are those of the command line.
"""

from __future__ import annotations

import contextlib
import importlib
import io

from experiments.common import cli


def run_command(name: str, argv: list[str]) -> tuple[int, str]:
    """(exit status, stderr) of ``python -m experiments.NAME *argv``, run in this process."""
    module = importlib.import_module(f"experiments.{name}")
    cli._RUN = cli._Run()  # a fresh run record, as a new process would have
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            cli.run(module.main, list(argv))
        except SystemExit as e:
            return (0 if e.code is None else e.code), err.getvalue()
    raise AssertionError(f"cli.run({name}) returned without an exit status")
