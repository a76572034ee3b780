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


def tracking_field(w, c, K, to_xi, u_max=None):
    """dz/dt(t, z) of the tracking loop with its reference alongside, z = (x, x_ref) (8,):
    τ = clip(τ_for_w(x, w_ref(t) + K e), ±u_max), e = T(x) − T(x_ref) (``to_xi``: x ↦ ξ)."""
    u = np.inf if u_max is None else u_max

    def f(t, z):
        x, xr = z[:4], z[4:]
        wt = w_ref(c, t)
        e = np.asarray(to_xi(x)) - np.asarray(to_xi(xr))
        tau = float(np.clip(tau_for_w(w, x, wt + K @ e), -u, u))
        return np.concatenate([x[2:], ddq(w, x, tau), xr[2:], ddq(w, xr, tau_for_w(w, xr, wt))])

    return f
