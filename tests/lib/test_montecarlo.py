"""Monte-Carlo sweeps (jaxacro.montecarlo; the command: tests/experiments/)."""

import jax
import numpy as np
import pytest

from jaxacro import montecarlo as mc
from jaxacro import reference as R
from jaxacro import rollout as ro
from jaxacro.model import DEFAULT_PARAMS, theta
from tests.support.table1_gains import GAINS

# An H2-sampling-like gain (u = K e) of the default step; the sweeps' logic does not depend on
# which stabilising gain is used, and this keeps the tests free of LMI solves.
K_TEST = np.array(GAINS["h2-sampling"])
N_STEPS = 128
CFG = ro.MONTE_CARLO.replace(n_steps=N_STEPS)  # the sweeps' settings on a short grid


@pytest.fixture(scope="module")
def ref(ref_1024):
    return ref_1024  # R.pseudo_passive_step(n_steps=1024) (tests/conftest.py)


def test_draw_is_deterministic_within_spans_and_independent_of_options():
    a = mc.draw(500, seed=3, dq_span=0.2, q_span=0.05, mismatch=0.1)
    b = mc.draw(500, seed=3, dq_span=0.2, q_span=0.05, mismatch=0.1)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)
    assert np.max(np.abs(a.delta_dq)) <= 0.2 and np.max(np.abs(a.delta_dq)) > 0.19
    assert np.max(np.abs(a.delta_q)) <= 0.05
    assert np.max(np.abs(a.plant_rel)) <= 0.1 and np.max(np.abs(a.plant_rel)) > 0.09
    # the velocity errors of a seed do not depend on the other options
    c = mc.draw(500, seed=3)
    np.testing.assert_array_equal(c.delta_dq, a.delta_dq)
    assert not np.any(c.delta_q) and not np.any(c.plant_rel)
    assert not np.array_equal(mc.draw(500, seed=4).delta_dq, a.delta_dq)


def test_draw_rejects_bad_input():
    with pytest.raises(ValueError, match="positive integer"):
        mc.draw(0, seed=0)
    with pytest.raises(ValueError, match="non-negative"):
        mc.draw(4, seed=0, dq_span=-0.1)
    with pytest.raises(ValueError, match="below 50%"):
        mc.draw(4, seed=0, mismatch=0.6)


def test_perturbed_params_within_pct():
    s = mc.draw(1000, seed=1, mismatch=0.05)
    p = mc.perturbed_params(DEFAULT_PARAMS, s.plant_rel)
    for i, f in enumerate(mc.PERTURBED_FIELDS):
        v = np.asarray(getattr(p, f))
        nom = getattr(DEFAULT_PARAMS, f)
        assert v.shape == (1000,)
        assert np.all(np.abs(v / nom - 1) <= 0.05 + 1e-15)
        np.testing.assert_allclose(v, nom * (1 + s.plant_rel[:, i]), rtol=1e-15)
    np.testing.assert_array_equal(np.asarray(p.g), DEFAULT_PARAMS.g)
    th = theta(p)
    assert np.all(th.theta1 * th.theta2 > th.theta3**2)  # D(q) ≻ 0: a physical plant


def test_single_trajectory_equals_rollout(ref):
    s = mc.draw(1, seed=7, dq_span=0.2)
    o = mc.evaluate(DEFAULT_PARAMS, ref, K_TEST, s, u_max=10.0, cfg=CFG)
    x0 = mc.initial_states(ref, s)[0]
    np.testing.assert_allclose(
        x0[2:], np.asarray(ref.x[0, 2:]) * (1 + s.delta_dq[0]), rtol=1e-15, atol=0
    )
    # what experiments.simulate runs: one rollout, saturation switches located
    tr = ro.rollout(
        DEFAULT_PARAMS, ref, K_TEST, x0, cfg=ro.SIMULATION.replace(n_steps=N_STEPS), u_max=10.0
    )
    x_ref_T = np.asarray(R.reference_state(ref, ref.T))
    np.testing.assert_allclose(o.peak_tau[0], np.max(np.abs(np.asarray(tr.tau))), rtol=1e-12)
    np.testing.assert_allclose(
        o.final_error[0], np.max(np.abs(np.asarray(tr.x[-1]) - x_ref_T)), rtol=1e-12
    )
    np.testing.assert_allclose(o.e_final[0], np.linalg.norm(np.asarray(tr.e[-1])), rtol=1e-12)
    np.testing.assert_allclose(o.e0[0], np.linalg.norm(np.asarray(tr.e[0])), rtol=1e-12)
    x0_err = np.max(np.abs(x0 - np.asarray(R.reference_state(ref, 0.0))))
    np.testing.assert_allclose(o.x0_error[0], x0_err, rtol=1e-12)
    assert o.success[0] == (not bool(tr.flags.failed) and o.final_error[0] <= x0_err + 1e-6)
    assert o.singular[0] == bool(tr.flags.singular) and o.fell[0] == bool(tr.flags.fell)
    sat = np.mean(np.abs(np.asarray(tr.tau)) >= 10.0 * (1 - 1e-12))
    np.testing.assert_allclose(o.sat_fraction[0], sat, rtol=0, atol=0)


