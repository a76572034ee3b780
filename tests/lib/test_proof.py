"""The proof on the real step map (``walking.proof``, docs/validated.md §6).

Against independent references: jaxacro's JAX impact map (``walking.impact``), and scipy
DOP853 on jaxacro's JAX walker field with the guard of SPEC §11 as an event and the
conservation-law impact of tests/support/walker_physics.py. The tail tests start a small box
two gait cells before the touchdown (seconds); the whole-step proof runs once (minutes, slow).
"""

from __future__ import annotations

from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jaxacro import designs, flow, jet
from jaxacro import interval as iv
from jaxacro.errors import InputError, Status
from jaxacro.model import dynamics
from jaxacro.walking import gait as G
from jaxacro.walking import hybrid, impact
from jaxacro.walking import proof as PR
from jaxacro.walking.evidence import sample_ellipsoid
from tests.support import walker_physics as wp

U_MAX = 10.0
START_CELL = 254  # the tail starts two cells before T (the nominal touchdown)
N_SAMPLES = 60
SPREAD = np.array([0.05, 0.05, 0.5, 0.5])  # pre-impact states around the gait's x(T)


@pytest.fixture(scope="module")
def setup(gait_256, gait_mu):
    g = gait_256
    K = np.asarray(designs.build("h2-box", gait_mu).K)
    return g, K


def _sim_factory(g, K, u_max):
    """x(t_s) ↦ (t_c, x⁻, x⁺): scipy DOP853 (rtol 1e-12) on jaxacro's JAX field, the guard
    max(h, step_min − x_sw) as a terminal downward event, the conservation-law impact."""
    f = jax.jit(
        lambda x, t: dynamics(g.walker, x, hybrid.controller_torque(g, jnp.asarray(K), x, t, u_max))
    )
    l_ = float(g.walker.l)
    sm = float(impact.default_step_min(g.walker, g.a))

    def guard(t, x):
        return max(
            l_ * (np.cos(x[0]) + np.cos(x[0] + x[1])),
            sm - l_ * (np.sin(x[0]) + np.sin(x[0] + x[1])),
        )

    guard.terminal, guard.direction = True, -1

    def sim(x0, t_s):
        sol = solve_ivp(
            lambda t, x: np.asarray(f(jnp.asarray(x), t)), (t_s, 0.75), x0, method="DOP853",
            rtol=1e-12, atol=1e-13, events=guard,
        )  # fmt: skip
        t_c, xm = sol.t_events[0][0], sol.y_events[0][0]
        return t_c, xm, wp.impact_conservation(g.walker, xm)

    return sim


def _states_at(g, K, u_max, x0s, t_s, t_a):
    """The states at t_a of the trajectories from x0s at t_s (scipy DOP853, rtol 1e-13)."""
    f = jax.jit(
        lambda x, t: dynamics(g.walker, x, hybrid.controller_torque(g, jnp.asarray(K), x, t, u_max))
    )
    out = []
    for x0 in x0s:
        sol = solve_ivp(
            lambda t, x: np.asarray(f(jnp.asarray(x), t)), (t_s, t_a), x0, method="DOP853",
            rtol=1e-13, atol=1e-14,
        )  # fmt: skip
        out.append(sol.y[:, -1])
    return np.array(out)


def _tail(g, K, u_max, rad, levels=8, order=PR.ORDER):
    """The validated tail from the box gait_state(t_s) ± rad at t_s = START_CELL h_g."""
    ctx = PR._context(g, K, u_max, None)
    t_s = START_CELL * ctx.d.h_g
    xc = np.asarray(G.gait_state(g, t_s))
    box = iv.around(xc, rad)
    fl = PR.touchdown(ctx, flow.initial_set(box), order, levels, t0=Fraction(START_CELL))
    assert fl.window is not None, fl.message
    return ctx, box, t_s, fl, PR.land(ctx, fl.window)


def _samples(box, n, seed):
    rng = np.random.default_rng(seed)
    x = box.lo + (box.hi - box.lo) * rng.uniform(size=(n, 4))
    x[0], x[1] = box.lo, box.hi  # two opposite corners
    return x


