"""Poincaré stability of a gait under the tracking controller: the return map and its Jacobian.

The controller of the paper runs on a clock that restarts at every impact (docs/walking.md §6):

    e = T(x) − ξ_ref(t),   w = w_ref(t) + K e,   τ = (w − β(x))/α(x).

The return map P sends the post-impact state x⁺ of one step to the next post-impact state:
integrate the closed loop from x⁺ until the guard (the swing foot reaches the ground, near t = T),
then apply the impact Δ. Its Jacobian at the gait's x_ref(0) is computed three ways:

(a) ``jax.jacfwd`` through one hybrid step: RK4 steps, then the touchdown time t_c located
    by Newton on the cubic Hermite interpolant of the RK4 step where the guard changes sign,
    made differentiable by the implicit function theorem (the last Newton update
    t_c = t̃ − y_sw(t̃)/ẏ_sw with t̃ and ẏ_sw held constant has exactly the derivative
    −(∂y_sw/∂x⁺)/ẏ_sw at the root);
(b) central finite differences of the same map;
(c) the linear product M = Ξ Φ(T, 0) in ξ-error coordinates: Φ the transition matrix of
    de/dt = (A(μ(t)) + B K) e over the step, and Ξ = DΔ_ξ · (I − ξ̇⁻ ∇y_ξᵀ / (∇y_ξ · ξ̇⁻)), the
    impact Jacobian in ξ coordinates times the saltation factor that moves the impact from the
    clock time T to the guard.

(a) and (b) are 4×4 in x; e = T(x) − ξ_ref(0) at the start of a step, so M_x = DT⁻¹ M DT with
DT = ∂T/∂x at x_ref(0) — the same eigenvalues. One eigenvalue is 0: the image of P lies on the
(three-dimensional) post-impact surface. The gait is locally exponentially stable iff the spectral
radius ρ < 1.

The reference inside the closed loop is the gait's own ODE integrated alongside (same RK4 steps),
so that x⁺ = x_ref(0) is a fixed point of P to rounding.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import coords, errordyn, integrators
from .. import validate as V
from ..errors import SolverError
from ..model import dynamics
from . import impact
from .gait import Gait, gait_state, reference_field, reference_torque_of, step_index, w_ref

__all__ = [
    "PoincareResult",
    "closed_loop_field",
    "return_map",
    "jacobian_autodiff",
    "jacobian_fd",
    "jacobian_linear",
    "xi_jacobian",
    "spectrum",
    "poincare",
]


def closed_loop_field(g: Gait, K):
    """f((x, x_ref), t): the tracking closed loop and the reference ODE side by side.

    τ = (w_ref(t) + K (T(x) − T(x_ref)) − β(x))/α(x); the reference follows τ_ref of the gait.
    """
    V.instance("g", g, Gait, "a gait.Gait (gait.solve_gait)")
    K = V.vector("K", K, 4)
    w = g.walker
    ref = reference_field(w, g.w_coeffs)
    K = jnp.asarray(K, dtype=g.x0.dtype)

    def field(z, t):
        x, xr = z
        e = coords.to_xi(w, x) - coords.to_xi(w, xr)
        tau = reference_torque_of(w, x, w_ref(g.w_coeffs, t) + K @ e)
        return dynamics(w, x, tau), ref(xr, t)

    return field


def _check(g, K, n_steps, lo: int = 1):
    """(g, K, n_steps) of the return map checked (InputError naming the argument); n_steps
    (≥ lo, or None: the gait's grid)."""
    V.instance("g", g, Gait, "a gait.Gait (gait.solve_gait)")
    V.vector("K", K, 4)
    return V.count("n_steps", n_steps, lo=lo, none=True)


def return_map(
    g: Gait, K, x_plus, n_steps: int | None = None, newton_iters: int = 8, step_min=None
):
    """P(x⁺) = Δ(φ(t_c, x⁺)) and the touchdown time t_c (docs/walking.md §6).

    RK4 with n steps over [0, T] continues to 1.5 T; the touchdown is the first step on which
    the guard g = max(h, step_min − x_sw) of docs/walking.md §3 has a downward zero
    (``impact.guard_crossed``), located inside it by ``impact.locate_guard``.

    Args:
      g: the gait; K: gain (4,), u = K e; x_plus: post-impact state (4,).
      n_steps: RK4 steps over [0, T] (default: the gait's own grid).
      newton_iters: Newton iterations for the touchdown time.
      step_min: the guard's minimum step [m]; None: the gait's default 0.1 · 2 l sin a.
    Returns:
      (x_next (4,), t_c); both NaN when there is no touchdown before 1.5 T.
    """
    n_steps, newton_iters = _check(g, K, n_steps), V.count("newton_iters", newton_iters, lo=0)
    x_plus = V.vector("x_plus", x_plus, 4)
    w = g.walker
    n = step_index(g) if n_steps is None else int(n_steps)
    n_total = n + (n + 1) // 2
    field = closed_loop_field(g, K)
    h = g.T / n

    def body(z, k):
        t = k * h
        k1 = field(z, t)  # reused as the first RK4 stage
        return integrators.rk4_step(field, z, t, h, k1), (z[0], k1[0])

    z_end, (xs, fs) = jax.lax.scan(body, (x_plus, g.x0), jnp.arange(n_total, dtype=g.x0.dtype))
    xs = jnp.concatenate([xs, z_end[0][None]])
    fs = jnp.concatenate([fs, field(z_end, n_total * h)[0][None]])
    sm = impact.default_step_min(w, g.a) if step_min is None else step_min
    crossing = jax.vmap(lambda a, fa, b, fb: impact.guard_crossed(w, a, fa, b, fb, h, sm))(
        xs[:-1], fs[:-1], xs[1:], fs[1:]
    )
    found = jnp.any(crossing)
    k = jnp.argmax(crossing)
    td = impact.locate_guard(w, xs[k], fs[k], xs[k + 1], fs[k + 1], k * h, h, sm, 0.0, newton_iters)
    t_c, x_minus = td.t, td.x
    x_next = impact.impact(w, x_minus)[0]
    nan = jnp.full_like(x_next, jnp.nan)
    return jnp.where(found, x_next, nan), jnp.where(found, t_c, jnp.nan)


@functools.partial(jax.jit, static_argnames=("n_steps",))
def _jac_autodiff(g, K, n_steps):
    return jax.jacfwd(lambda x: return_map(g, K, x, n_steps)[0])(g.x0)


@functools.partial(jax.jit, static_argnames=("n_steps",))
def _map_batch(g, K, xs, n_steps):
    return jax.vmap(lambda x: return_map(g, K, x, n_steps)[0])(xs)


def jacobian_autodiff(g: Gait, K, n_steps: int | None = None):
    """∂P/∂x⁺ at x_ref(0) by ``jax.jacfwd`` through the hybrid step, shape (4, 4)."""
    n_steps = _check(g, K, n_steps)
    return np.asarray(_jac_autodiff(g, jnp.asarray(K, dtype=g.x0.dtype), n_steps))


def jacobian_fd(g: Gait, K, eps: float = 1e-6, n_steps: int | None = None):
    """∂P/∂x⁺ at x_ref(0) by central differences with step eps, shape (4, 4)."""
    n_steps, eps = _check(g, K, n_steps), V.number("eps", eps, positive=True)
    d = eps * jnp.eye(4, dtype=g.x0.dtype)
    xs = jnp.concatenate([g.x0[None, :] + d, g.x0[None, :] - d])
    out = _map_batch(g, jnp.asarray(K, dtype=g.x0.dtype), xs, n_steps)
    return np.asarray((out[:4] - out[4:]).T / (2 * eps))


def xi_jacobian(g: Gait, x):
    """DT(x) = ∂ξ/∂x, shape (4, 4)."""
    V.instance("g", g, Gait, "a gait.Gait (gait.solve_gait)")
    x = V.vector("x", x, 4)
    return jax.jacfwd(lambda z: coords.to_xi(g.walker, z))(x)


def jacobian_linear(g: Gait, K, n_steps: int | None = None):
    """M = Ξ Φ(T, 0) in ξ-error coordinates (docs/walking.md §6), shape (4, 4); see ``_linear``.

    n_steps = 0 gives Ξ alone (Φ = I: ``certify.impact_jacobian``)."""
    n_steps = _check(g, K, n_steps, lo=0)
    return np.asarray(_linear(g, jnp.asarray(K, dtype=g.x0.dtype), n_steps))


@functools.partial(jax.jit, static_argnames=("n_steps",))
def _linear(g: Gait, K, n_steps: int | None = None):
    """M = Ξ Φ(T, 0) in ξ-error coordinates (docs/walking.md §6), shape (4, 4).

    Φ: RK4 on dΦ/dt = (A(μ(t)) + B K) Φ, μ(t) = μ(x_ref(t)) from the closed form of
    ``errordyn.mu`` on the Hermite-interpolated gait. Ξ: D(T∘Δ∘T⁻¹) at ξ_ref(T) times the
    saltation factor I − ξ̇⁻ ∇y_ξᵀ/(∇y_ξ · ξ̇⁻), ξ̇⁻ = ξ̇_ref(T), ∇y_ξ = ∇_x y_sw · DT(x_ref(T))⁻¹.
    """
    w = g.walker
    n = step_index(g) if n_steps is None else int(n_steps)
    h = g.T / n
    Kr = jnp.asarray(K, dtype=g.x0.dtype)[None, :]
    B = jnp.asarray(errordyn.B_ERR)

    def field(Phi, t):
        A = errordyn.error_matrices(errordyn.mu(w, gait_state(g, t)))
        return (A + B @ Kr) @ Phi

    step = integrators.rk4(field, h)
    Phi, _ = jax.lax.scan(
        lambda P, k: (step(P, k * h), None), jnp.eye(4, dtype=g.x0.dtype), jnp.arange(n) * 1.0
    )
    i = step_index(g)
    xT, dxiT = g.x[i], g.dxi[i]
    x_plus = impact.impact(w, xT)[0]
    DT_minus, DT_plus = xi_jacobian(g, xT), xi_jacobian(g, x_plus)
    DDelta = jax.jacfwd(lambda x: impact.impact(w, x)[0])(xT)
    J_xi = DT_plus @ DDelta @ jnp.linalg.inv(DT_minus)
    grad_y = jnp.concatenate([jax.grad(lambda q: impact.swing_height(w, q))(xT[:2]), jnp.zeros(2)])
    grad_y_xi = grad_y @ jnp.linalg.inv(DT_minus)
    S = jnp.eye(4) - jnp.outer(dxiT, grad_y_xi) / (grad_y_xi @ dxiT)
    return J_xi @ S @ Phi


def spectrum(M):
    """(ρ, eigenvalues sorted by decreasing modulus) of a square matrix."""
    ev = np.linalg.eigvals(V.matrix("M", M))
    ev = ev[np.argsort(-np.abs(ev), kind="stable")]
    return float(np.max(np.abs(ev))), ev


class PoincareResult(NamedTuple):
    """The return-map Jacobian three ways, all in ξ-error coordinates (4, 4).

    Fields: M_autodiff, M_fd, M_linear; rho_autodiff, rho_fd, rho_linear (spectral radii);
    eigenvalues (of M_autodiff, by decreasing modulus, complex (4,)).
    """

    M_autodiff: np.ndarray
    M_fd: np.ndarray
    M_linear: np.ndarray
    rho_autodiff: float
    rho_fd: float
    rho_linear: float
    eigenvalues: np.ndarray


def poincare(g: Gait, K, n_steps: int | None = None, eps: float = 1e-6) -> PoincareResult:
    """ρ and the eigenvalues of the return map at the gait, three ways (docs/walking.md §6).

    Raises InputError for a bad argument, SolverError when a Jacobian is not finite (no
    touchdown before 1.5 T from a neighbour of x_ref(0): the map is not defined there).
    """
    n_steps, eps = _check(g, K, n_steps), V.number("eps", eps, positive=True)

    def finite(what, M):
        if not np.all(np.isfinite(M)):
            raise SolverError(
                f"the {what} return-map Jacobian is not finite (K = {np.asarray(K).tolist()}): "
                "no touchdown before 1.5 T near x_ref(0); try another gain or more steps"
            )
        return M

    DT = np.asarray(xi_jacobian(g, g.x0))
    DTi = np.linalg.inv(DT)
    Ma = finite("autodiff", DT @ jacobian_autodiff(g, K, n_steps) @ DTi)
    Mf = finite("finite-difference", DT @ jacobian_fd(g, K, eps, n_steps) @ DTi)
    Ml = finite("linearised", jacobian_linear(g, K, n_steps))
    ra, ev = spectrum(Ma)
    return PoincareResult(
        M_autodiff=Ma,
        M_fd=Mf,
        M_linear=Ml,
        rho_autodiff=ra,
        rho_fd=spectrum(Mf)[0],
        rho_linear=spectrum(Ml)[0],
        eigenvalues=ev,
    )
