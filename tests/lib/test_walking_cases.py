"""Hand-built cases of the multi-step walk (``jaxacro.walking.walk``) against the independent
physics of tests/support/walker_physics.py: a plant that differs from the controller's model
(its own dynamics, guard and impact), impacts that are not physical (the old stance foot does
not lift off, or the ground would pull: refused), and the peak torque over every node of a
step, the first included."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jaxacro import coords, impact, lmi, polytopes
from jaxacro import walking as Wk
from tests.support import walker_physics as wp


@pytest.fixture(scope="module")
def setup(gait_256, gait_mu):
    g, mu = gait_256, gait_mu  # solve_gait(n_steps=256), its 100 μ samples (tests/conftest.py)
    K = lmi.h2(polytopes.box(mu).vertices).require().K
    return g, np.asarray(K)


# plant ≠ model: (m, l, m_H) factors, the start's relative velocity errors, step_min [m] (None:
# the walk's default, from the model's gait), and whether the foot lands on the step_min branch
# (still below the ground when it gets that far ahead: measured 3.2 mm deep for the second case).
# The guard's height is proportional to l, so only the step_min branch tells the plant's guard
# from the model's.
MISMATCH = [
    ((0.95, 1.03, 1.08), (0.03, -0.02), None, False),
    ((1.0, 1.05, 1.0), (0.12, 0.0), 0.03, True),
]


@pytest.mark.parametrize("factors, delta, step_min, on_step_min", MISMATCH)
def test_walk_of_a_mismatched_plant_matches_scipy(setup, factors, delta, step_min, on_step_min):
    """The state moves with the plant's dynamics, lands on the plant's guard and goes through the
    plant's impact, while the controller, its clock and the reference are the model's. One step
    against solve_ivp (DOP853, tol 1e-10) with event location (measured for the first case: t_c
    within 2e-9 s, x⁺ within 1.1e-8)."""
    g, K = setup
    w = g.walker
    fm, fl, fh = factors
    plant = dataclasses.replace(w, m=w.m * fm, l=w.l * fl, m_H=w.m_H * fh)
    x0 = np.asarray(g.x0) * np.array([1, 1, 1 + delta[0], 1 + delta[1]])
    cfg = Wk.WalkConfig(n_per_step=256, max_steps=1, step_min=step_min)
    r = Wk.walk(g, K, jnp.asarray(x0), None, cfg, plant)
    assert int(r.steps_survived) == 1 and all(int(f) == -1 for f in r.flags)
    to_xi = jax.jit(lambda x: coords.to_xi(w, x))
    f = wp.tracking_field(w, np.asarray(g.w_coeffs), K, to_xi, None, plant=plant)
    sm = float(impact.default_step_min(w, g.a)) if step_min is None else step_min
    x_ref0, t_end = np.asarray(g.x0), 1.5 * g.T
    xs, tcs, xms, why = wp.hybrid_walk(plant, f, x0, x_ref0, t_end, sm, 1, 1e-10, 1e-10)
    assert why == "ok", why
    depth = -wp.swing_foot(plant, xms[0][:2])[1]
    assert (depth > 1e-3) == on_step_min  # the case
    np.testing.assert_allclose(float(r.landing_depth[0]), max(depth, 0.0), rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(r.t_touchdown), tcs, rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(r.x_plus[1]), xs[1], rtol=0, atol=1e-6)
    # the case tells the plant from the model: the model's impact at the same x⁻ lands elsewhere
    model_impact = wp.impact_conservation(w, xms[0])
    assert np.max(np.abs(model_impact - xs[1])) > 1e-3


# Two touchdowns within the first RK4 step (h = T/256 ≈ 2 ms), each failing one of the impact's
# two conditions (docs/walking.md §2), found by a scan over pre-impact states:
# - NO_LIFT_OFF: (q1, q2) = (0.4, π − 0.8 − 0.005), q̇ = (0, 12) rad/s; the swing foot 0.5 mm up,
#   coming down at 1.2 m/s, 19 cm ahead. The ground pushes up (F_y ≈ +0.34 N s) but the old
#   stance foot would move into the ground (ẏ_f⁺ ≈ −0.10 m/s).
# - NO_PUSH: (0.7, π − 1.4 − 0.005), q̇ = (−5, 12) rad/s; 32 cm ahead. The old stance foot lifts
#   (ẏ_f⁺ ≈ +0.17 m/s) but the ground would have to pull the new one down (F_y ≈ −3.6 N s).
NO_LIFT_OFF = np.array([0.4, np.pi - 0.8 - 0.005, 0.0, 12.0])
NO_PUSH = np.array([0.7, np.pi - 1.4 - 0.005, -5.0, 12.0])


@pytest.mark.parametrize("x0, push_up, lifts", [(NO_LIFT_OFF, True, False), (NO_PUSH, False, True)])
def test_an_impact_that_is_not_physical_is_refused(setup, x0, push_up, lifts):
    g, K = setup
    w = g.walker

    def passive(t, x):  # the walk below runs with |τ| ≤ 1e-9 Nm
        return np.concatenate([x[2:], wp.ddq(w, x, 0.0)])

    def height(t, x):
        return wp.swing_foot(w, x[:2])[1]

    height.terminal, height.direction = True, -1
    sol = solve_ivp(passive, (0.0, 0.01), x0, events=height, rtol=1e-12, atol=1e-12)
    (x_minus,) = sol.y_events[0]
    assert wp.swing_foot(w, x_minus[:2])[0] > 0.1  # well past step_min: a touchdown
    F, v_old_foot = wp.impact_forces(w, x_minus, wp.impact_conservation(w, x_minus))
    assert (F[1] > 0.3) == push_up and (v_old_foot[1] > 0.09) == lifts  # the case, by margins
    assert (F[1] < -3) != push_up and (v_old_foot[1] < -0.09) != lifts
    r = Wk.walk(g, K, jnp.asarray(x0), 1e-9, Wk.WalkConfig(n_per_step=256, max_steps=2))
    assert int(r.flags.bad_impact) == 0 and not bool(r.completed[0])
    assert int(r.steps_survived) == 0 and int(r.flags.no_touchdown) == -1
    assert int(r.flags.fell) == -1 and int(r.flags.singular) == -1
    np.testing.assert_array_equal(np.asarray(r.x_plus[1]), x0)  # frozen, not impacted


def test_peak_torque_counts_every_node_including_the_first(setup):
    """peak_tau[n] = max |τ| over the step's nodes, node 0 (the post-impact state) included:
    a start with a large velocity error has its largest torque there. Against numpy: τ(x0) from
    walker_physics (the torque that makes dξ4/dt = w_ref(0) + K e(0)), and the max over the
    recorded nodes."""
    g, K = setup
    w = g.walker
    x0 = np.asarray(g.x0) * np.array([1, 1, 1.25, 0.8])
    cfg = Wk.WalkConfig(n_per_step=256, max_steps=2, record_nodes=True)
    r = Wk.walk(g, K, jnp.asarray(x0), None, cfg)
    e0 = np.asarray(coords.to_xi(w, x0)) - np.asarray(coords.to_xi(w, np.asarray(g.x0)))
    tau0 = wp.tau_for_w(w, x0, wp.w_ref(np.asarray(g.w_coeffs), 0.0) + K @ e0)
    tau = np.abs(np.asarray(r.nodes.tau)) * np.asarray(r.nodes.active)
    np.testing.assert_allclose(tau[0, 0], abs(tau0), rtol=1e-9, atol=0)
    # the case: the first node holds the peak (measured 4.316 Nm, the next node 4.183 Nm)
    assert abs(tau0) > 1.02 * np.max(tau[0, 1:])
    np.testing.assert_allclose(np.asarray(r.peak_tau), np.max(tau, axis=1), rtol=1e-12, atol=0)


def test_a_fall_is_flagged_where_the_stance_leg_passes_the_horizontal(setup):
    """From the gait's start with q̇ = (−3, 0) rad/s and no torque (|τ| ≤ 1e-9 Nm) the walker
    falls backwards: solve_ivp (DOP853, tol 1e-10, the event |q1| = π/2) finds the fall at
    t ≈ 0.244 s, before any touchdown. The walk flags it at step 0, on the RK4 step that holds
    that time (its nodes are recorded up to the first with |q1| ≥ π/2)."""
    g, _ = setup
    w = g.walker
    x0 = np.array([*np.asarray(g.x0[:2]), -3.0, 0.0])

    def passive(t, x):
        return np.concatenate([x[2:], wp.ddq(w, x, 0.0)])

    def fell(t, x):
        return np.pi / 2 - abs(x[0])

    def height(t, x):
        return wp.swing_foot(w, x[:2])[1]

    fell.terminal = True
    sol = solve_ivp(passive, (0.0, 0.75), x0, events=[fell, height], rtol=1e-10, atol=1e-10)
    (t_fell,) = sol.t_events[0]
    assert sol.t_events[1].size == 0  # no touchdown before
    cfg = Wk.WalkConfig(n_per_step=256, max_steps=1, record_nodes=True)
    r = Wk.walk(g, np.zeros(4), jnp.asarray(x0), 1e-9, cfg)
    assert int(r.flags.fell) == 0 and int(r.steps_survived) == 0
    assert all(int(f) == -1 for f in r.flags[1:])
    h = g.T / cfg.n_per_step
    last = int(np.sum(np.asarray(r.nodes.active[0]))) - 1  # the node where the fall is seen
    assert (last - 1) * h < t_fell <= last * h