def _reference(g, K, u_max, box, t_s, n=N_SAMPLES, seed=0):
    sim = _sim_factory(g, K, u_max)
    out = [sim(x, t_s) for x in _samples(box, n, seed)]
    return (np.array([o[0] for o in out]), np.array([o[1] for o in out]),
            np.array([o[2] for o in out]))  # fmt: skip


def _missed(enc: iv.Interval, pts) -> float:
    return float(np.mean(~np.all(iv.contains(enc, pts), axis=-1)))


# ---------------------------------------------------------------------------------------------
# The impact map on floats, intervals and duals


def test_impact_map_is_jaxacros_impact_on_floats_intervals_and_duals(setup):
    g, _ = setup
    geo_f, geo_i = PR._geometry(g.walker, False), PR._geometry(g.walker, True)
    rng = np.random.default_rng(1)
    jac = jax.jit(jax.jacfwd(lambda z: impact.impact_full(g.walker, z).x_plus))
    for _ in range(20):
        x = np.array([0.2, np.pi - 0.4, 1.0, 0.5]) + rng.normal(size=4) * SPREAD
        ref = impact.impact_full(g.walker, jnp.asarray(x))
        xp, F, lift = PR.impact_map(iv.FLOAT_OPS, geo_f, tuple(x), np.pi)
        np.testing.assert_allclose(xp, ref.x_plus, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(F, ref.impulse, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(lift, ref.lift_off, rtol=1e-12, atol=1e-12)
        X = iv.around(x, 1e-6 * rng.uniform(size=4))
        pts = X.lo + (X.hi - X.lo) * rng.uniform(size=(8, 4))
        xd, Fd, ld = PR.impact_map(iv.DUAL_OPS, geo_i, tuple(iv.Dual.variables(X)), PR._PI)
        val, grad = iv.stack([v.value for v in xd]), iv.stack([v.grad for v in xd])
        for p in pts:
            r = impact.impact_full(g.walker, jnp.asarray(p))
            assert np.all(iv.contains(val, np.asarray(r.x_plus)))
            assert iv.contains(Fd[1].value, float(r.impulse[1]))
            assert iv.contains(ld[1].value, float(r.lift_off[1]))
            assert np.all(iv.contains(grad, np.asarray(jac(jnp.asarray(p)))))
        assert float(np.max(iv.width(grad))) < 0.1  # not vacuous (the elimination overestimates)


# ---------------------------------------------------------------------------------------------
# The tail: the last cells, the touchdown window, the impact


@pytest.fixture(scope="module")
def tail(setup):
    g, K = setup
    rad = np.array([1e-6, 1e-6, 1e-5, 1e-5])
    ctx, box, t_s, fl, ld = _tail(g, K, U_MAX, rad)
    tc, xm, xp = _reference(g, K, U_MAX, box, t_s)
    return ctx, box, t_s, fl, ld, tc, xm, xp


def test_tail_encloses_sampled_touchdown_times_and_post_impact_states(tail):
    ctx, box, t_s, fl, ld, tc, xm, xp = tail
    win = fl.window
    assert np.all(iv.contains(win.t_c, tc)), (win.t_c, tc.min(), tc.max())
    assert float(iv.width(win.t_c)) < 20 * (tc.max() - tc.min())  # not vacuous
    assert float(win.D.hi) < 0  # transversal: ḣ bounded away from 0
    assert _missed(ld.x_minus, xm) == 0.0
    assert _missed(ld.x_plus, xp) == 0.0
    mv = ld.y + iv.matmul(ld.G, ld.R)  # the mean-value form of x⁺
    assert _missed(mv, xp) == 0.0
    spread = xp.max(0) - xp.min(0)
    assert np.all(iv.width(mv) < 20 * spread + 1e-9), (iv.width(mv), spread)


def test_the_doubleton_set_keeps_the_region_coordinates_and_encloses_the_reference(setup):
    """A DSet (the ellipsoid x_c + diag(rad) r, ‖r‖₂ ≤ 1) carried over the tail: t_c and x⁺
    hold the references of starts sampled in the ellipsoid and on its boundary, and λ's
    ball bound (contraction of a frame with A₀ = diag(rad)) bounds their ‖A₀⁻¹(x⁺ − x_c⁺)‖."""
    g, K = setup
    ctx = PR._context(g, K, U_MAX, None)
    t_s = START_CELL * ctx.d.h_g
    xc = np.asarray(G.gait_state(g, t_s))
    rad = np.array([1e-6, 1e-6, 1e-5, 1e-5])
    ds = PR.DSet(c=iv.point(xc), A=np.diag(rad), S=iv.point(np.zeros(4)), rho0=1.0)
    fl = PR.touchdown(ctx, ds, levels=8, t0=Fraction(START_CELL))
    assert fl.window is not None and fl.window.ds is not None, fl.message
    ld = PR.land(ctx, fl.window)
    rng = np.random.default_rng(5)
    z = rng.standard_normal((40, 4))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    z[20:] *= rng.uniform(size=(20, 1)) ** 0.25
    sim = _sim_factory(g, K, U_MAX)
    out = [sim(xc + rad * zi, t_s) for zi in z]
    tc, xp = np.array([o[0] for o in out]), np.array([o[2] for o in out])
    assert np.all(iv.contains(fl.window.t_c, tc))
    assert _missed(ld.x_plus, xp) == 0.0
    assert _missed(ld.y + iv.matmul(ld.G, ld.R), xp) == 0.0
    # the ball bound: ‖P̃(x⁺ − x*)‖ with x* the centre's image, P̃ = diag(1/rad), A₀ = diag(rad)
    x_star = np.asarray(iv.midpoint(ld.y))
    fr = PR._Frame(A0=np.diag(rad), Pinv=np.diag(1 / rad), eps=0.0, rho0=1.0, rho1=1.0)
    lam = PR.contraction(fr, x_star, ld)
    assert np.all(np.linalg.norm((xp - x_star) / rad, axis=1) <= lam)


def test_spectral_bound_holds_and_is_tight():
    rng = np.random.default_rng(7)
    for _ in range(200):
        m = rng.normal(size=(4, 4)) * rng.uniform(0.01, 10)
        r = np.abs(rng.normal(size=(4, 4))) * 1e-6 * rng.uniform()
        M = iv.Interval(m - r, m + r)
        sig = PR.spectral_bound(M)
        for _ in range(5):
            mm = m + r * rng.uniform(-1, 1, (4, 4))
            assert np.linalg.norm(mm, 2) <= sig
        assert sig <= np.linalg.norm(m, 2) * (1 + 1e-6) + 4 * np.linalg.norm(r)


def test_a_planted_error_in_the_impact_map_is_caught(setup, tail):
    """m_H off by 1 % in the impact map: the post-impact enclosure misses the reference."""
    g, _ = setup
    ctx, box, t_s, fl, ld, tc, xm, xp = tail

    def wrong(ops, geo, x, pi):
        return PR.impact_map(ops, geo._replace(m_H=geo.m_H * 1.01), x, pi)

    bad = PR.land(ctx, fl.window, wrong)
    assert _missed(bad.y + iv.matmul(bad.G, bad.R), xp) > 0.5


def test_a_planted_shrunken_remainder_is_caught(setup, monkeypatch):
    """At order 3 from a box of radius 1e-11 the Taylor remainder is what the width of the
    set is made of: the set at the window's start holds the sampled states there; without the
    remainder it misses them. (At order 6 the true truncation error over two cells is far
    below the remainder's bound and leaving it out is not visible.)"""
    g, K = setup
    rad = np.full(4, 1e-11)
    _, box, t_s, fl, _ = _tail(g, K, U_MAX, rad, levels=4, order=3)
    t_a = float(fl.window.t_a.lo)
    xs = _states_at(g, K, U_MAX, _samples(box, 12, 2), t_s, t_a)
    assert _missed(flow.box(fl.window.s), xs) == 0.0
    monkeypatch.setattr(flow, "_lagrange_remainder", lambda fn, b, ts, h, p: iv.point(np.zeros(4)))
    _, _, _, bad, _ = _tail(g, K, U_MAX, rad, levels=4, order=3)
    assert float(bad.window.t_a.lo) == t_a
    assert _missed(flow.box(bad.window.s), xs) > 0.5


def test_a_planted_wrong_saturation_branch_is_caught(setup, monkeypatch):
    """At u_max = 1.2 Nm the torque saturates over the last cells (τ_ref(T) = 1.26): the sound
    enclosure holds the saturated reference, the one that takes the unsaturated branch (clip
    as the identity on jets, intervals and duals) misses it."""
    g, K = setup
    u = 1.2
    rad = np.array([1e-7, 1e-7, 1e-6, 1e-6])
    ctx, box, t_s, fl, ld = _tail(g, K, u, rad)
    tc, xm, xp = _reference(g, K, u, box, t_s, n=12)
    assert _missed(ld.x_plus, xp) == 0.0
    ident = lambda x, lo, hi: x  # noqa: E731
    monkeypatch.setattr(jet, "JET_OPS", jet.JET_OPS._replace(clip=ident))
    monkeypatch.setattr(iv, "INTERVAL_OPS", iv.INTERVAL_OPS._replace(clip=ident))
    monkeypatch.setattr(iv, "DUAL_OPS", iv.DUAL_OPS._replace(clip=ident))
    ctx, box, t_s, fl, bad = _tail(g, K, u, rad)
    assert _missed(bad.x_plus, xp) > 0.5


# ---------------------------------------------------------------------------------------------
# The whole step


def test_prove_refuses_bad_P(setup):
    g, K = setup
    with pytest.raises(InputError, match="positive definite"):
        PR.prove(g, K, U_MAX, -np.eye(4))
    with pytest.raises(InputError, match="symmetric"):
        PR.prove(g, K, U_MAX, np.ones((3, 3)))


TARGET = 1e-6  # the δ-radius of the whole-step proof in the tests (proved, λ = 0.68)


@pytest.fixture(scope="module")
def whole_step(setup):
    g, K = setup
    P = PR.region_of_radius(g, K, TARGET)
    return P, PR.attempt(g, K, U_MAX, P)


@pytest.mark.slow
def test_the_whole_step_proof_closes_and_its_starts_land_in_lambda_squared_R(setup, whole_step):
    """The proof at δ-radius 1e-6 (docs/validated.md §6.3) closes: λ < 1, and starts in R
    and on ∂R re-simulated by the float walker (RK4, 1024 steps per T) land in λ²R, touch down
    inside the enclosed t_c and inside the post-impact enclosure."""
    g, K = setup
    P, at = whole_step
    pr = at.proof
    assert abs(pr.radius_delta - TARGET) < 1e-9 * TARGET
    js = pr.as_json()
    keys = {"status", "P", "lambda", "radius_delta", "n_boxes", "seconds", "arithmetic"}
    assert set(js) == keys | {"assumptions"} and js["status"] == str(pr.status)
    assert pr.status is Status.PROVED and pr.lam < 1 and pr.assumptions == (), pr.message
    assert at.landing is not None, pr.message
    e0 = np.vstack([sample_ellipsoid(P, 150, 3), sample_ellipsoid(P, 50, 4, boundary=True)])
    x0 = np.asarray(g.x0) + e0
    cfg = hybrid.WalkConfig(max_steps=1, n_per_step=1024)
    r = hybrid.walk_batch(g, jnp.asarray(K), jnp.asarray(x0), U_MAX, cfg)
    assert np.all(np.asarray(r.steps_survived) == 1)
    x1 = np.asarray(r.x_plus)[:, 1]
    e1 = x1 - np.asarray(g.x0)
    assert _missed(at.landing.x_plus, x1) == 0.0
    tc = np.asarray(r.t_touchdown)[:, 0]
    lo, hi = pr.t_touchdown
    assert np.all((lo - 1e-9 <= tc) & (tc <= hi + 1e-9))  # RK4 on 1024 steps, located to ~1e-9
    v = np.einsum("ni,ij,nj->n", e1, P, e1)
    assert np.all(v <= pr.lam**2), (np.sqrt(v).max(), pr.lam)  # e₁ ∈ λ²R


@pytest.mark.slow
def test_a_planted_impact_error_makes_the_whole_step_proof_fail(setup, whole_step):
    """The same flow to the touchdown window, landed with m_H 1 % off in the impact map: the
    image leaves R (λ > 1), so the proof fails."""
    g, K = setup
    P, at = whole_step
    ctx = PR._context(g, K, U_MAX, None)

    def wrong(ops, geo, x, pi):
        return PR.impact_map(ops, geo._replace(m_H=geo.m_H * 1.01), x, pi)

    bad = PR.land(ctx, at.flow.window, wrong)
    assert PR.contraction(PR._frame(P), np.asarray(g.x0), bad) > 1.0
