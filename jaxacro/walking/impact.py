"""The heel-strike impact of a point foot, the relabelling of the legs, and the guard.

Impact (instantaneous, plastic, no slip, no rebound; docs/walking.md §2). In the extended
coordinates q_e = (q1, q2, x_f, y_f) (x_f, y_f the stance-foot position) the free walker has the
mass matrix D_e(q) and the swing foot has the Jacobian E = ∂(swing foot)/∂q_e (2×4). With
q̇_e⁻ = (q̇⁻, 0, 0) and F the ground's impulse on the swing foot,

    D_e (q̇_e⁺ − q̇_e⁻) = Eᵀ F,    E q̇_e⁺ = 0      (the new stance foot stops),

one 6×6 linear solve. The impact is valid when F_y > 0 and the old stance foot leaves the ground
(its velocity (ẋ_f, ẏ_f)⁺ = q̇_e⁺[2:] has ẏ_f > 0). Then the legs swap their roles:

    q⁺ = (q1 + q2 − π, 2π − q2),    q̇⁺ = (q̇1⁺ + q̇2⁺, −q̇2⁺).

Guard (docs/walking.md §3, SPEC §11). With straight legs the swing foot is at ground level, by
geometry, whenever it passes the stance foot (q2 = π, x_sw = 0): a scuff, not a heel strike.
Touchdown is the first downward zero of

    g(q) = max(h(q), step_min − x_sw(q)),   h = y_sw − ground,
    y_sw = l (cos q1 + cos(q1 + q2)),   x_sw = l (sin q1 + sin(q1 + q2)),

i.e. the first moment the swing foot is at or below the ground *and* at least step_min ahead of
the stance foot. Dips below the ground nearer than step_min are scuffs; a foot still below the
ground when it reaches step_min lands there (the x_sw = step_min branch of g). Default step_min:
one tenth of the gait's step length 2 l sin a (``default_step_min``). Inside a fixed-step
integration the zero is located on the step's cubic Hermite interpolant (``locate_guard``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import integrators
from .. import validate as V
from ..errors import InputError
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
    "step_length",
    "default_step_min",
    "check_step_min",
    "guard_value",
    "guard",
    "Touchdown",
    "guard_crossed",
    "locate_guard",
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


def swing_height(w: Walker, q, ground=0.0):
    """h(q) = l cos q1 + l cos(q1 + q2) − ground: the swing foot's height above a footfall at
    height ``ground`` relative to the stance foot (0: level ground)."""
    V.instance("w", w, Walker)
    return w.l * (jnp.cos(q[0]) + jnp.cos(q[0] + q[1])) - ground


def swing_ahead(w: Walker, q):
    """x_sw(q) = l sin q1 + l sin(q1 + q2): how far the swing foot is ahead of the stance foot."""
    V.instance("w", w, Walker)
    return w.l * (jnp.sin(q[0]) + jnp.sin(q[0] + q[1]))


STEP_MIN_FRACTION = 0.1  # default step_min: this fraction of the gait's step length


def step_length(w: Walker, a):
    """2 l sin a: the step length of a gait of half inter-leg angle a [m]."""
    return 2 * w.l * jnp.sin(a)


def default_step_min(w: Walker, a):
    """step_min = 0.1 · 2 l sin a, one tenth of the gait's step length [m] (SPEC §11); ≈ 0.0099 m
    on the default gait (a = 0.2, l = 0.25)."""
    return STEP_MIN_FRACTION * step_length(w, a)


def check_step_min(step_min, w: Walker | None = None, a=None) -> float | None:
    """Validate step_min [m]: None (the gait's default) or finite and ≥ 0, and, when the walker
    and the gait's a are given as numbers, below the step length 2 l sin a. InputError otherwise.

    Returns:
      step_min as a float (None stays None).
    """
    if step_min is None:
        return None
    try:
        v = float(step_min)
    except (TypeError, ValueError):
        raise InputError(f"step_min must be a number of metres, got {step_min!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise InputError(f"step_min must be finite and >= 0 [m], got {step_min!r}")
    if w is not None and a is not None:
        leaves = (w.l, a)
        if not any(isinstance(z, jax.core.Tracer) for z in leaves):
            L = float(step_length(w, a))
            if not v < L:
                raise InputError(
                    f"step_min must be below the gait's step length 2 l sin a = {L:.6g} m, "
                    f"got {v:g}"
                )
    return v


def guard_value(w: Walker, q, step_min, ground=0.0):
    """g(q) = max(h(q), step_min − x_sw(q)) [m]; touchdown is its first downward zero
    (docs/walking.md §3). g > 0 while the foot is above the ground or nearer than step_min."""
    return jnp.maximum(swing_height(w, q, ground), step_min - swing_ahead(w, q))


def guard(w: Walker, x, step_min=0.0, ground=0.0):
    """(height h, armed): the foot touches down when h ≤ 0 while armed (x_sw ≥ step_min)."""
    return swing_height(w, x[:2], ground), swing_ahead(w, x[:2]) >= step_min


class Touchdown(NamedTuple):
    """The located zero of the guard inside one integration step (a pytree).

    Fields:
      t: the touchdown time t_c [s] (scalar).
      x: the pre-impact state x⁻ = x(t_c) on the interpolant, shape (4,).
      on_step_min: the x_sw = step_min branch was active (the foot was below the ground when
        it reached step_min), bool scalar.
      depth: how far below the ground the foot lands [m], max(0, −h(x⁻)); 0 on the h branch.
    """

    t: jax.Array
    x: jax.Array
    on_step_min: jax.Array
    depth: jax.Array


def _newton_root(phi, t0, h, p0, p1, iters: int):
    """A root of phi on [t0, t0 + h] by Newton from the secant guess (iterates kept inside)."""

    def step(t, _):
        v, dv = jax.jvp(phi, (t,), (jnp.ones_like(t),))
        t = t - v / jnp.where(dv == 0, 1.0, dv)
        return jnp.clip(t, t0, t0 + h), None

    guess = t0 + h * jnp.clip(p0 / jnp.where(p0 == p1, 1.0, p0 - p1), 0.0, 1.0)
    return jax.lax.scan(step, guess, None, length=iters)[0]


def _branches(w, x0, f0, x1, f1, t0, h, step_min, ground):
    """The step's interpolant, h(t) and x_sw(t) − step_min on it, and their values at the ends."""

    def state_at(t):
        return integrators.hermite(x0, f0, x1, f1, h, (t - t0) / h)

    def height_at(t):
        return swing_height(w, state_at(t)[:2], ground)

    def ahead_at(t):  # x_sw − step_min: reaches 0 going up
        return swing_ahead(w, state_at(t)[:2]) - step_min

    q0, q1 = x0[:2], x1[:2]
    ends = (
        swing_height(w, q0, ground),
        swing_height(w, q1, ground),
        swing_ahead(w, q0) - step_min,
        swing_ahead(w, q1) - step_min,
    )
    return state_at, height_at, ahead_at, ends


def guard_crossed(w, x0, f0, x1, f1, h, step_min, ground=0.0, newton_iters: int = 4):
    """Whether g = max(h, step_min − x_sw) has a downward zero inside one step [0, h] of the
    trajectory (docs/walking.md §3): g > 0 at its start and g ≤ 0 at its end, or g > 0 at both
    ends but ≤ 0 in between on the Hermite interpolant: the foot comes down while it retracts
    past step_min (h falls through 0 while x_sw − step_min falls through 0 later), or it comes
    out of the ground while it passes step_min (x_sw − step_min rises through 0 while h rises
    through 0 later). Each of those is decided at the root of the first of the two (Newton,
    ``newton_iters``).

    Args:
      w: the walker; x0, f0: state and dx/dt at the step's start; x1, f1: at its end (4,).
      h: step length [s]; step_min, ground: [m].
    Returns:
      bool scalar.
    """
    t0 = jnp.zeros((), dtype=jnp.result_type(x0, float))
    _, height_at, ahead_at, (h0, h1, a0, a1) = _branches(w, x0, f0, x1, f1, t0, h, step_min, ground)
    g0, g1 = jnp.maximum(h0, -a0), jnp.maximum(h1, -a1)
    retract = (h0 > 0) & (h1 <= 0) & (a0 >= 0) & (a1 < 0)
    emerge = (a0 < 0) & (a1 >= 0) & (h0 <= 0) & (h1 > 0)

    def first(t):
        return jnp.where(retract, height_at(t), ahead_at(t))

    p0, p1 = jnp.where(retract, h0, a0), jnp.where(retract, h1, a1)
    t = _newton_root(first, t0, h, p0, p1, newton_iters)
    dip = (retract & (ahead_at(t) >= 0)) | (emerge & (height_at(t) <= 0))
    return (g0 > 0) & ((g1 <= 0) | dip)


def locate_guard(
    w: Walker, x0, f0, x1, f1, t0, h, step_min, ground=0.0, newton_iters: int = 8
) -> Touchdown:
    """The first downward zero of g = max(h, step_min − x_sw) inside one step [t0, t0 + h]
    where :func:`guard_crossed` holds (docs/walking.md §3).

    On the cubic Hermite interpolant through (x0, f0), (x1, f1) (error O(h⁴), as the step) the
    zero is where the later of the two conditions becomes true: the root of h when x_sw ≥
    step_min already holds at it, else the root of x_sw − step_min with the foot below the
    ground. Each root by Newton from the secant guess; the iterations are held constant and the
    last update t_c = t̃ − φ(t̃)/φ̇(t̃) (φ the active branch) carries the implicit-function
    derivative dt_c = −dφ/φ̇.

    Args:
      w: the walker; x0, f0: state and dx/dt at t0; x1, f1: at t0 + h (shape (4,) each).
      t0, h: start and length of the step; step_min: [m]; ground: footfall height [m].
      newton_iters: Newton iterations per branch.
    Returns:
      :class:`Touchdown`.
    """

    state_at, height_at, ahead_at, (h0, h1, a0, a1) = _branches(
        w, x0, f0, x1, f1, t0, h, step_min, ground
    )
    t_h = jnp.where(h0 > 0, _newton_root(height_at, t0, h, h0, h1, newton_iters), t0)
    t_a = jnp.where(a0 < 0, _newton_root(ahead_at, t0, h, a0, a1, newton_iters), t0)
    on_step_min = (a0 < 0) & ((h0 <= 0) | (t_a > t_h))
    t_tilde = jax.lax.stop_gradient(jnp.where(on_step_min, t_a, t_h))

    def active(t):
        return jnp.where(on_step_min, ahead_at(t), height_at(t))

    dphi = jax.lax.stop_gradient(jax.jvp(active, (t_tilde,), (jnp.ones_like(t_tilde),))[1])
    t_c = t_tilde - active(t_tilde) / jnp.where(dphi == 0, 1.0, dphi)  # implicit function thm
    x_c = state_at(t_c)
    depth = jnp.where(on_step_min, jnp.maximum(-swing_height(w, x_c[:2], ground), 0.0), 0.0)
    return Touchdown(t_c, x_c, on_step_min, depth)


def locate_touchdown(w, x0, f0, x1, f1, t0, h, newton_iters: int = 8):
    """(t_c, x⁻): the root of the swing-foot height h = y_sw inside one RK4 step [t0, t0 + h]
    (the h branch of :func:`locate_guard` alone, kept for callers of the earlier guard).

    Args:
      w: the walker; x0, f0: state and dx/dt at t0; x1, f1: at t0 + h (shape (4,) each).
      t0, h: start and length of the step; newton_iters: Newton iterations.
    Returns:
      (t_c, x(t_c)) on the interpolant.
    """
    V.instance("w", w, Walker)
    V.number("h", h, positive=True)
    newton_iters = V.count("newton_iters", newton_iters, lo=0)
    r = locate_guard(w, x0, f0, x1, f1, t0, h, -jnp.inf, 0.0, newton_iters)
    return r.t, r.x