def test_mismatched_sweep_equals_each_plants_rollout(ref):
    """With plant mismatch (±3%), each trajectory of the sweep is the rollout of its own
    perturbed plant under the nominal controller; unsaturated, its peak |τ| is the max over every
    node, here at node 0 (the initial error is largest there: measured 5–6% above any other)."""
    s = mc.draw(3, seed=2, dq_span=0.2, mismatch=0.03)
    o = mc.evaluate(DEFAULT_PARAMS, ref, K_TEST, s, u_max=None, cfg=CFG)
    plants = mc.perturbed_params(DEFAULT_PARAMS, s.plant_rel)
    x0 = mc.initial_states(ref, s)
    x_ref_T = np.asarray(R.reference_state(ref, ref.T))
    for j in range(3):
        plant = jax.tree.map(lambda v: v[j], plants)
        tr = ro.rollout(plant, ref, K_TEST, x0[j], cfg=CFG, ctrl=DEFAULT_PARAMS)
        nominal = ro.rollout(DEFAULT_PARAMS, ref, K_TEST, x0[j], cfg=CFG)
        tau = np.abs(np.asarray(tr.tau))
        assert np.argmax(tau) == 0 and tau[0] > 1.02 * np.max(tau[1:])  # the case
        np.testing.assert_allclose(o.peak_tau[j], np.max(tau), rtol=1e-12, atol=0)
        fin = np.max(np.abs(np.asarray(tr.x[-1]) - x_ref_T))
        np.testing.assert_allclose(o.final_error[j], fin, rtol=1e-10, atol=0)
        fin_nominal = np.max(np.abs(np.asarray(nominal.x[-1]) - x_ref_T))
        assert abs(fin - fin_nominal) > 1e-4 * fin  # the case tells the plant from the model


def test_saturated_fraction_counts_the_nodes_at_the_limit(ref):
    """At u_max = 5 Nm (unsaturated peaks of these starts: 7–26 Nm) the sweep's sat_fraction is
    the fraction of the rollout's nodes whose |τ| is at the limit (the clipped torque equals
    ±u_max exactly), counted here with numpy."""
    s = mc.draw(2, seed=2, dq_span=0.2)
    o = mc.evaluate(DEFAULT_PARAMS, ref, K_TEST, s, u_max=5.0, cfg=CFG)
    x0 = mc.initial_states(ref, s)
    for j in range(2):
        tau = np.abs(
            np.asarray(ro.rollout(DEFAULT_PARAMS, ref, K_TEST, x0[j], cfg=CFG, u_max=5.0).tau)
        )
        assert np.max(tau) == 5.0  # clipped to the limit exactly
        frac = np.mean(tau == 5.0)
        assert frac > 0.01  # the case: saturation is active
        np.testing.assert_allclose(o.sat_fraction[j], frac, rtol=1e-14, atol=0)


def test_zero_errors_zero_mismatch_succeed(ref):
    s = mc.draw(3, seed=0, dq_span=0.0, q_span=0.0, mismatch=0.0)
    for u_max in (None, 10.0):
        o = mc.evaluate(
            DEFAULT_PARAMS, ref, K_TEST, s, u_max=u_max, cfg=CFG.replace(locate_switches=False)
        )
        st = mc.statistics(o)
        assert st.success_rate == 1.0 and st.flagged == 0.0
        assert np.all(o.final_error < 1e-6) and np.all(o.e0 < 1e-12)
        assert st.peak_tau["max"] < 1.0  # the pseudo-passive torque, about 0.63 Nm


def test_chunking_does_not_change_results(ref):
    s = mc.draw(7, seed=11, dq_span=0.2, mismatch=0.03)
    a = mc.evaluate(DEFAULT_PARAMS, ref, K_TEST, s, cfg=CFG, chunk=3)
    b = mc.evaluate(DEFAULT_PARAMS, ref, K_TEST, s, cfg=CFG, chunk=7)
    for u, v in zip(a, b):
        np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-14)
    calls = []
    mc.evaluate(
        DEFAULT_PARAMS,
        ref,
        K_TEST,
        s,
        cfg=CFG,
        chunk=3,
        progress=lambda d, n: calls.append((d, n)),
    )
    assert calls == [(3, 7), (6, 7), (7, 7)]


def test_mismatch_path_reduces_to_nominal(ref):
    """Plants perturbed by 1e-13 (batched-plant path) match the nominal plant (shared path)."""
    s = mc.draw(4, seed=5, dq_span=0.2)
    tiny = s._replace(plant_rel=np.full_like(s.plant_rel, 1e-13))
    a = mc.evaluate(DEFAULT_PARAMS, ref, K_TEST, s, cfg=CFG)
    b = mc.evaluate(DEFAULT_PARAMS, ref, K_TEST, tiny, cfg=CFG)
    ok = ~(a.singular | a.fell | a.nonfinite)
    assert ok.any()
    np.testing.assert_allclose(a.final_error[ok], b.final_error[ok], rtol=1e-8)
    np.testing.assert_allclose(a.peak_tau[ok], b.peak_tau[ok], rtol=1e-8)


def test_statistics_of_a_hand_made_outcome():
    f = np.array([False, False, True, False])
    o = mc.Outcome(
        peak_tau=np.array([1.0, 2.0, 99.0, 3.0]),
        final_error=np.array([0.1, 0.2, 9.0, 0.3]),
        x0_error=np.array([0.2, 0.1, 1.0, 0.3]),
        e0=np.array([1.0, 1.0, 1.0, 0.0]),
        e_final=np.array([0.1, 0.9, 5.0, 0.0]),
        sat_fraction=np.array([0.0, 0.5, 1.0, 0.25]),
        singular=f,
        nonfinite=np.zeros(4, bool),
        fell=np.zeros(4, bool),
        success=np.array([True, False, False, True]),
    )
    st = mc.statistics(o)
    assert st.n == 4 and st.success_rate == 0.5 and st.flagged == 0.25
    assert st.flags == {"singular": 0.25, "nonfinite": 0.0, "fell": 0.0}
    assert st.peak_tau["max"] == 3.0 and st.peak_tau["mean"] == 2.0
    assert st.error_ratio["max"] == pytest.approx(0.9)  # e0 = 0 and the flagged case left out
    assert st.sat_fraction["mean"] == pytest.approx(0.25)
