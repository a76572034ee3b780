"""The heel-strike impact of a point foot, the relabelling of the legs, and the guard.

Impact (instantaneous, plastic, no slip, no rebound; docs/walking.md §2). In the extended
coordinates q_e = (q1, q2, x_f, y_f) (x_f, y_f the stance-foot position) the free walker has the
mass matrix D_e(q) and the swing foot has the Jacobian E = ∂(swing foot)/∂q_e (2×4). With
q̇_e⁻ = (q̇⁻, 0, 0) and F the ground's impulse on the swing foot,

    D_e (q̇_e⁺ − q̇_e⁻) = Eᵀ F,    E q̇_e⁺ = 0      (the new stance foot stops),

one 6×6 linear solve. The impact is valid when F_y > 0 and the old stance foot leaves the ground
(its velocity (ẋ_f, ẏ_f)⁺ = q̇_e⁺[2:] has ẏ_f > 0). Then the legs swap their roles:

    q⁺ = (q1 + q2 − π, 2π − q2),    q̇⁺ = (q̇1⁺ + q̇2⁺, −q̇2⁺).

Guard (docs/walking.md §3): the swing-foot height y_sw(q) = l cos q1 + l cos(q1 + q2) reaches 0
moving down. Straight-legged walkers scuff the ground while the legs pass each other; as in the
compass-gait literature, contact counts only once the guard is armed, i.e. the swing foot is
ahead of the stance foot (x_sw > 0: past mid-step). Inside a fixed-step integration the root is
located on the step's cubic Hermite interpolant (``locate_touchdown``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import integrators
from . import validate as V
from .walker import Walker, positions

__all__ = [
    "Impact",
    "extended_mass_matrix",
    "swing_foot_jacobian",
    "relabel",
    "impact_full",
    "impact",
    "swing_height",
    "swing_ahead",
    "guard",
    "locate_touchdown",
]


def _bodies(w: Walker, qe):
    """(COM positions (3, 2), absolute leg angles (2,)) in extended coordinates."""
    pos = positions(w, qe[:2], foot=qe[2:])
    coms = jnp.stack([pos["stance_com"], pos["hip"], pos["swing_com"]])
    angles = jnp.stack([qe[0], qe[0] + qe[1]])
    return coms, angles


def extended_mass_matrix(w: Walker, q):
    """D_e(q), shape (4, 4): Σ m_i J_iᵀ J_i + I_c Σ j_kᵀ j_k over the bodies of the free walker.

    J_i = ∂(COM of body i)/∂q_e (legs m, hip m_H), j_k = ∂(angle of leg k)/∂q_e. Its upper-left
    2×2 block is D(q) of the pinned model (a test).
    """
    V.instance("w", w, Walker)
    q = V.vector("q", q, 2)
    qe = jnp.concatenate([q, jnp.zeros(2, dtype=jnp.result_type(q, float))])
    J, j = jax.jacfwd(lambda z: _bodies(w, z))(qe)  # (3, 2, 4), (2, 4)
    masses = jnp.stack([w.m, w.m_H, w.m]).astype(J.dtype)
    De = jnp.einsum("i,iak,ial->kl", masses, J, J)
    return De + w.I_c * (j.T @ j)


def swing_foot_jacobian(w: Walker, q):
    """E = ∂(swing foot)/∂q_e, shape (2, 4)."""
    V.instance("w", w, Walker)
    q = V.vector("q", q, 2)
    qe = jnp.concatenate([q, jnp.zeros(2, dtype=jnp.result_type(q, float))])
    return jax.jacfwd(lambda z: positions(w, z[:2], foot=z[2:])["swing_foot"])(qe)


def relabel(x):
    """Swap the legs: (q1 + q2 − π, 2π − q2, q̇1 + q̇2, −q̇2) for x = (q1, q2, q̇1, q̇2)."""
    x = V.vector("x", x, 4)
    return jnp.stack([x[0] + x[1] - jnp.pi, 2 * jnp.pi - x[1], x[2] + x[3], -x[3]])


class Impact(NamedTuple):
    """Everything about one impact (a pytree).

    Fields:
      x_plus: post-impact state in the new labels, shape (4,).
      impulse: (F_x, F_y), the ground's impulse on the new stance foot [N s], shape (2,).
      lift_off: velocity of the old stance foot right after the impact [m/s], shape (2,);
        the impact is consistent when its y-component is positive.
      dq_plus: post-impact q̇ in the old labels, shape (2,).
    """

    x_plus: jax.Array
    impulse: jax.Array
    lift_off: jax.Array
    dq_plus: jax.Array


def impact_full(w: Walker, x_minus) -> Impact:
    """The plastic impact of docs/walking.md §2 at the pre-impact state x⁻ = (q, q̇⁻).

    Solves [[D_e, −Eᵀ], [E, 0]] (q̇_e⁺, F) = (D_e q̇_e⁻, 0), then relabels.
    """
    V.instance("w", w, Walker)
    x_minus = V.vector("x_minus", x_minus, 4)
    q, dq = x_minus[:2], x_minus[2:]
    De = extended_mass_matrix(w, q)
    E = swing_foot_jacobian(w, q)
    dqe = jnp.concatenate([dq, jnp.zeros(2, dtype=De.dtype)])
    kkt = jnp.block([[De, -E.T], [E, jnp.zeros((2, 2), dtype=De.dtype)]])
    sol = jnp.linalg.solve(kkt, jnp.concatenate([De @ dqe, jnp.zeros(2, dtype=De.dtype)]))
    dqe_plus, F = sol[:4], sol[4:]
    x_plus = relabel(jnp.concatenate([q, dqe_plus[:2]]))
    return Impact(x_plus=x_plus, impulse=F, lift_off=dqe_plus[2:], dq_plus=dqe_plus[:2])


def impact(w: Walker, x_minus):
    """Δ: x⁻ ↦ (x⁺, F) — the post-impact state in the new labels and the impulse (F_x, F_y)."""
    r = impact_full(w, x_minus)
    return r.x_plus, r.impulse


def swing_height(w: Walker, q):
    """y_sw(q) = l cos q1 + l cos(q1 + q2), the swing foot's height above the stance foot."""
    V.instance("w", w, Walker)
    return w.l * (jnp.cos(q[0]) + jnp.cos(q[0] + q[1]))


