"""The multi-step hybrid rollout against an independent hybrid integrator (scipy solve_ivp with
event location, hand-derived dynamics, the conservation-law impact map), over 5 steps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jaxacro import coords, lmi, polytopes
from jaxacro import walking as Wk
from jaxacro.walking import impact
from tests.support import walker_physics as wp

N_STEPS = 5
CFG = Wk.WalkConfig(n_per_step=256, max_steps=N_STEPS)


@pytest.fixture(scope="module")
def setup(gait_256, gait_mu):
    g, mu = gait_256, gait_mu  # solve_gait(n_steps=256), its 100 μ samples (tests/conftest.py)
    K = lmi.h2(polytopes.box(mu).vertices).require().K
    return g, K


def _field(g, K, u_max=None):
    w, c = g.walker, np.asarray(g.w_coeffs)
    return wp.tracking_field(w, c, K, jax.jit(lambda x: coords.to_xi(w, x)), u_max)


def _scipy_walk(g, K, x0, u_max, n_steps, step_min=None, tol=1e-11):
    """Hybrid integration with event location of the SPEC §11 guard (``walker_physics``): the
    controller on a clock restarted at every impact. (xs, t_c, x⁻)."""
    sm = float(impact.default_step_min(g.walker, g.a)) if step_min is None else step_min
    f = _field(g, K, u_max)  # z = (x, x_ref): the reference alongside
    xs, tcs, xms, why = wp.hybrid_walk(
        g.walker, f, x0, np.asarray(g.x0), 1.5 * g.T, sm, n_steps, tol, tol
    )
    assert why == "ok", why
    return xs, tcs, xms


def _x0(g, delta):
    return np.asarray(g.x0) * np.array([1, 1, 1 + delta[0], 1 + delta[1]])


# (0.08, 0): the swing foot passes the stance foot with the stance leg leaning forward and
# scuffs on the way (test_swing_foot_passing_the_stance_foot_is_not_a_touchdown)
@pytest.mark.parametrize(
    "delta, u_max",
    [((0.0, 0.0), None), ((0.05, -0.03), None), ((0.05, 0.05), 1.2), ((0.08, 0.0), None)],
)
def test_walk_matches_scipy_over_five_steps(setup, delta, u_max):
    g, K = setup
    x0 = np.asarray(g.x0) * np.array([1, 1, 1 + delta[0], 1 + delta[1]])
    r = Wk.walk(g, K, jnp.asarray(x0), u_max, CFG)
    assert int(r.steps_survived) == N_STEPS
    assert all(int(f) == -1 for f in r.flags)
    want_x, want_t, _ = _scipy_walk(g, K, x0, u_max, N_STEPS)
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


PASSING = (0.08, 0.0)  # slowed step: the swing foot passes the stance foot, q1 > 0 there
LANDING = (0.1, 0.0)  # the foot is still below the ground when it reaches step_min


def test_swing_foot_passing_the_stance_foot_is_not_a_touchdown(setup):
    """The swing foot passes the stance foot (q2 = π) with the stance leg leaning forward
    (q1 > 0, checked on the independent integration), dips below the ground there (a scuff),
    and the step goes on to a real heel strike and more steps. The max-with-0 guard of the
    compass-gait literature (step_min = 0) takes the passing point: a zero-length step."""
    g, K = setup
    x0 = _x0(g, PASSING)
    f = _field(g, K)

    def passing(t, z):
        return z[1] - np.pi

    passing.terminal = True
    z0 = np.concatenate([x0, np.asarray(g.x0)])
    sol = solve_ivp(f, (0.0, g.T), z0, events=passing, method="DOP853", rtol=1e-11, atol=1e-11)
    z_pass = sol.y_events[0][0]
    assert z_pass[0] > 0.005  # the stance leg leans forward (≈ 0.01 rad) as the feet pass
    assert wp.swing_foot(g.walker, z_pass[:2])[0] == pytest.approx(0.0, abs=1e-12)

    r = Wk.walk(g, K, jnp.asarray(x0), None, CFG)
    assert int(r.steps_survived) == N_STEPS and all(int(v) == -1 for v in r.flags)
    assert float(r.t_touchdown[0]) > sol.t_events[0][0] + 0.1  # well past the passing
    assert float(r.scuff[0]) > 1e-6 and float(r.landing_depth[0]) == 0.0
    step = -g.walker.l * np.sin(np.asarray(r.x_plus[1, 0])) - g.walker.l * np.sin(
        np.asarray(r.x_plus[1, 0] + r.x_plus[1, 1])
    )
    assert step > float(impact.default_step_min(g.walker, g.a))
    # the compass-gait guard max(h, −x_sw): touchdown as the feet pass, a zero-length step
    r0 = Wk.walk(
        g, K, jnp.asarray(x0), None, Wk.WalkConfig(n_per_step=256, max_steps=1, step_min=0.0)
    )
    assert float(r0.t_touchdown[0]) == pytest.approx(sol.t_events[0][0], abs=1e-3)
    assert abs(float(r0.x_plus[1, 1]) - np.pi) < 1e-3


def _step_length(w, x_minus):
    return float(impact.swing_ahead(w, jnp.asarray(x_minus[:2])))


def test_touchdown_just_over_step_min_is_a_touchdown(setup):
    """A heel strike at a step L just over step_min = L − 0.1 mm is the touchdown (the same as
    with the default step_min, to rounding). With step_min = L + 0.1 mm the same foot, which
    comes down while it retracts (x_sw falling), never reaches the ground that far ahead: no
    touchdown, for the independent event-located walker too."""
    g, K = setup
    x0 = _x0(g, PASSING)
    ref = Wk.walk(g, K, jnp.asarray(x0), None, CFG)  # its first step: the default step_min
    _, tc, xm = _scipy_walk(g, K, x0, None, 1)
    L = _step_length(g.walker, xm[0])
    r = Wk.walk(
        g, K, jnp.asarray(x0), None, Wk.WalkConfig(n_per_step=256, max_steps=1, step_min=L - 1e-4)
    )
    assert int(r.steps_survived) == 1 and float(r.landing_depth[0]) == 0.0
    assert float(r.t_touchdown[0]) == pytest.approx(float(ref.t_touchdown[0]), abs=1e-12)
    np.testing.assert_allclose(float(r.t_touchdown[0]), tc[0], rtol=0, atol=1e-8)
    r = Wk.walk(
        g, K, jnp.asarray(x0), None, Wk.WalkConfig(n_per_step=256, max_steps=1, step_min=L + 1e-4)
    )
    assert int(r.steps_survived) == 0 and int(r.flags.no_touchdown) == 0
    f = _field(g, K)
    _, _, _, why = wp.hybrid_walk(g.walker, f, x0, np.asarray(g.x0), 1.5 * g.T, L + 1e-4, 1)
    assert why == "no_touchdown"


def test_foot_below_the_ground_at_step_min_lands_there(setup):
    g, K = setup
    x0 = _x0(g, LANDING)
    sm = float(impact.default_step_min(g.walker, g.a))
    r = Wk.walk(g, K, jnp.asarray(x0), None, CFG)  # its first two steps (CFG's program)
    xs, tc, xm = _scipy_walk(g, K, x0, None, 2)
    assert _step_length(g.walker, xm[0]) == pytest.approx(sm, abs=1e-12)
    depth = -wp.swing_foot(g.walker, xm[0][:2])[1]
    assert depth > 1e-5  # below the ground, by about 0.1 mm
    np.testing.assert_allclose(float(r.landing_depth[0]), depth, rtol=1e-5)
    depths = [max(0.0, -wp.swing_foot(g.walker, x[:2])[1]) for x in xm]
    np.testing.assert_allclose(np.asarray(r.landing_depth[:2]), depths, rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.asarray(r.t_touchdown[:2]), tc, rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(r.x_plus[:3]), xs, rtol=0, atol=1e-6)


@pytest.mark.parametrize("delta", [(0.05, -0.03), LANDING])
def test_located_crossing_matches_scipy_event_location(setup, delta):
    """The touchdown time of RK4 with T/1024 steps and the guard located on the Hermite
    interpolant against solve_ivp (DOP853, rtol = atol = 1e-12) with an event function that
    is the guard g = max(h, step_min − x_sw): to 1e-9 s (the reference's own Hermite grid at
    T/256 limits the agreement to a few 1e-10 s)."""
    g, K = setup
    x0 = _x0(g, delta)
    r = Wk.walk(g, K, jnp.asarray(x0), None, Wk.WalkConfig(n_per_step=1024, max_steps=1))
    _, tc, _ = _scipy_walk(g, K, x0, None, 1, tol=1e-12)
    assert abs(float(r.t_touchdown[0]) - tc[0]) < 1e-9


def test_walk_batch_and_walk_agree(setup):
    g, K = setup
    deltas = [(0.0, 0.0), PASSING, LANDING, (0.4, 0.4), (0.05, 0.05)]
    x0s = jnp.asarray(np.stack([_x0(g, d) for d in deltas]))
    for u_max in (None, 1.2):
        b = Wk.walk_batch(g, K, x0s, u_max, CFG)
        for i in range(len(deltas)):
            one = Wk.walk(g, K, x0s[i], u_max, CFG)
            assert int(one.steps_survived) == int(b.steps_survived[i])
            for f in ("x_plus", "t_touchdown", "scuff", "landing_depth", "peak_tau"):
                np.testing.assert_allclose(
                    np.asarray(getattr(one, f)),
                    np.asarray(getattr(b, f)[i]),
                    rtol=1e-12,
                    atol=1e-12,
                    err_msg=f,
                )
            np.testing.assert_array_equal(np.stack(one.flags), np.stack(b.flags)[:, i])


@pytest.mark.parametrize("bad", [-1e-3, float("nan"), float("inf")])
def test_step_min_is_validated(setup, bad):
    from jaxacro.errors import InputError

    with pytest.raises(InputError, match="step_min"):
        Wk.WalkConfig(step_min=bad)


def test_step_min_must_be_below_the_step_length(setup):
    from jaxacro.errors import InputError

    g, K = setup
    L = float(impact.step_length(g.walker, g.a))
    with pytest.raises(InputError, match="step length"):
        Wk.walk(g, K, g.x0, None, Wk.WalkConfig(max_steps=1, step_min=L))
    with pytest.raises(InputError, match="step length"):
        Wk.walk_batch(g, K, g.x0[None], None, Wk.WalkConfig(max_steps=1, step_min=2 * L))


def test_method_is_validated():
    from jaxacro.errors import InputError

    with pytest.raises(InputError, match="method"):
        Wk.WalkConfig(method="euler")
    with pytest.raises(InputError, match="s_min > 0"):
        Wk.WalkConfig(method="dop853", s_min=0.0)


def test_method_dop853_is_the_kernel_and_matches_scipy(setup):
    """``WalkConfig(method="dop853")`` walks with ``walking.kernel`` (the same result fields), and
    that walk matches the independent scipy walk (DOP853 kernel: 1e-7 s, 1e-6)."""
    from jaxacro.walking import kernel as H

    g, K = setup
    deltas = [(0.0, 0.0), (0.05, -0.03)]
    x0s = jnp.asarray(np.stack([_x0(g, d) for d in deltas]))
    r = Wk.walk_batch(g, K, x0s, None, Wk.WalkConfig(max_steps=N_STEPS, method="dop853"))
    ref = H.walk_batch(g, K, x0s, None, H.HybridConfig(max_steps=N_STEPS))
    for a, b in zip(jax.tree_util.tree_leaves(r), jax.tree_util.tree_leaves(ref), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.all(np.asarray(r.steps_survived) == N_STEPS)
    for i, d in enumerate(deltas):
        want_x, want_t, _ = _scipy_walk(g, K, _x0(g, d), None, N_STEPS, tol=1e-12)
        np.testing.assert_allclose(np.asarray(r.t_touchdown[i]), want_t, rtol=0, atol=1e-7)
        np.testing.assert_allclose(np.asarray(r.x_plus[i]), want_x, rtol=0, atol=1e-6)
