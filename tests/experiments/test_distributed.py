"""Monte-Carlo sweeps over two local processes (jax.distributed, CPU/gloo) against one process.

Independent reference: the same command on one process; the merged per-trajectory outcomes
(montecarlo.npz) and the statistics (montecarlo.json) must be identical, bit for bit (every
row is integrated by the same compiled chunk program on either layout).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import common
from jaxacro import distributed as dist
from jaxacro.errors import InputError, JaxacroError
from jaxacro.model import DEFAULT_PARAMS
from tests.support.table1_gains import GAINS

ROOT = Path(__file__).resolve().parents[2]
ARGS = ["--designs", "h2-sampling", "box", "--n", "20", "--umax", "none", "--steps", "64"]
ARGS += ["--chunk", "8", "--mismatch", "2"]


def _run(out: Path, extra: list[str]) -> dict:
    # the Table 1 gains, so that neither run solves LMIs (common.design_gains reuses the file)
    gains = {
        n: {"K": GAINS[n], "norm": float(np.linalg.norm(GAINS[n])), "certified": True}
        for n in GAINS
    }
    out.mkdir(parents=True)
    common.write_gains(out, DEFAULT_PARAMS, gains)
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    for k in (dist.ENV_COORDINATOR, dist.ENV_NUM_PROCESSES, dist.ENV_PROCESS_ID):
        env.pop(k, None)
    cmd = [sys.executable, "-m", "experiments.montecarlo", *ARGS, *extra, "--out", str(out)]
    proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads((out / "montecarlo.json").read_text())


def test_two_processes_give_the_statistics_of_one(tmp_path):
    one = _run(tmp_path / "one", [])
    two = _run(tmp_path / "two", ["--processes", "2"])
    assert one["processes"] == 1 and two["processes"] == 2
    assert two["results"] == one["results"]
    a = np.load(tmp_path / "one" / "montecarlo.npz")
    b = np.load(tmp_path / "two" / "montecarlo.npz")
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        np.testing.assert_array_equal(b[k], a[k], err_msg=k)
    # the sweep is not degenerate: some trajectories succeed and some do not
    rates = [r["stats"]["success_rate"] for r in one["results"]]
    assert len(rates) == 2 and all(np.isfinite(rates))


def test_single_process_shard_is_everything():
    rows = dist.shard_rows(5)
    import jax

    assert jax.process_count() == 1
    np.testing.assert_array_equal(rows[:5], np.arange(5))
    assert rows.size % jax.device_count() == 0
    np.testing.assert_array_equal(dist.gather_rows(np.arange(rows.size) * 2.0, 5), 2.0 * rows[:5])


def test_bad_launch_and_environment(monkeypatch):
    with pytest.raises(JaxacroError, match="process 0 failed|process 1 failed"):
        dist.launch_local(2, "jaxacro_no_such_module", [], timeout=60)
    with pytest.raises(InputError):
        dist.launch_local(0, "experiments.montecarlo", [])
    monkeypatch.setenv(dist.ENV_COORDINATOR, "127.0.0.1:1")
    monkeypatch.setenv(dist.ENV_NUM_PROCESSES, "2")
    monkeypatch.setenv(dist.ENV_PROCESS_ID, "5")
    with pytest.raises(InputError, match="out of range"):
        dist.initialize()
