"""The disturbed hybrid walk (jaxacro.sampled) against an independent replay: scipy solve_ivp
(DOP853, rtol 1e-11) per hold interval with the guard as an event, the hand-derived dynamics and
the conservation-law impact map of walker_physics, the controller through coords (not the fused
kernel), the response filter, the delay line, the push (from the two momentum laws) and the
noise written out sample by sample here; plus closed forms (push and momentum, touchdown at the
footfall height) and seeded determinism."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jaxacro import coords, lmi, polytopes
from jaxacro import walking as Wk
from jaxacro.walking import disturbances as Dist
from jaxacro.walking import gait as G
from jaxacro.walking import sampled as S
from tests.support import walker_physics as wp

U_MAX = 10.0
N = 3


@pytest.fixture(scope="module")
def setup():
    g = G.solve_gait(n_steps=256)
    _, mu = G.mu_samples(g, 100)
    K = np.asarray(lmi.h2(polytopes.box(mu).vertices).require().K)
    step_min = float(0.1 * 2 * g.walker.l * np.sin(g.a))
    x0 = np.asarray(g.x0) * np.array([1, 1, 1.03, 0.98])
    return g, K, step_min, x0


def _push_dq(w, x, P):
    """Δ(q̇) of a horizontal impulse P on the hip from the momentum laws: the whole walker's
    angular momentum about the (pinned) stance foot changes by r_hip × (P, 0); the swing leg's
    about the hip does not change."""
    bs, _ = wp.bodies_of_state(w, x)
    hip = bs[1][2]
    target = np.array(
        [
            wp.angular_momentum(bs, np.zeros(2)) + wp.cross(hip, np.array([P, 0.0])),
            wp.angular_momentum(bs[2:], hip),
        ]
    )

    def hs(d1, d2):
        b2, _ = wp.bodies(w, x[0], x[0] + x[1], d1, d2)
        return np.array([wp.angular_momentum(b2, np.zeros(2)), wp.angular_momentum(b2[2:], hip)])

    A = np.stack([hs(1.0, 0.0), hs(0.0, 1.0)], axis=1)
    d1, d2 = np.linalg.solve(A, target)
    return np.array([d1, d2 - d1]) - x[2:]


def _replay(
    g,
    K,
    x0,
    step_min,
    rate,
    n_steps,
    *,
    plant=None,
    k_resp=1.0,
    delay=0,
    push=None,
    terrain=None,
    noise=None,
    u_max=U_MAX,
):
    """Independent replay of SPEC §13's conventions; returns (x_plus (n+1, 4), t_c (n,),
    push applied). noise: (σ_v, a, σ_τ, key) with the per-sample draws of noise_key."""
    wc = g.walker
    wpl = wc if plant is None else plant
    c = np.asarray(g.w_coeffs)
    to_xi = jax.jit(lambda x: coords.to_xi(wc, x))
    xi_ref = jax.jit(lambda t: G.gait_xi(g, t))
    tau_ref = jax.jit(lambda t: G.gait_torque(g, t))
    normal = jax.jit(lambda k, s, j: Dist.sample_noise(Dist.step_key(k, s), j))
    H, T = 1.0 / rate, float(g.T)
    tol = dict(method="DOP853", rtol=1e-11, atol=1e-11)
    tau_r, hist = float(g.tau[0]), []
    x, xs, tcs, pushed = np.asarray(x0, float), [np.asarray(x0, float)], [], False
    for s in range(n_steps):
        hk = 0.0 if terrain is None else terrain[s]

        def guard(t, z, hk=hk):
            h = wpl.l * (np.cos(z[0]) + np.cos(z[0] + z[1])) - hk
            return max(h, step_min - wpl.l * (np.sin(z[0]) + np.sin(z[0] + z[1])))

        guard.terminal, guard.direction = True, -1
        k, y, landed = 0, None, False
        while not landed:
            t_k = k * H
            assert t_k < 1.5 * T, "no touchdown in the replay"
            dq, n_tau = x[2:].copy(), 0.0
            if noise is not None:
                n = np.asarray(normal(noise[3], s, k))
                dq, n_tau = dq + noise[0] * n[:2], noise[2] * n[2]
            y = dq if k == 0 else y + (1.0 if noise is None else noise[1]) * (dq - y)
            ym = np.concatenate([x[:2], y])
            e = np.asarray(to_xi(ym)) - np.asarray(xi_ref(t_k))
            cmd = float(np.clip(wp.tau_for_w(wc, ym, wp.w_ref(c, t_k) + K @ e), -u_max, u_max))
            tau_r = tau_r + k_resp * (cmd - tau_r)
            hist.append(tau_r)
            j = len(hist) - 1 - delay
            tau = (hist[j] if j >= 0 else float(tau_ref(t_k))) + n_tau

            def f(t, z, tau=tau):
                return np.concatenate([z[2:], wp.ddq(wpl, z, tau)])

            bounds = [t_k, t_k + H]
            if push is not None and s + 1 == push[0] and not pushed and t_k < push[1] <= t_k + H:
                bounds = [t_k, push[1], t_k + H]
            for i in range(len(bounds) - 1):
                sol = solve_ivp(f, (bounds[i], bounds[i + 1]), x, events=guard, **tol)
                if sol.t_events[0].size:
                    tcs.append(sol.t_events[0][0])
                    x = wp.impact_conservation(wpl, sol.y_events[0][0])
                    landed = True
                    break
                x = sol.y[:, -1]
                if len(bounds) == 3 and i == 0:
                    x = np.concatenate([x[:2], x[2:] + _push_dq(wpl, x, push[2])])
                    pushed = True
            k += 1
        xs.append(x)
    return np.array(xs), np.array(tcs), pushed


def _disturbance(g, n_steps=N, **changes):
    return Dist.nominal(g.walker, n_steps).replace(
        **{
            k: (jnp.asarray(v) if not isinstance(v, type(g.walker)) else v)
            for k, v in changes.items()
        }
    )


def _check(r, want_x, want_t, tol=2e-8):
    assert int(r.steps_survived) == len(want_t)
    np.testing.assert_allclose(np.asarray(r.t_touchdown), want_t, rtol=0, atol=tol)
    np.testing.assert_allclose(np.asarray(r.x_plus), want_x, rtol=0, atol=20 * tol)


@pytest.mark.parametrize("rate", [1000.0, 100.0, 25.0])
def test_hold_matches_scipy_piecewise(setup, rate):
    g, K, sm, x0 = setup
    n = 2 if rate == 1000.0 else N
    d = _disturbance(g, n, rate_hz=rate)
    r = S.walk_sampled(g, K, x0, d, U_MAX, sm, S.SampledConfig(max_steps=n))
    want_x, want_t, _ = _replay(g, K, x0, sm, rate, n)
    _check(r, want_x, want_t)
    assert int(r.samples) == sum(int(np.ceil(t * rate - 1e-9)) for t in want_t)


def test_response_and_delay_match_the_sample_sequences(setup):
    g, K, sm, x0 = setup
    cfg = S.SampledConfig(max_steps=N, delay_max=8)
    for k_resp, delay in ((0.4, 0), (1.0, 5), (1.5, 2)):
        d = _disturbance(g, rate_hz=250.0, k_resp=k_resp, delay=np.int32(delay))
        r = S.walk_sampled(g, K, x0, d, U_MAX, sm, cfg)
        want_x, want_t, _ = _replay(g, K, x0, sm, 250.0, N, k_resp=k_resp, delay=delay)
        _check(r, want_x, want_t)


def test_push_matches_replay_and_is_reported(setup):
    g, K, sm, x0 = setup
    cfg = S.SampledConfig(max_steps=N)
    for P, t_p in ((0.3, 0.2137), (-0.2, 0.3)):
        d = _disturbance(g, rate_hz=250.0, push_step=np.int32(2), push_time=t_p, push_impulse=P)
        r = S.walk_sampled(g, K, x0, d, U_MAX, sm, cfg)
        want_x, want_t, pushed = _replay(g, K, x0, sm, 250.0, N, push=(2, t_p, P))
        assert pushed and bool(r.push_applied)
        _check(r, want_x, want_t)
    # a push after its step's touchdown is not applied, and the run says so
    d = _disturbance(g, rate_hz=250.0, push_step=np.int32(2), push_time=0.9, push_impulse=0.3)
    r = S.walk_sampled(g, K, x0, d, U_MAX, sm, cfg)
    assert not bool(r.push_applied)
    r0 = S.walk_sampled(g, K, x0, _disturbance(g, rate_hz=250.0), U_MAX, sm, cfg)
    np.testing.assert_array_equal(np.asarray(r.x_plus), np.asarray(r0.x_plus))


def test_push_jump_is_the_momentum_change(setup):
    g = setup[0]
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = np.concatenate(
            [[rng.uniform(-0.4, 0.4), np.pi + rng.uniform(-0.8, 0.8)], rng.normal(size=2)]
        )
        P = rng.uniform(-0.5, 0.5)
        dq = np.asarray(S.push_jump(g.walker, jnp.asarray(x[:2]), P))
        np.testing.assert_allclose(dq, _push_dq(g.walker, x, P), rtol=0, atol=1e-12)
        # the linear momentum changes by (P, 0) plus the stance foot's impulse: the foot's
        # impulse is the momentum change less P; its moment about the hip is −(r_foot − r_hip)
        # × F_foot, which the hip's angular momentum change must equal
        b0, _ = wp.bodies_of_state(g.walker, x)
        b1, _ = wp.bodies_of_state(g.walker, np.concatenate([x[:2], x[2:] + dq]))
        F_foot = wp.linear_momentum(b1) - wp.linear_momentum(b0) - np.array([P, 0.0])
        hip = b0[1][2]
        dH = wp.angular_momentum(b1, hip) - wp.angular_momentum(b0, hip)
        assert dH == pytest.approx(wp.cross(-hip, F_foot), abs=1e-12)


def test_terrain_and_plant_change(setup):
    g, K, sm, x0 = setup
    heights = np.array([-0.004, -0.008, -0.002])
    plant = g.walker.replace(m_H=1.2 * g.walker.m_H)
    d = _disturbance(g, rate_hz=250.0, terrain=heights, plant=plant)
    r = S.walk_sampled(g, K, x0, d, U_MAX, sm, S.SampledConfig(max_steps=N))
    want_x, want_t, _ = _replay(g, K, x0, sm, 250.0, N, terrain=heights, plant=plant)
    _check(r, want_x, want_t, tol=1e-7)  # far off the cycle by step 3: faster motion
    # touchdown at the footfall height: the pre-impact q from the post-impact labels
    xp = np.asarray(r.x_plus)[1:]
    q2m = 2 * np.pi - xp[:, 1]
    q1m = xp[:, 0] - q2m + np.pi
    y = plant.l * (np.cos(q1m) + np.cos(q1m + q2m))
    np.testing.assert_allclose(y, heights, rtol=0, atol=1e-12)


def test_noise_is_common_to_designs_and_seeded(setup):
    g, K, sm, x0 = setup
    cfg = S.SampledConfig(max_steps=2, noise=True)
    a = Dist.filter_coefficient(250.0)
    key = Dist.trajectory_key(7, 3)
    d = _disturbance(
        g, 2, rate_hz=250.0, velocity_sigma=0.05, velocity_alpha=a, torque_sigma=0.2, key=key
    )
    for gain in (K, 0.7 * K):
        r = S.walk_sampled(g, gain, x0, d, U_MAX, sm, cfg)
        want_x, want_t, _ = _replay(g, gain, x0, sm, 250.0, 2, noise=(0.05, a, 0.2, key))
        _check(r, want_x, want_t)
    again = S.walk_sampled(g, K, x0, d, U_MAX, sm, cfg)
    other = S.walk_sampled(g, K, x0, d.replace(key=Dist.trajectory_key(8, 3)), U_MAX, sm, cfg)
    r = S.walk_sampled(g, K, x0, d, U_MAX, sm, cfg)
    np.testing.assert_array_equal(np.asarray(again.x_plus), np.asarray(r.x_plus))
    assert np.max(np.abs(np.asarray(other.x_plus) - np.asarray(r.x_plus))) > 1e-6


def test_infinite_rate_is_the_plain_walk(setup):
    g, K, sm, x0 = setup
    cfg = S.SampledConfig(max_steps=5, continuous=True)
    r = S.walk_sampled(g, K, x0, _disturbance(g, 5), U_MAX, sm, cfg)
    w = Wk.walk(g, K, x0, U_MAX, Wk.WalkConfig(max_steps=5))
    assert int(r.steps_survived) == int(w.steps_survived) == 5
    np.testing.assert_allclose(np.asarray(r.x_plus), np.asarray(w.x_plus), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(r.t_touchdown), np.asarray(w.t_touchdown), atol=1e-12)


def test_batch_equals_single_runs(setup):
    g, K, sm, x0 = setup
    cfg = S.SampledConfig(max_steps=2)
    ds = [_disturbance(g, 2, rate_hz=rate, k_resp=kr) for rate, kr in ((500.0, 1.0), (100.0, 0.6))]
    batch = jax.tree_util.tree_map(lambda *v: jnp.stack(v), *ds)
    x0s = np.stack([x0, np.asarray(g.x0)])
    rb = S.walk_sampled_batch(g, K, x0s, batch, U_MAX, sm, cfg)
    for i, d in enumerate(ds):
        r = S.walk_sampled(g, K, x0s[i], d, U_MAX, sm, cfg)
        np.testing.assert_allclose(np.asarray(rb.x_plus[i]), np.asarray(r.x_plus), atol=1e-13)
