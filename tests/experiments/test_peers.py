"""The benchmark's peers (experiments/common/peers.py) integrate our closed loop: they agree with
``jaxacro.rollout`` on a tiny batch (same method → same states to rounding; a different
method → agreement to its accuracy). Skipped, with the reason, without the ``bench`` extra."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from experiments.common import peers as pe
from jaxacro import model
from jaxacro import reference as R
from jaxacro import rollout as ro
from tests.support.table1_gains import GAINS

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


# --------------------------------------------------------------------------------------------
# The walking peers (experiments/common/walk_peers.py): the hybrid closed loop of jaxacro.walking


@pytest.fixture(scope="module")
def walk_setup():
    from jaxacro import lmi, polytopes
    from jaxacro.walking import gait as G

    g = G.solve_gait(n_steps=256)  # the grid of tests/lib/test_walking.py
    _, mu = G.mu_samples(g, 100)
    K = np.asarray(lmi.h2(polytopes.box(mu).vertices).require().K)
    x0s = np.asarray(g.x0) * np.array([[1, 1, 1, 1], [1, 1, 1.05, 0.97]])  # δ = 0, (0.05, −0.03)
    return g, K, x0s


WALK_STEPS = 3


@pytest.fixture(scope="module")
def walk_ref(walk_setup):
    """scipy DOP853 (rtol 1e-12) with the SPEC guard as a terminal event, unsaturated."""
    from experiments.common import walk_peers as wp

    g, K, x0s = walk_setup
    d = wp.WalkData(g, K)
    return d, wp.scipy_walks(d, x0s, WALK_STEPS, 1e-12)[:2]


def test_walk_kernels_are_jaxacro_closed_loop(walk_setup):
    """The peers' field, guard and impact map (plain Python, independent code) against
    jaxacro.walking's controller and model.dynamics, and impact.impact_full."""
    import jax.numpy as jnp

    from experiments.common import walk_peers as wp
    from jaxacro import walking as Wk
    from jaxacro.model import dynamics
    from jaxacro.walking import impact as I

    g, K, _ = walk_setup
    k = wp.python_kernels()
    rng = np.random.default_rng(3)
    for u in (None, 1.0):
        d = wp.WalkData(g, K, u)
        for _ in range(6):
            t = rng.uniform(0.0, 1.4 * g.T)  # also on the continuation past T
            x = np.asarray(g.x[rng.integers(300)]) * (1 + rng.uniform(-0.2, 0.2, 4))
            tau = Wk.controller_torque(g, jnp.asarray(K), x, t, np.inf if u is None else u)
            want = np.asarray(dynamics(g.walker, x, tau))
            got = k["field"](t, *x, d.cs, d.xi, d.dxi, d.hg, d.t_end, d.wc)
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-10)
            xm = np.asarray(g.x[256]) * (1 + rng.uniform(-0.05, 0.05, 4))
            r = I.impact_full(g.walker, jnp.asarray(xm))
            got = k["impact"](*xm, d.ws)
            np.testing.assert_allclose(got[:4], np.asarray(r.x_plus), rtol=0, atol=1e-12)
            assert got[4] == pytest.approx(float(r.impulse[1]), abs=1e-12)
            assert got[5] == pytest.approx(float(r.lift_off[1]), abs=1e-12)
            q = xm[:2]
            h = float(I.swing_height(g.walker, q))
            xsw = float(I.swing_ahead(g.walker, q))
            assert k["guard"](*q, d.cs[12], d.step_min) == pytest.approx(max(h, d.step_min - xsw))
    assert wp.WalkData(g, K).step_min == pytest.approx(0.1 * 2 * 0.25 * np.sin(g.a))
    with pytest.raises(wp.InputError):
        wp.WalkData(g, K, step_min=1.0)


