"""The benchmark's peers (experiments/_peers.py) integrate our closed loop: they agree with
``jaxacro.rollout`` on a tiny batch (same method → same states to rounding; a different
method → agreement to its accuracy). Skipped, with the reason, without the ``bench`` extra."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from experiments import _peers as pe
from jaxacro import model
from jaxacro import reference as R
from jaxacro import rollout as ro
from tests.table1_gains import GAINS

P = model.DEFAULT_PARAMS
K = np.asarray(GAINS["h2-sampling"])


@pytest.fixture(scope="module")
def setup():
    ref = R.pseudo_passive_step(P)
    x0 = np.asarray(ro.initial_state(ref, np.array([[0.1, -0.05], [-0.08, 0.12], [0.0, 0.0]])))
    return ref, x0


def ours(ref, x0, n):
    cfg = ro.RolloutConfig(n_steps=n)
    s = ro.rollout_batch(P, ref, jnp.asarray(K), jnp.asarray(x0), cfg=cfg, save="summary")
    assert not np.any(np.asarray(s.flags.failed))
    return np.asarray(s.x_final)


def test_scalar_kernel_is_our_field(setup):
    ref, _ = setup
    k = pe.make_kernels(lambda f: f, floor=math.floor)  # the numba source, run as Python
    cs = pe.loop_constants(P, K)
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = np.asarray(ref.x[rng.integers(ref.x.shape[0])]) + rng.normal(scale=0.05, size=4)
        xr = np.asarray(ref.xi[rng.integers(ref.xi.shape[0])])
        want = np.asarray(ro.closed_loop_field(P, x, xr, K))
        np.testing.assert_allclose(k["field"](*x, *xr, cs), want, rtol=1e-12, atol=1e-9)
    # the stage table is the reference's cubic Hermite interpolant
    tab = k["stage_table"](np.asarray(ref.xi), np.asarray(ref.dxi), float(ref.T), 7)
    ts = np.linspace(0.0, float(ref.T), 15)
    want = np.array([np.asarray(R.reference_xi(ref, t)) for t in ts])
    np.testing.assert_allclose(tab, want, rtol=1e-12, atol=1e-12)


def test_operation_counts():
    ops = pe.numba_stage_ops(pe.loop_constants(P, K))
    # 1/det D, the arctan argument, its reduction, its rational P/Q, τ = (w − β)/α
    assert ops["div"] == 5
    assert 200 < ops["flops"] < 320
    import jax

    jx = jax.make_jaxpr(lambda x: ro.closed_loop_field(P, x, jnp.zeros(4), jnp.asarray(K)))(
        jnp.ones(4)
    )
    jops = pe.jaxpr_ops(jx)
    assert jops["flops"] > ops["flops"] - 50 and jops["div"] >= ops["div"]


def test_numba_loops_agree_with_our_rollout(setup):
    pytest.importorskip("numba", reason="numba is in the optional bench extra")
    ref, x0 = setup
    k = pe.numba_kernels()
    args = (np.asarray(ref.xi), np.asarray(ref.dxi), float(ref.T), 48, pe.loop_constants(P, K))
    want = ours(ref, x0, 48)
    soa = k["rk4_soa"](np.ascontiguousarray(x0), *args)
    np.testing.assert_allclose(soa, want, rtol=1e-11, atol=1e-11)  # same RK4, same grid


def test_diffrax_solvers_agree_with_our_rollout(setup):
    pytest.importorskip("diffrax", reason="diffrax is in the optional bench extra")
    ref, x0 = setup
    x, ev = pe.diffrax_solver(P, ref, K, "rk4", max_steps=65)(jnp.asarray(x0), 48)
    np.testing.assert_allclose(np.asarray(x), ours(ref, x0, 48), rtol=1e-11, atol=1e-11)
    assert np.all(np.asarray(ev) == 4 * 48 + 1)
    accurate = ours(ref, x0, 1024)
    x5, _ = pe.diffrax_solver(P, ref, K, "tsit5_adaptive")(jnp.asarray(x0), 1e-9)
    np.testing.assert_allclose(np.asarray(x5), accurate, rtol=0, atol=1e-6)
