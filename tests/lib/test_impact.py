"""The plastic impact: conservation laws, energy, the impulse, the relabelling, the
compass-gait closed form (Goswami et al.) and an independent impact map."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxacro import model
from jaxacro.walking import impact
from jaxacro.walking.walker import DEFAULT_WALKER, Walker
from tests.support import walker_physics as wp

POINT_MASS = Walker(m=1.0, l=0.25, b=0.125, I_c=0.0, m_H=3.0)
THICK = Walker(m=0.8, l=0.3, b=0.1, I_c=0.02, m_H=1.5)


def _pre_impact_states(n=6, seed=0):
    """States at the guard q = (a, π − 2a), the swing foot moving down (random a and rates)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        a = rng.uniform(0.1, 0.5)
        dq1 = rng.uniform(0.3, 3.0)
        dq2 = rng.uniform(-1.0, 6.0)
        out.append(np.array([a, np.pi - 2 * a, dq1, dq2]))
    return out


@pytest.mark.parametrize("w", [DEFAULT_WALKER, POINT_MASS, THICK])
def test_momenta_conserved_energy_lost_impulse_is_momentum_change(w):
    for x in _pre_impact_states():
        r = impact.impact_full(w, jnp.asarray(x))
        xp = np.asarray(r.x_plus)
        pre, p = wp.bodies_of_state(w, x)
        np.testing.assert_allclose(p[1], 0.0, atol=1e-15)  # on the guard
        post, new_swing_foot = wp.bodies_of_state(w, xp, foot=p)
        # the bodies are where they were: new stance leg = old swing leg, and so on
        np.testing.assert_allclose(
            new_swing_foot, [0.0, 0.0], atol=1e-14
        )  # new swing foot at origin
        np.testing.assert_allclose(post[0][2], pre[2][2], atol=1e-14)
        np.testing.assert_allclose(post[2][2], pre[0][2], atol=1e-14)
        # angular momentum about the new stance foot (the whole walker)
        np.testing.assert_allclose(
            wp.angular_momentum(post, p), wp.angular_momentum(pre, p), rtol=1e-12, atol=1e-14
        )
        # the trailing leg's angular momentum about the hip
        hip = pre[1][2]
        np.testing.assert_allclose(
            wp.angular_momentum(post[2:], hip),
            wp.angular_momentum(pre[:1], hip),
            rtol=1e-12,
            atol=1e-14,
        )
        # kinetic energy never increases; the library's energy says the same
        ke_pre, ke_post = wp.kinetic(pre), wp.kinetic(post)
        assert ke_post < ke_pre
        np.testing.assert_allclose(
            float(model.energy(w, jnp.asarray(x)) - model.energy(w, r.x_plus)),
            ke_pre - ke_post,
            rtol=1e-10,
        )
        # impulse = change of linear momentum (post: the new stance foot at rest)
        np.testing.assert_allclose(
            np.asarray(r.impulse),
            wp.linear_momentum(post) - wp.linear_momentum(pre),
            rtol=1e-11,
            atol=1e-13,
        )
        # the old stance foot's velocity after the impact, from the new labels
        old_foot_v = post[1][3] + w.l * (xp[2] + xp[3]) * wp.de(xp[0] + xp[1])
        np.testing.assert_allclose(np.asarray(r.lift_off), old_foot_v, rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("w", [DEFAULT_WALKER, THICK])
def test_impact_equals_independent_conservation_map(w):
    for x in _pre_impact_states(seed=3):
        got = np.asarray(impact.impact(w, jnp.asarray(x))[0])
        np.testing.assert_allclose(got, wp.impact_conservation(w, x), rtol=1e-11, atol=1e-12)


def test_point_mass_legs_equal_goswami_closed_form():
    """Goswami, Thuilot, Espiau (1996): Q⁺(α) θ̇⁺ = Q⁻(α) θ̇⁻, θ = (θ_ns, θ_s) the absolute
    angles of the non-support and support legs, α the half inter-leg angle, a from the foot and
    b from the hip to each leg's mass."""
    w = POINT_MASS
    m, l, b, mh = w.m, w.l, w.b, w.m_H
    a = l - b
    for x in _pre_impact_states(seed=5):
        c = np.cos(2 * x[0])  # α = q1 at the guard
        Qm = np.array([[-m * a * b, -m * a * b + (mh * l**2 + 2 * m * a * l) * c], [0, -m * a * b]])
        Qp = np.array(
            [
                [m * b * (b - l * c), m * l * (l - b * c) + m * a**2 + mh * l**2],
                [m * b**2, -m * b * l * c],
            ]
        )
        xp = np.asarray(impact.impact(w, jnp.asarray(x))[0])
        # absolute rates: the support leg turns at dq1, the non-support leg at dq1 + dq2
        th_minus = np.array([x[2] + x[3], x[2]])
        th_plus = np.array([xp[2] + xp[3], xp[2]])
        np.testing.assert_allclose(th_plus, np.linalg.solve(Qp, Qm @ th_minus), rtol=1e-12)


def test_relabelling_at_the_mirror_configuration():
    a = 0.2
    xp = np.asarray(impact.relabel(jnp.array([a, np.pi - 2 * a, 1.0, 2.0])))
    np.testing.assert_allclose(xp, [-a, np.pi + 2 * a, 3.0, -2.0], rtol=1e-15, atol=1e-15)
    # relabelling twice is the identity (the legs are identical)
    np.testing.assert_allclose(
        np.asarray(impact.relabel(impact.relabel(jnp.asarray([0.1, 2.9, 0.3, -0.7])))),
        [0.1, 2.9, 0.3, -0.7],
        rtol=1e-15,
        atol=1e-15,
    )


def test_extended_mass_matrix_and_guard():
    q = jnp.array([0.15, np.pi - 0.4])
    De = np.asarray(impact.extended_mass_matrix(DEFAULT_WALKER, q))
    np.testing.assert_allclose(De[:2, :2], model.mass_matrix(DEFAULT_WALKER, q), rtol=1e-13)
    np.testing.assert_allclose(De[2:, 2:], DEFAULT_WALKER.total_mass * np.eye(2), rtol=1e-13)
    assert np.all(np.linalg.eigvalsh(De) > 0)
    h, armed = impact.guard(DEFAULT_WALKER, jnp.array([0.2, np.pi - 0.4, 1.0, 1.0]), 0.01)
    np.testing.assert_allclose(float(h), 0.0, atol=1e-15)
    assert bool(armed)
    _, armed = impact.guard(DEFAULT_WALKER, jnp.array([-0.2, np.pi + 0.4, 1.0, 1.0]), 0.01)
    assert not bool(armed)  # the swing foot behind the stance foot: contact ignored


def test_guard_value_against_the_bodies():
    """g = max(h, step_min − x_sw) against the swing foot of the independent body positions;
    as the feet pass (q2 = π) the foot is at ground level and g = step_min > 0."""
    rng = np.random.default_rng(1)
    for w in (DEFAULT_WALKER, THICK):
        for _ in range(5):
            q = np.array([rng.uniform(-0.5, 0.5), rng.uniform(2.4, 3.9)])
            sm, ground = rng.uniform(0, 0.05), rng.uniform(-0.02, 0.02)
            want = wp.guard(w, q, sm, ground)
            got = float(impact.guard_value(w, jnp.asarray(q), sm, ground))
            assert got == pytest.approx(want, abs=1e-15)
        q_pass = jnp.array([0.1, np.pi])
        assert float(impact.guard_value(w, q_pass, 0.01)) == pytest.approx(0.01, abs=1e-15)
    sm = float(impact.default_step_min(DEFAULT_WALKER, 0.2))
    assert sm == pytest.approx(0.1 * 2 * DEFAULT_WALKER.l * np.sin(0.2), rel=1e-15)


def _np_hermite(x0, f0, x1, f1, h, s):
    """Cubic Hermite on [0, h] at s ∈ [0, 1] (written out again for the test)."""
    return (
        (1 + 2 * s) * (1 - s) ** 2 * x0
        + s * (1 - s) ** 2 * h * f0
        + s**2 * (3 - 2 * s) * x1
        + s**2 * (s - 1) * h * f1
    )


def _segment(q_start, dq, ddq, h):
    """A step of a smooth trajectory q(t) = q_start + dq t + ddq t²/2: (x0, f0, x1, f1)."""
    q0, q1 = np.asarray(q_start), np.asarray(q_start) + dq * h + 0.5 * ddq * h**2
    v0, v1 = np.asarray(dq), np.asarray(dq) + ddq * h
    return (
        np.concatenate([q0, v0]),
        np.concatenate([v0, ddq]),
        np.concatenate([q1, v1]),
        np.concatenate([v1, ddq]),
    )


_QB = (0.05, np.pi - 0.04002)  # x_sw ≈ 0.01 m with the foot ≈ 0.3 mm below the ground
_X_A = 2 * DEFAULT_WALKER.l * np.sin(0.2)  # x_sw at the mirror configuration (0.2, π − 0.4)


@pytest.mark.parametrize(
    "q_mid, dq, step_min, branch",
    [
        # the foot comes down on the ground well ahead: the h = 0 branch
        ((0.2, np.pi - 0.4), (1.0, -1.0), 0.01, False),
        # the foot is below the ground and reaches step_min on this step: the x_sw branch
        (_QB, (1.0, -2.0), 0.01, True),
        # the foot comes down while it retracts past step_min (g > 0 at both ends)
        ((0.2, np.pi - 0.4), (1.0, 0.5), _X_A - 1e-4, False),
    ],
)
def test_locate_guard_is_the_first_zero_on_the_interpolant(q_mid, dq, step_min, branch):
    """The located time against brentq on g(hermite(t)) (scipy, xtol 1e-15), both branches,
    and the implicit-function derivative of t_c against central differences."""
    from scipy.optimize import brentq

    w, h = DEFAULT_WALKER, 4e-3
    dq, ddq = np.asarray(dq), np.array([0.3, -0.4])
    seg = _segment(np.asarray(q_mid) - dq * h / 2, dq, ddq, h)  # the crossing near mid-step
    seg = tuple(jnp.asarray(v) for v in seg)
    assert bool(impact.guard_crossed(w, *seg, h, step_min))
    td = impact.locate_guard(w, *seg, 0.0, h, step_min)
    assert bool(td.on_step_min) == branch

    def g_at(t):
        x = _np_hermite(*(np.asarray(v) for v in seg), h, t / h)
        return wp.guard(w, x[:2], step_min)

    ts = np.linspace(0, h, 2001)
    gs = np.array([g_at(t) for t in ts])
    k = int(np.argmax(gs <= 0))  # the first sampled node at or below 0
    assert 0 < k and (gs[-1] > 0) == (step_min > 0.09)  # the retraction: g > 0 at the end
    want = brentq(g_at, ts[k - 1], ts[k], xtol=1e-15, rtol=1e-15)
    assert float(td.t) == pytest.approx(want, abs=1e-12)
    depth = max(0.0, -wp.swing_foot(w, np.asarray(td.x[:2]))[1]) if branch else 0.0
    assert float(td.depth) == pytest.approx(depth, abs=1e-14)

    # dt_c/dx1 by the implicit-function derivative against central differences
    def tc(x1):
        return impact.locate_guard(w, seg[0], seg[1], x1, seg[3], 0.0, h, step_min).t

    grad = np.asarray(jax.grad(tc)(seg[2]))
    eps = 1e-7
    fd = [
        (float(tc(seg[2] + eps * e)) - float(tc(seg[2] - eps * e))) / (2 * eps) for e in np.eye(4)
    ]
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)


def test_check_step_min():
    from jaxacro.errors import InputError

    assert impact.check_step_min(None) is None
    assert impact.check_step_min(0.0, DEFAULT_WALKER, 0.2) == 0.0
    for bad in (-0.01, float("nan"), float("inf"), "x"):
        with pytest.raises(InputError, match="step_min"):
            impact.check_step_min(bad)
    L = float(impact.step_length(DEFAULT_WALKER, 0.2))
    with pytest.raises(InputError, match="step length"):
        impact.check_step_min(L, DEFAULT_WALKER, 0.2)
