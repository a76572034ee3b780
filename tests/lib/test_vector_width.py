"""The same results with XLA:CPU's 512-bit vectors (``--xla_cpu_prefer_vector_width=512``) as
with its default 256-bit ones: the reference step, its ξ_ref nodes and a short graded DOP853
batch (the fast path), each computed in a fresh process with and without the flag.

XLA's own vectorised ``atan`` gives wrong lanes in its 512-bit build (``coords._arctan``), which
made every ξ_ref node, and so every rollout, differ.
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

FLAG = "--xla_cpu_prefer_vector_width=512"
ROOT = Path(__file__).resolve().parents[2]

# run in a fresh interpreter: XLA reads XLA_FLAGS once, when the backend starts
SCRIPT = r"""
import sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from jaxacro import model, reference, rollout as ro
sys.path.insert(0, "tests")
from tests.support.table1_gains import GAINS

P = model.DEFAULT_PARAMS
ref = reference.pseudo_passive_step(P, n_steps=1024)
K = np.asarray(GAINS["h2-sampling"])
g = np.linspace(-0.1, 0.1, 4)
x0s = ro.initial_state(ref, np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2))
cfg = ro.RolloutConfig(n_steps=8, method="dop853", grading=5.0)
tr = ro.rollout_batch(P, ref, K, x0s, cfg=cfg, save="trajectory")
np.savez(
    sys.argv[1],
    sigma0=ref.sigma0,
    xi_ref=np.asarray(ref.xi),
    x=np.asarray(tr.x),
    e=np.asarray(tr.e),
    tau=np.asarray(tr.tau),
)
"""


def _has_avx512f() -> bool:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(ln.startswith("flags") and "avx512f" in ln.split() for ln in text.splitlines())


def _start(out: Path, flags: str | None) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.pop("JAXACRO_FASTMATH", None)
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    if flags is not None:
        env["XLA_FLAGS"] = flags
    return subprocess.Popen(
        [sys.executable, "-c", SCRIPT, str(out)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _wait(proc: subprocess.Popen, what: str) -> None:
    log, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, f"the rollout {what} failed:\n{log[-3000:]}"


def test_512_bit_vectors_give_the_default_results(tmp_path):
    if not _has_avx512f():
        print("skipped: this CPU has no AVX-512 (avx512f), so there is no 512-bit build to compare")
        pytest.skip("the CPU has no avx512f: XLA's 512-bit vectors cannot be compared")
    paths = {"default": tmp_path / "default.npz", "512": tmp_path / "w512.npz"}
    procs = {"default": _start(paths["default"], None), "512": _start(paths["512"], FLAG)}
    _wait(procs["default"], "without XLA_FLAGS")
    _wait(procs["512"], f"with XLA_FLAGS={FLAG}")
    base, w512 = np.load(paths["default"]), np.load(paths["512"])
    assert base.files == w512.files
    for name in base.files:
        assert np.all(np.isfinite(base[name])), name
        np.testing.assert_allclose(w512[name], base[name], rtol=1e-13, atol=1e-13, err_msg=name)
