"""The multi-step hybrid rollout against an independent hybrid integrator (scipy solve_ivp with
event location, hand-derived dynamics, the conservation-law impact map), over 5 steps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import walker_physics as wp
from scipy.integrate import solve_ivp

from jaxacro import coords, lmi, polytopes
from jaxacro import walking as Wk

N_STEPS = 5
CFG = Wk.WalkConfig(n_per_step=256, max_steps=N_STEPS)


@pytest.fixture(scope="module")
def setup(gait_256, gait_mu):
    g, mu = gait_256, gait_mu  # solve_gait(n_steps=256), its 100 μ samples (tests/conftest.py)
    K = lmi.h2(polytopes.box(mu).vertices).require().K
    return g, K


def _scipy_walk(g, K, x0, u_max, n_steps):
    """Hybrid integration: per step, solve_ivp to the swing foot passing the stance foot, then to
    the touchdown event; the controller on a clock restarted at every impact."""
    w, c = g.walker, np.asarray(g.w_coeffs)
    to_xi = jax.jit(lambda x: coords.to_xi(w, x))
    f = wp.tracking_field(w, c, K, to_xi, u_max)  # z = (x, x_ref): the reference alongside

    def ahead(t, z):
        return np.sin(z[0]) + np.sin(z[0] + z[1])

    def height(t, z):
        return np.cos(z[0]) + np.cos(z[0] + z[1])

    ahead.terminal, ahead.direction = True, 1
    height.terminal, height.direction = True, -1
    tol = dict(method="DOP853", rtol=1e-11, atol=1e-11)
    xs, tcs = [np.asarray(x0, dtype=float)], []
    for _ in range(n_steps):
        z0 = np.concatenate([xs[-1], np.asarray(g.x0)])  # the clock and x_ref restart
        a = solve_ivp(f, (0.0, 1.5 * g.T), z0, events=ahead, **tol)
        b = solve_ivp(f, (a.t[-1], 1.5 * g.T), a.y[:, -1], events=height, **tol)
        tcs.append(b.t_events[0][0])
        xs.append(wp.impact_conservation(w, b.y_events[0][0][:4]))
    return np.array(xs), np.array(tcs)


@pytest.mark.parametrize(
    "delta, u_max", [((0.0, 0.0), None), ((0.05, -0.03), None), ((0.05, 0.05), 1.2)]
)
def test_walk_matches_scipy_over_five_steps(setup, delta, u_max):
    g, K = setup
    x0 = np.asarray(g.x0) * np.array([1, 1, 1 + delta[0], 1 + delta[1]])
    r = Wk.walk(g, K, jnp.asarray(x0), u_max, CFG)
    assert int(r.steps_survived) == N_STEPS
    assert all(int(f) == -1 for f in r.flags)
    want_x, want_t = _scipy_walk(g, K, x0, u_max, N_STEPS)
    tol = 1e-7 if u_max is None else 1e-5  # RK4 is first order across a saturation kink
    np.testing.assert_allclose(np.asarray(r.t_touchdown), want_t, rtol=0, atol=tol)
    np.testing.assert_allclose(np.asarray(r.x_plus), want_x, rtol=0, atol=10 * tol)
    if u_max is not None:
        assert np.max(np.asarray(r.peak_tau)) == pytest.approx(u_max)  # saturation was active


def test_walk_flags_and_no_nan(setup):
    g, K = setup
    x0s = jnp.asarray(
        [np.asarray(g.x0) * np.array([1, 1, 1 + d, 1 + d]) for d in (0.0, 0.4, -0.6, 2.0)]
    )
    r = Wk.walk_batch(g, K, x0s, None, CFG)
    assert np.all(np.isfinite(np.asarray(r.x_plus)))
    assert int(r.steps_survived[0]) == N_STEPS
    failed = np.stack([np.asarray(f) for f in r.flags], axis=1)  # (B, 5)
    for b in range(1, 4):
        s = int(r.steps_survived[b])
        if s < N_STEPS:  # a failure is flagged at the step it happened
            assert np.min(failed[b][failed[b] >= 0]) == s
    assert np.all(failed[0] == -1)


def test_single_step_rollout_tracks_the_gait_signal(setup):
    """The library's one-step rollout with the gait as its reference signal (w_ref ≠ 0) agrees
    with the independent integration at t = T, nominal and perturbed."""
    from jaxacro import rollout as ro

    g, K = setup
    sig = Wk.GaitSignal(g)
    cfg = ro.RolloutConfig(n_steps=512)
    for d in (0.0, 0.05):
        x0 = np.asarray(g.x0) * np.array([1, 1, 1 + d, 1 - d])
        tr = ro.rollout(g.walker, sig, K, jnp.asarray(x0), cfg=cfg)
        w, c = g.walker, np.asarray(g.w_coeffs)
        f = wp.tracking_field(w, c, K, jax.jit(lambda x: coords.to_xi(w, x)))
        z0 = np.concatenate([x0, np.asarray(g.x0)])
        sol = solve_ivp(f, (0.0, g.T), z0, method="DOP853", rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(np.asarray(tr.x[-1]), sol.y[:4, -1], rtol=0, atol=1e-7)