def swing_ahead(w: Walker, q):
    """x_sw(q) = l sin q1 + l sin(q1 + q2): positive once the swing foot has passed mid-step."""
    V.instance("w", w, Walker)
    return w.l * (jnp.sin(q[0]) + jnp.sin(q[0] + q[1]))


def guard(w: Walker, x):
    """(height, armed): touchdown is height = 0 while armed (x_sw > 0) and the foot moves down."""
    return swing_height(w, x[:2]), swing_ahead(w, x[:2]) > 0


def locate_touchdown(w, x0, f0, x1, f1, t0, h, newton_iters: int = 8):
    """(t_c, x⁻): the guard root inside one RK4 step [t0, t0 + h] (docs/walking.md §3).

    The swing-foot height is solved for on the cubic Hermite interpolant of the step through
    (x0, f0) and (x1, f1) (error O(h⁴), as the step), by Newton from the secant guess. The
    iterations are held constant; the last update t_c = t̃ − y_sw(t̃)/ẏ_sw(t̃) carries the
    implicit-function derivative dt_c = −dy_sw/ẏ_sw.

    Args:
      w: the walker; x0, f0: state and dx/dt at t0; x1, f1: at t0 + h (shape (4,) each).
      t0, h: start and length of the step; newton_iters: Newton iterations.
    Returns:
      (t_c, x(t_c)) on the interpolant.
    """
    V.instance("w", w, Walker)
    V.number("h", h, positive=True)
    newton_iters = V.count("newton_iters", newton_iters, lo=0)

    def state_at(t):
        return integrators.hermite(x0, f0, x1, f1, h, (t - t0) / h)

    def height_at(t):
        return swing_height(w, state_at(t)[:2])

    def slope(t):
        return jax.jvp(height_at, (t,), (jnp.ones_like(t),))

    def newton(t, _):
        hgt, dh = slope(t)
        return t - hgt / dh, None

    y0, y1 = swing_height(w, x0[:2]), swing_height(w, x1[:2])
    guess = t0 + h * jnp.clip(y0 / jnp.where(y0 == y1, 1.0, y0 - y1), 0.0, 1.0)
    t_tilde, _ = jax.lax.scan(newton, guess, None, length=newton_iters)
    t_tilde = jax.lax.stop_gradient(t_tilde)
    dh = jax.lax.stop_gradient(slope(t_tilde)[1])
    t_c = t_tilde - height_at(t_tilde) / dh  # implicit function theorem
    return t_c, state_at(t_c)
