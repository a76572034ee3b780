"""Partially linearising coordinates ξ = (p, σ, σ̇, σ̈), paper (10)–(31); docs/method.md §2.

    ξ1 = p(q) = q1 + q2/2 + c·arctan(k·tan(q2/2))       (continuous branch)
    ξ2 = σ    = d11(q2) dq1 + d12(q2) dq2               (angular momentum about the pivot)
    ξ3 = σ̇    = g(θ4 sin q1 + θ5 sin(q1+q2))
    ξ4 = σ̈    = g(θ4 cos q1 + θ5 cos(q1+q2)) dq1 + gθ5 cos(q1+q2) dq2

with dξ1 = ξ2/d11, dξ2 = ξ3, dξ3 = ξ4, dξ4 = α(x) τ2 + β(x).

The paper prints the numerator of c as "2θ2 − θ1 − θ2"; it is θ2 − θ1, so that ∂p/∂q2 = d12/d11.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .model import Params, theta

__all__ = [
    "d11",
    "p_of_q",
    "to_xi",
    "from_xi",
    "q_from_xi13",
    "phi1",
    "phi2",
    "alpha",
    "beta",
    "alpha_beta",
    "torque_for",
    "singularity",
    "in_lemma_region",
    "a_bounds",
    "xi_dot",
]


def d11(p: Params, q2):
    """d11(q2) = θ1 + θ2 + 2θ3 cos q2 (the (1,1) entry of D)."""
    th = theta(p)
    return th.theta1 + th.theta2 + 2 * th.theta3 * jnp.cos(q2)


def _c_k(p: Params):
    th = theta(p)
    s = th.theta1 + th.theta2
    c = (th.theta2 - th.theta1) / jnp.sqrt(s**2 - 4 * th.theta3**2)
    k = jnp.sqrt((s - 2 * th.theta3) / (s + 2 * th.theta3))
    return c, k


def _f(p: Params, q2):
    """p(q) − q1 = q2/2 + c·arctan(k tan(q2/2)) on its continuous branch, paper (12).

    arctan(k tan h) = h + arctan((k−1) sin h cos h / (cos²h + k sin²h)); the second denominator
    is ≥ k > 0, so this form is smooth for every q2 (tan(q2/2) blows up at q2 = π, where the
    Acrobot walks) and coincides with the paper's expression for q2 ∈ (−π, π).
    """
    c, k = _c_k(p)
    branch = 0.5 * q2 + _arctan((k - 1) * jnp.sin(q2) / ((1 + k) + (1 - k) * jnp.cos(q2)))
    return 0.5 * q2 + c * branch


def _arctan(z):
    """arctan z = atan2(z, 1 + 0·z) elementwise (1 + 0·z is an exact 1 for finite z).

    The runtime 1 keeps XLA:CPU from rewriting the atan2 into its vectorised ``atan`` kernel,
    whose 512-bit build (``XLA_FLAGS=--xla_cpu_prefer_vector_width=512``) returns wrong lanes
    (its 8-wide argument is passed in memory but the caller passes a register); atan2 is
    libm's in every vector width. Same values as ``jnp.arctan`` to 1 ulp (where jnp.arctan is
    libm's atan: bitwise on the reference step's nodes), the derivative dz / (1 + z²) to 1 ulp;
    ``tests/lib/test_vector_width.py``.
    """
    return jnp.arctan2(z, 1.0 + 0.0 * z)


def p_of_q(p: Params, q):
    """ξ1 = p(q), paper (12)."""
    return q[0] + _f(p, q[1])


def _xi3(p: Params, q):
    th = theta(p)
    return th.g * (th.theta4 * jnp.sin(q[0]) + th.theta5 * jnp.sin(q[0] + q[1]))


def phi2(p: Params, q):
    """Φ2(q) with (σ, σ̈) = Φ2 dq: [[d11, d12], [g(θ4 c1 + θ5 c12), gθ5 c12]], paper (20)."""
    th = theta(p)
    c2 = jnp.cos(q[1])
    c12 = jnp.cos(q[0] + q[1])
    r1 = th.g * (th.theta4 * jnp.cos(q[0]) + th.theta5 * c12)
    r2 = th.g * th.theta5 * c12
    return jnp.array(
        [[th.theta1 + th.theta2 + 2 * th.theta3 * c2, th.theta2 + th.theta3 * c2], [r1, r2]]
    )


def phi1(p: Params, q):
    """Φ1(q) = ∂(ξ1, ξ3)/∂(q1, q2) = [[1, d12/d11], [Φ2 row 2]], paper (22)."""
    m = phi2(p, q)
    return jnp.array([[1.0 + 0 * m[0, 0], m[0, 1] / m[0, 0]], [m[1, 0], m[1, 1]]])


def singularity(p: Params, q):
    """s(q) = det Φ2 / d11, paper (24); the transform is invertible where s ≠ 0.

    It is also det Φ1 and the derivative of ξ3 along the curve ξ1 = const (see ``q_from_xi13``).
    """
    m = phi2(p, q)
    return (m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]) / m[0, 0]


def to_xi(p: Params, x):
    """T(x) = ξ = (p, σ, σ̇, σ̈), shape (4,)."""
    q, dq = x[:2], x[2:]
    m = phi2(p, q)
    v = m @ dq
    return jnp.stack([p_of_q(p, q), v[0], _xi3(p, q), v[1]])


def q_from_xi13(p: Params, xi1, xi3, q2_guess=jnp.pi, iters: int = 30):
    """Solves (p(q), ξ3(q)) = (ξ1, ξ3) for q = (q1, q2) by Newton's method.

    q1 = ξ1 − f(q2) eliminates q1 exactly (p(q) = q1 + f(q2)), leaving the scalar equation
    r(q2) = ξ3(ξ1 − f(q2), q2) − ξ3 = 0 whose derivative is exactly s(q) (24). Newton runs a fixed
    number of iterations (jit/vmap friendly, differentiable by unrolling); its step is clipped to
    0.5 rad to stay in the basin. Callers check the residual (see ``from_xi``).
    """

    def body(_, q2):
        q1 = xi1 - _f(p, q2)
        q = jnp.stack([q1, q2])
        r = _xi3(p, q) - xi3
        step = jnp.clip(r / singularity(p, q), -0.5, 0.5)
        return q2 - step

    q2 = jax.lax.fori_loop(0, iters, body, jnp.asarray(q2_guess, dtype=jnp.result_type(xi1, float)))
    return jnp.stack([xi1 - _f(p, q2), q2])


def from_xi(p: Params, xi, q2_guess=jnp.pi, iters: int = 30):
    """T⁻¹: ξ ↦ x. (q1, q2) by Newton (``q_from_xi13``), then dq = Φ2⁻¹ (ξ2, ξ4), paper (25).

    Only valid where s(q) ≠ 0; the returned state can be checked with ``to_xi``.
    """
    q = q_from_xi13(p, xi[0], xi[2], q2_guess, iters)
    m = phi2(p, q)
    det = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    dq1 = (m[1, 1] * xi[1] - m[0, 1] * xi[3]) / det
    dq2 = (m[0, 0] * xi[3] - m[1, 0] * xi[1]) / det
    return jnp.stack([q[0], q[1], dq1, dq2])


def alpha_beta(p: Params, x):
    """(α(x), β(x)) with dξ4/dt = α τ2 + β, paper (19); closed form.

    α = det Φ2 / det D. β is the drift part: d(Φ2 row 2)/dt · dq + Φ2 row 2 · D⁻¹(−C dq − G).
    """
    th = theta(p)
    q1, q2, dq1, dq2 = x[0], x[1], x[2], x[3]
    g = th.g
    c1, s1 = jnp.cos(q1), jnp.sin(q1)
    c2, s2 = jnp.cos(q2), jnp.sin(q2)
    c12, s12 = jnp.cos(q1 + q2), jnp.sin(q1 + q2)
    d11_ = th.theta1 + th.theta2 + 2 * th.theta3 * c2
    d12 = th.theta2 + th.theta3 * c2
    d22 = th.theta2
    det_d = d11_ * d22 - d12**2
    r1 = g * (th.theta4 * c1 + th.theta5 * c12)
    r2 = g * th.theta5 * c12
    alpha_ = (d11_ * r2 - d12 * r1) / det_d
    h = th.theta3 * s2
    f1 = h * (2 * dq1 * dq2 + dq2**2) + g * (th.theta4 * s1 + th.theta5 * s12)
    f2 = -h * dq1**2 + g * th.theta5 * s12
    ddq1 = (d22 * f1 - d12 * f2) / det_d
    ddq2 = (d11_ * f2 - d12 * f1) / det_d
    w12 = dq1 + dq2
    beta_ = -g * th.theta4 * s1 * dq1**2 - g * th.theta5 * s12 * w12**2 + r1 * ddq1 + r2 * ddq2
    return alpha_, beta_


def alpha(p: Params, x):
    """α(x) = det Φ2 / det D, paper (19)."""
    return alpha_beta(p, x)[0]


def beta(p: Params, x):
    """β(x), the drift of dξ4/dt, paper (19)."""
    return alpha_beta(p, x)[1]


def torque_for(p: Params, x, w):
    """τ2 = (w − β(x))/α(x): the hip torque that makes dξ4/dt = w, paper (19) solved for τ2
    (the walking gait's reference torque; w = 0 gives the pseudo-passive torque −β/α)."""
    al, be = alpha_beta(p, x)
    return (w - be) / al


def xi_dot(p: Params, xi, w):
    """The ξ-chain ξ̇ = (ξ2/d11(q2), ξ3, ξ4, w), with q2 = φ2(ξ1, ξ3); paper (21)."""
    q = q_from_xi13(p, xi[0], xi[2])
    return jnp.stack([xi[1] / d11(p, q[1]), xi[2], xi[3], w])


def in_lemma_region(q):
    """The Lemma 2.1 region: q1 ∈ (−π/2, π/2) and q1 + q2 ∈ (π/2, 3π/2)."""
    q12 = q[..., 0] + q[..., 1]
    return (jnp.abs(q[..., 0]) < jnp.pi / 2) & (q12 > jnp.pi / 2) & (q12 < 3 * jnp.pi / 2)


def a_bounds(p: Params):
    """(a_min, a_max) with a_min ≤ 1/d11(q2) ≤ a_max for every q2, paper (26)–(31)."""
    th = theta(p)
    s = th.theta1 + th.theta2
    return 1.0 / (s + 2 * th.theta3), 1.0 / (s - 2 * th.theta3)
