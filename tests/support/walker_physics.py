"""Independent numpy physics of the two-leg walker for the tests (written from the bodies, not
from jaxacro's formulas): body positions and velocities in absolute leg angles, angular momentum,
kinetic energy, the Euler–Lagrange dynamics derived by hand, and an impact map from the two
conservation laws of the compass-gait literature.

Absolute angles: φ1 = q1 (stance leg, foot → hip), φ2 = q1 + q2 (swing leg, hip → foot), both
clockwise from the upward vertical: e(φ) = (sin φ, cos φ). Counter-clockwise angular velocity of
a leg is −φ̇; the planar cross product is r × v = r_x v_y − r_y v_x.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp


def e(phi):
    return np.array([np.sin(phi), np.cos(phi)])


def de(phi):
    return np.array([np.cos(phi), -np.sin(phi)])


def cross(r, v):
    return r[0] * v[1] - r[1] * v[0]


def bodies(w, phi1, phi2, dphi1, dphi2, foot=(0.0, 0.0)):
    """[(mass, inertia, position, velocity, ω_ccw)] of stance leg, hip, swing leg; swing foot.

    φ1: stance leg from its foot to the hip; φ2: swing leg from the hip to its foot.
    """
    foot = np.asarray(foot, dtype=float)
    a = w.l - w.b
    hip = foot + w.l * e(phi1)
    v_hip = w.l * dphi1 * de(phi1)
    out = [
        (w.m, w.I_c, foot + a * e(phi1), a * dphi1 * de(phi1), -dphi1),
        (w.m_H, 0.0, hip, v_hip, 0.0),
        (w.m, w.I_c, hip + w.b * e(phi2), v_hip + w.b * dphi2 * de(phi2), -dphi2),
    ]
    return out, hip + w.l * e(phi2)


def angular_momentum(bs, point):
    """Σ m (r − p) × v + I ω over the bodies."""
    return sum(m * cross(r - point, v) + inertia * om for m, inertia, r, v, om in bs)


def kinetic(bs):
    return sum(0.5 * m * v @ v + 0.5 * inertia * om**2 for m, inertia, r, v, om in bs)


def linear_momentum(bs):
    return sum(m * v for m, inertia, r, v, om in bs)


def bodies_of_state(w, x, foot=(0.0, 0.0)):
    """Bodies for a state x = (q1, q2, dq1, dq2) in jaxacro's relative coordinates."""
    x = np.asarray(x, dtype=float)
    return bodies(w, x[0], x[0] + x[1], x[2], x[2] + x[3], foot)


def impact_conservation(w, x_minus):
    """x⁺ (new labels) from angular momentum about the impact point (whole walker) and about the
    hip (trailing leg), both conserved; the unknowns are the new absolute rates (ψ̇1, ψ̇2)."""
    bs, p = bodies_of_state(w, x_minus)
    hip = bs[1][2]
    H_total = angular_momentum(bs, p)
    H_trail = angular_momentum(bs[:1], hip)  # the old stance leg
    q1p = x_minus[0] + x_minus[1] - np.pi  # new stance leg, foot → hip
    psi2 = x_minus[0] + np.pi  # new swing leg, hip → foot

    def hs(d1, d2):
        b2, _ = bodies(w, q1p, psi2, d1, d2, foot=p)
        return np.array([angular_momentum(b2, p), angular_momentum(b2[2:], b2[1][2])])

    A = np.stack([hs(1.0, 0.0), hs(0.0, 1.0)], axis=1)
    d1, d2 = np.linalg.solve(A, np.array([H_total, H_trail]))
    return np.array([q1p, 2 * np.pi - x_minus[1], d1, d2 - d1])


def ddq(w, x, tau):
    """q̈ from the Euler–Lagrange equations in absolute angles (derived by hand).

    KE = ½[J1 φ̇1² + J2 φ̇2² + 2 k cos(φ1 − φ2) φ̇1 φ̇2], PE = g(P1 cos φ1 + P2 cos φ2), with
    J1 = I_c + m a² + (m_H + m) l², J2 = I_c + m b², k = m l b, P1 = m a + (m_H + m) l, P2 = m b;
    the hip torque does virtual work τ (δφ2 − δφ1).
    """
    a = w.l - w.b
    J1 = w.I_c + w.m * a**2 + (w.m_H + w.m) * w.l**2
    J2 = w.I_c + w.m * w.b**2
    k = w.m * w.l * w.b
    P1, P2 = w.m * a + (w.m_H + w.m) * w.l, w.m * w.b
    p1, p2 = x[0], x[0] + x[1]
    d1, d2 = x[2], x[2] + x[3]
    D = p1 - p2
    M = np.array([[J1, k * np.cos(D)], [k * np.cos(D), J2]])
    rhs = np.array(
        [
            -tau - k * np.sin(D) * d2**2 + w.g * P1 * np.sin(p1),
            tau + k * np.sin(D) * d1**2 + w.g * P2 * np.sin(p2),
        ]
    )
    a1, a2 = np.linalg.solve(M, rhs)
    return np.array([a1, a2 - a1])


def tau_for_w(w, x, w_value):
    """The hip torque that makes dξ4/dt = w_value, ξ4 = r(q)·q̇ with
    r = g(P1 cos q1 + P2 cos(q1+q2), P2 cos(q1+q2)); q̈ is affine in τ (``ddq``)."""
    a = w.l - w.b
    P1, P2 = w.m * a + (w.m_H + w.m) * w.l, w.m * w.b
    q1, q12 = x[0], x[0] + x[1]
    dq = np.asarray(x[2:])
    r = w.g * np.array([P1 * np.cos(q1) + P2 * np.cos(q12), P2 * np.cos(q12)])
    dr = w.g * np.array(
        [-P1 * np.sin(q1) * dq[0] - P2 * np.sin(q12) * dq.sum(), -P2 * np.sin(q12) * dq.sum()]
    )
    a0 = ddq(w, x, 0.0)
    alpha = r @ (ddq(w, x, 1.0) - a0)
    beta = dr @ dq + r @ a0
    return (w_value - beta) / alpha