def test_scipy_reference_against_jaxacro_walk(walk_setup, walk_ref):
    """On starts where the old and the SPEC guard agree (checked), jaxacro's fine-step walk
    (old guard) lands where the scipy reference (SPEC guard) does."""
    import jax.numpy as jnp

    from experiments.common import walk_peers as wp
    from jaxacro import walking as Wk

    g, K, x0s = walk_setup
    d, (xr, tr) = walk_ref
    assert np.all(np.isfinite(tr))
    assert all(wp.guards_agree(d, xr[i], tr[i]) for i in range(len(x0s)))
    cfg = Wk.WalkConfig(n_per_step=512, max_steps=WALK_STEPS)
    r = Wk.walk_batch(g, jnp.asarray(K), jnp.asarray(x0s), None, cfg)
    dt, dx = wp.walk_errors(np.asarray(r.x_plus), np.asarray(r.t_touchdown), xr, tr)
    assert dt < 1e-9 and dx < 1e-8


def test_scipy_and_numba_walks_against_the_reference(walk_setup, walk_ref):
    pytest.importorskip("numba", reason="numba is in the optional bench extra")
    from experiments.common import walk_peers as wp

    g, K, x0s = walk_setup
    d, ref = walk_ref
    got = wp.scipy_walks(d, x0s, WALK_STEPS, 1e-9)[:2]
    dt, dx = wp.walk_errors(*got, *ref)
    assert dt < 1e-8 and dx < 1e-7
    k = wp.numba_kernels()["walk_rk4"]
    args = (d.cs, d.ws, d.xi, d.dxi, d.hg, d.t_end, d.wc, d.T)
    errs = []
    for n in (128, 256):
        xp, tc, ev = k(np.ascontiguousarray(x0s), WALK_STEPS, n, *args)
        errs.append(wp.walk_errors(xp, tc, *ref))
        assert np.all(ev > 4 * n * WALK_STEPS * 0.5)  # at least half a T per step
    assert errs[1][0] < 1e-7 and errs[1][1] < 1e-6
    assert errs[1][0] < errs[0][0] / 4  # fourth order: 2x the steps, ~16x smaller
    # saturated (±1.2 Nm, where the reference's own torque saturates): RK4 across the kinks
    ds = wp.WalkData(g, K, 1.2)
    ref_s = wp.scipy_walks(ds, x0s, WALK_STEPS, 1e-12)[:2]
    xp, tc, _ = k(np.ascontiguousarray(x0s), WALK_STEPS, 256, *(ds.cs, *args[1:]))
    dt, dx = wp.walk_errors(xp, tc, *ref_s)
    assert dt < 1e-5 and dx < 1e-4
    assert wp.walk_errors(xp, tc, *ref)[0] > max(10 * dt, 1e-6)  # the limit changed the walk


def test_diffrax_walk_against_the_reference(walk_setup, walk_ref):
    pytest.importorskip("diffrax", reason="diffrax is in the optional bench extra")
    import jax.numpy as jnp

    from experiments.common import walk_peers as wp

    g, K, x0s = walk_setup
    d, ref = walk_ref
    fn = wp.diffrax_walker(g, K, WALK_STEPS, d.step_min)
    xp, tc, ns = fn(jnp.asarray(x0s), 1e-10, np.inf)
    dt, dx = wp.walk_errors(np.asarray(xp), np.asarray(tc), *ref)
    assert dt < 1e-8 and dx < 1e-7
    assert np.all(np.asarray(ns) > 10 * WALK_STEPS)


def test_walk_errors_and_agreement():
    from experiments.common import walk_peers as wp

    x = np.zeros((1, 3, 4))
    t = np.full((1, 2), 0.5)
    assert wp.walk_errors(x, t, x + 1e-3, t + 2e-3) == pytest.approx((2e-3, 1e-3))
    xf, tf = x.copy(), t.copy()
    xf[0, 2], tf[0, 1] = np.nan, np.nan  # one side fails a step earlier: no agreement
    assert wp.walk_errors(xf, tf, x, t) == (np.inf, np.inf)
    assert wp.walk_errors(xf, tf, xf, tf) == (0.0, 0.0)
    with pytest.raises(wp.SolverError):
        wp.require_agreement("p", (x + 1e-3, t), (x, t), 1e-6, 1e-6)
