"""The periodic gait (re-checked with scipy and an independent impact map), μ(t) along it, and
the Poincaré return map: its fixed point, an independent re-integration, ρ three ways."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import simpson, solve_ivp

from jaxacro import coords, errordyn, lmi, polytopes
from jaxacro.errors import ReferenceStepError
from jaxacro.walking import gait as G
from jaxacro.walking import poincare as P
from tests.support import walker_physics as wp

N_STEPS = 256


@pytest.fixture(scope="module")
def gait(gait_256):
    assert gait_256.n_step == N_STEPS
    return gait_256  # G.solve_gait(n_steps=N_STEPS) (tests/conftest.py)


@pytest.fixture(scope="module")
def gain(gait, gait_mu):
    mu = gait_mu  # G.mu_samples(gait, 100)[1]
    res = lmi.h2(polytopes.box(mu).vertices)
    assert res.ok
    return res.K


def test_gait_is_periodic_on_an_independent_integrator(gait):
    w, c = gait.walker, np.asarray(gait.w_coeffs)
    x0 = np.asarray(gait.x0)
    sol = solve_ivp(wp.gait_field(w, c), (0.0, gait.T), x0, method="DOP853", rtol=1e-12, atol=1e-12)
    xT = sol.y[:, -1]
    # the gait was solved on RK4 with T/256 steps: its global error is about 2e-8 here
    np.testing.assert_allclose(xT[:2], [gait.a, np.pi - 2 * gait.a], rtol=0, atol=1e-7)
    np.testing.assert_allclose(wp.impact_conservation(w, xT), x0, rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(gait.x[G.step_index(gait)]), xT, rtol=0, atol=1e-7)


def test_gait_physics(gait):
    d = G.diagnostics(gait)
    assert d["periodicity_residual"] < 1e-11
    assert d["impulse"]["Fy"] > 0 and d["lift_off_speed"] > 0  # a consistent impact
    assert d["swing_foot_speed_down"] > 0 and not d["early_touchdown"]
    assert d["in_lemma_region"] and d["s_min"] > 0.1
    assert 0 <= d["scuff_depth"] < 5e-3
    # the hip's work ∫ τ dq2 (Simpson on the grid) replaces the energy lost at the impact
    n = G.step_index(gait)
    power = np.asarray(gait.tau[: n + 1] * gait.x[: n + 1, 3])
    work = simpson(power, x=np.asarray(gait.t[: n + 1]))
    np.testing.assert_allclose(work, d["impact_energy_loss"], rtol=1e-7)
    np.testing.assert_allclose(d["energy_injected"], d["impact_energy_loss"], rtol=1e-9)
    assert d["impact_energy_loss"] > 0


def test_mu_along_gait_closed_form_equals_autodiff(gait):
    w = gait.walker
    xs = jax.vmap(lambda t: G.gait_state(gait, t))(jnp.linspace(0.0, gait.T, 7))
    closed = jax.jit(jax.vmap(lambda x: errordyn.mu(w, x)))(xs)
    auto = jax.jit(jax.vmap(lambda x: errordyn.mu_autodiff(w, x)))(xs)
    np.testing.assert_allclose(closed, auto, rtol=1e-9, atol=1e-10)


def test_hermite_grid_matches_the_reference_ode(gait):
    # between nodes: one RK4 step of half a node spacing from a node
    h = float(gait.t[1] - gait.t[0])
    i = 100
    field = G.reference_field(gait.walker, gait.w_coeffs)
    from jaxacro.integrators import rk4_step

    x_half = rk4_step(field, gait.x[i], gait.t[i], h / 2)
    np.testing.assert_allclose(G.gait_state(gait, gait.t[i] + h / 2), x_half, rtol=0, atol=1e-9)
    xi = coords.to_xi(gait.walker, x_half)
    np.testing.assert_allclose(G.gait_xi(gait, gait.t[i] + h / 2), xi, rtol=0, atol=1e-8)


def test_return_map_fixed_point_and_rho_three_ways(gait, gain):
    x1, tc = jax.jit(lambda x: P.return_map(gait, gain, x))(gait.x0)
    np.testing.assert_allclose(np.asarray(x1), np.asarray(gait.x0), rtol=0, atol=1e-11)
    np.testing.assert_allclose(float(tc), gait.T, rtol=0, atol=1e-12)
    for K in (gain, np.zeros(4)):
        r = P.poincare(gait, K)
        scale = np.max(np.abs(r.M_autodiff))
        np.testing.assert_allclose(r.M_fd, r.M_autodiff, rtol=0, atol=1e-6 * scale)
        np.testing.assert_allclose(r.M_linear, r.M_autodiff, rtol=0, atol=1e-6 * scale)
        np.testing.assert_allclose(r.rho_fd, r.rho_autodiff, rtol=1e-6)
        np.testing.assert_allclose(r.rho_linear, r.rho_autodiff, rtol=1e-6)
        assert np.min(np.abs(r.eigenvalues)) < 1e-8  # the image lies on the post-impact surface
    assert P.poincare(gait, gain).rho_autodiff < 1 < P.poincare(gait, np.zeros(4)).rho_autodiff


def test_return_map_against_scipy_with_event_location(gait, gain):
    """The hybrid step re-integrated by solve_ivp (reference alongside, touchdown as an event)
    and mapped by the independent impact map."""
    w, c = gait.walker, np.asarray(gait.w_coeffs)
    f = wp.tracking_field(w, c, gain, jax.jit(lambda x: coords.to_xi(w, x)))

    def height(t, z):
        return w.l * (np.cos(z[0]) + np.cos(z[0] + z[1]))

    height.terminal, height.direction = True, -1
    x_plus = np.asarray(gait.x0) + np.array([0.0, 0.0, 0.05, -0.03])
    z0 = np.concatenate([x_plus, np.asarray(gait.x0)])
    tol = dict(method="DOP853", rtol=1e-11, atol=1e-11)
    mid = solve_ivp(f, (0.0, 0.6 * gait.T), z0, **tol)  # contact ignored before mid-step
    end = solve_ivp(f, (0.6 * gait.T, 1.5 * gait.T), mid.y[:, -1], events=height, **tol)
    t_c, z_c = end.t_events[0][0], end.y_events[0][0]
    want = wp.impact_conservation(w, z_c[:4])
    got, tc = jax.jit(lambda x: P.return_map(gait, gain, x))(jnp.asarray(x_plus))
    np.testing.assert_allclose(float(tc), t_c, rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=1e-6)


def test_bad_gait_requests():
    with pytest.raises(ReferenceStepError, match="degree"):
        G.solve_gait(degree=0)
    with pytest.raises(ReferenceStepError, match="half inter-leg angle"):
        G.solve_gait(a=1.0)


@pytest.mark.slow
def test_quadratic_w_ref_is_the_least_torque_gait(gait):
    """Degree 2 by SQP: periodic, and ∫τ² no larger than the affine gait's (which is feasible)."""
    g2 = G.solve_gait(degree=2, n_steps=N_STEPS)
    d2 = G.diagnostics(g2)
    assert d2["periodicity_residual"] < 1e-11
    n = G.step_index(gait)

    def cost(g):
        return simpson(np.asarray(g.tau[: n + 1]) ** 2, x=np.asarray(g.t[: n + 1]))

    assert cost(g2) <= cost(gait) * (1 + 1e-9)
    assert abs(float(g2.w_coeffs[2])) > 0  # the extra freedom is used


def test_torque_objective_is_the_trapezoid_integral_of_tau_squared(gait_256):
    """The torque objective of the degree > 1 gaits (docs/walking.md §4), ‖r(z)‖² = ∫₀ᵀ τ² dt, is
    the trapezoid rule on the gait's own nodes: against scipy's trapezoid of the stored τ."""
    import scipy.integrate as si

    g = gait_256
    n = G.step_index(g)
    z = jnp.concatenate([jnp.asarray(g.x0)[2:], jnp.asarray(g.w_coeffs)])
    r = np.asarray(G._torque_residual(g.walker, g.a, g.T, z, n))
    tau, t = np.asarray(g.tau[: n + 1]), np.asarray(g.t[: n + 1])
    assert abs(tau[0]) > 1e-3 and abs(tau[-1]) > 1e-3  # the end weights matter
    np.testing.assert_allclose(np.sum(r**2), si.trapezoid(tau**2, t), rtol=1e-9)