def w_ref(c, t):
    """w_ref(t) = Σ c_k t^k (ascending powers)."""
    return sum(ck * t**k for k, ck in enumerate(c))


def gait_field(w, c):
    """dx/dt(t, x) of the gait's own loop: the hip torque that makes dξ4/dt = w_ref(t)."""

    def f(t, x):
        return np.concatenate([x[2:], ddq(w, x, tau_for_w(w, x, w_ref(c, t)))])

    return f


def tracking_field(w, c, K, to_xi, u_max=None, plant=None):
    """dz/dt(t, z) of the tracking loop with its reference alongside, z = (x, x_ref) (8,):
    τ = clip(τ_for_w(x, w_ref(t) + K e), ±u_max), e = T(x) − T(x_ref) (``to_xi``: x ↦ ξ). The
    controller and the reference use the model w; the state x moves with ``plant`` (default w)."""
    u = np.inf if u_max is None else u_max
    p = w if plant is None else plant

    def f(t, z):
        x, xr = z[:4], z[4:]
        wt = w_ref(c, t)
        e = np.asarray(to_xi(x)) - np.asarray(to_xi(xr))
        tau = float(np.clip(tau_for_w(w, x, wt + K @ e), -u, u))
        return np.concatenate([x[2:], ddq(p, x, tau), xr[2:], ddq(w, xr, tau_for_w(w, xr, wt))])

    return f


def swing_foot(w, q):
    """The swing foot's position (stance foot at the origin), from the bodies."""
    return bodies(w, q[0], q[0] + q[1], 0.0, 0.0)[1]


def guard(w, q, step_min, ground=0.0):
    """SPEC §11: max(foot height above the footfall, step_min − foot's distance ahead)."""
    x_f, y_f = swing_foot(w, q)
    return max(y_f - ground, step_min - x_f)


def impact_forces(w, x_minus, x_plus):
    """(F, v): the ground's impulse on the new stance foot (the change of linear momentum) and
    the old stance foot's velocity right after the impact, both (2,)."""
    before, _ = bodies_of_state(w, x_minus)
    after, _ = bodies_of_state(w, x_plus)
    F = linear_momentum(after) - linear_momentum(before)
    phi2, dphi2 = x_plus[0] + x_plus[1], x_plus[2] + x_plus[3]
    return F, after[1][3] + w.l * dphi2 * de(phi2)


def impact_ok(w, x_minus, x_plus):
    """The ground's impulse (linear momentum change) pushes up and the old stance foot lifts."""
    F, v_old_foot = impact_forces(w, x_minus, x_plus)
    return F[1] > 0 and v_old_foot[1] > 0


def first_touchdown(w, sol, step_min, ground=0.0):
    """The first time the swing foot is at or below the ground and ≥ step_min ahead, from a
    dense solve_ivp solution with the two events "height" (h falls through 0) and "ahead"
    (x_f − step_min rises through 0): the first event of either kind at which the other
    condition holds (found this way, a short window of both is not stepped over). None if none.
    """
    cand = []
    for t in sol.t_events[0]:
        if swing_foot(w, sol.sol(t)[:2])[0] >= step_min:
            cand.append(t)
    for t in sol.t_events[1]:
        if swing_foot(w, sol.sol(t)[:2])[1] - ground <= 0:
            cand.append(t)
    return min(cand) if cand else None


def hybrid_walk(w, f, x0, x_ref0, t_end, step_min, n_steps, rtol=1e-11, atol=1e-11):
    """Event-located hybrid walk: per step, solve_ivp (DOP853) of the tracking loop
    z = (x, x_ref) (``tracking_field``) from (x⁺, x_ref(0)) to the first zero of the SPEC §11
    guard (:func:`first_touchdown`) or |q1| = π/2 (fall), then the conservation-law impact.

    Returns:
      (xs (k+1, 4) post-impact states, t_c (k,), x_minus (k, 4), reason: "ok", "fell",
      "no_touchdown" or "bad_impact"), k the steps completed.
    """

    def height(t, z):
        return swing_foot(w, z[:2])[1]

    def ahead(t, z):
        return swing_foot(w, z[:2])[0] - step_min

    def fell(t, z):
        return np.pi / 2 - abs(z[0])

    height.direction, ahead.direction = -1, 1
    fell.terminal = True
    xs, tcs, xms = [np.asarray(x0, dtype=float)], [], []
    for _ in range(n_steps):
        z0 = np.concatenate([xs[-1], np.asarray(x_ref0, dtype=float)])  # the clock restarts
        sol = solve_ivp(
            f,
            (0.0, t_end),
            z0,
            events=[height, ahead, fell],
            method="DOP853",
            rtol=rtol,
            atol=atol,
            dense_output=True,
        )
        t_c = first_touchdown(w, sol, step_min)
        if t_c is None:
            why = "fell" if sol.t_events[2].size else "no_touchdown"
            return np.array(xs), np.array(tcs), np.array(xms), why
        x_minus = sol.sol(t_c)[:4]
        x_plus = impact_conservation(w, x_minus)
        if not impact_ok(w, x_minus, x_plus):
            return np.array(xs), np.array(tcs), np.array(xms), "bad_impact"
        tcs.append(t_c)
        xms.append(x_minus)
        xs.append(x_plus)
    return np.array(xs), np.array(tcs), np.array(xms), "ok"
