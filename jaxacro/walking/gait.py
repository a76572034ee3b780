"""A periodic gait of the walker on level ground, closed through the impact; docs/walking.md §4.

One step of duration T goes from q(0) = (−a, π + 2a) to the guard at the mirror configuration
q(T) = (a, π − 2a) on the full model, with the hip torque

    τ_ref = (w_ref(t) − β(x))/α(x),    w_ref(t) = Σ_k c_k t^k,

so that ξ4 = σ̈ follows dξ4/dt = w_ref(t) exactly (the paper's pseudo-passive step is w_ref ≡ 0;
on level ground the impact loses energy, so w_ref cannot vanish). The cycle closes through the
impact Δ of ``jaxacro.impact``: Δ(x_ref(T)) = x_ref(0). The unknowns z = (q̇(0), c_0 … c_d) solve

    F(z) = (q(T) − (a, π − 2a),  q̇⁺(x(T)) − q̇(0)) = 0          (4 equations)

by Newton through the differentiable RK4 integration when d = 1 (4 unknowns); for d > 1 the
step is the Gauss–Newton SQP step of  min ∫ τ_ref² dt  s.t. F(z) = 0  (the same Newton step on
F when the system is square).

The gait is stored on a uniform grid over [0, (1 + ext) T]: the step itself and, beyond T, the
continuation of the same reference ODE (the swing foot below the ground), so that a rollout whose
touchdown comes late still has a smooth reference. Values between nodes come from cubic Hermite
interpolation with the vector field at the nodes (error O(h⁴)), as for ``jaxacro.reference``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .. import coords, integrators
from .. import validate as V
from ..coords import torque_for as reference_torque_of  # τ = (w − β(x))/α(x)
from ..errors import ReferenceStepError, SolverError
from ..model import dynamics
from ..reference import mu_along, node_fields, pseudo_passive_step, step_args
from ..rollout import Drive
from . import impact
from .walker import DEFAULT_WALKER, Walker

DEFAULT_GAIT_A = 0.2  # half inter-leg angle [rad], docs/walking.md §5
DEFAULT_GAIT_T = 0.5  # step duration [s], docs/walking.md §5

__all__ = [
    "DEFAULT_GAIT_A",
    "DEFAULT_GAIT_T",
    "Gait",
    "w_ref",
    "reference_torque_of",
    "reference_field",
    "solve_gait",
    "gait_state",
    "gait_xi",
    "gait_torque",
    "mu_samples",
    "step_index",
    "diagnostics",
]


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["walker", "a", "T", "x0", "w_coeffs", "t", "x", "dx", "xi", "dxi", "tau"],
    meta_fields=["n_step"],
)
@dataclasses.dataclass(frozen=True)
class Gait:
    """A periodic gait sampled on a uniform grid (an immutable pytree).

    Fields:
      walker: the walker it was computed for.
      a, T: half inter-leg angle [rad] and step duration [s].
      x0: the post-impact state x_ref(0) = Δ(x_ref(T)), shape (4,).
      w_coeffs: (c_0, …, c_d), w_ref(t) = Σ c_k t^k (ascending powers), shape (d+1,).
      t: node times 0, h, 2h, … with h = T/n (node n is t = T; nodes past it continue the
        reference ODE), shape (N+1,).
      x, dx: states and dx/dt at the nodes, shape (N+1, 4).
      tau: τ_ref at the nodes, shape (N+1,).
      xi, dxi: ξ = T(x) and dξ/dt = (ξ2/d11, ξ3, ξ4, w_ref), shape (N+1, 4).
      n_step: the index n of the node t = T (static).
    """

    walker: Walker
    a: float
    T: float
    x0: jax.Array
    w_coeffs: jax.Array
    t: jax.Array
    x: jax.Array
    dx: jax.Array
    tau: jax.Array
    xi: jax.Array
    dxi: jax.Array
    n_step: int

    # the reference protocol of the rollout (``rollout.ReferenceSignal``, shared with the
    # pseudo-passive step): T (a field), drive(t), state(t); so ``rollout.rollout(g.walker, g,
    # K, x0)`` tracks the gait's step without a wrapper

    def drive(self, t) -> Drive:
        """The reference at time t: ``rollout.Drive`` (ξ_ref(t), w_ref(t)), :func:`gait_xi` and
        :func:`w_ref`."""
        return Drive(gait_xi(self, t), w_ref(self.w_coeffs, t))

    def state(self, t) -> jax.Array:
        """x_ref(t), :func:`gait_state`."""
        return gait_state(self, t)


def w_ref(w_coeffs, t):
    """w_ref(t) = Σ_k c_k t^k (Horner)."""
    acc = jnp.zeros_like(jnp.asarray(t, dtype=jnp.result_type(w_coeffs, float)))
    for c in w_coeffs[::-1]:
        acc = acc * t + c
    return acc


def reference_field(w: Walker, w_coeffs):
    """The reference's vector field f(x, t) = dynamics(x, (w_ref(t) − β)/α)."""

    def field(x, t):
        return dynamics(w, x, reference_torque_of(w, x, w_ref(w_coeffs, t)))

    return field


def _path(w: Walker, w_coeffs, x0, h, n: int):
    """RK4 states at the n+1 nodes 0, h, …, n h (``integrators.rk4``)."""
    step = integrators.rk4(reference_field(w, w_coeffs), h)

    def body(x, k):
        x1 = step(x, k * h)
        return x1, x1

    _, xs = jax.lax.scan(body, x0, jnp.arange(n, dtype=x0.dtype))
    return jnp.concatenate([x0[None], xs])


def _q_start(a):
    return jnp.stack([-a, jnp.pi + 2 * a])


def _q_end(a):
    return jnp.stack([a, jnp.pi - 2 * a])


def _split(z):
    return z[:2], z[2:]


def _run(w: Walker, a, T, z, n: int):
    dq0, c = _split(z)
    x0 = jnp.concatenate([_q_start(a), dq0])
    return x0, c, _path(w, c, x0, T / n, n)


def _constraints(w: Walker, a, T, z, n: int):
    """F(z) = (q(T) − (a, π − 2a), q̇⁺(x(T)) − q̇(0)), shape (4,)."""
    x0, _, xs = _run(w, a, T, z, n)
    xT = xs[-1]
    dq_plus = impact.impact(w, xT)[0][2:]
    return jnp.concatenate([xT[:2] - _q_end(a), dq_plus - x0[2:]])


def _torque_residual(w: Walker, a, T, z, n: int):
    """√(trapezoid weights) · τ at the nodes, so that its squared norm is ∫ τ² dt."""
    x0, c, xs = _run(w, a, T, z, n)
    h = T / n
    ts = h * jnp.arange(n + 1)
    taus = jax.vmap(lambda x, t: reference_torque_of(w, x, w_ref(c, t)))(xs, ts)
    wts = jnp.full(n + 1, h).at[0].set(h / 2).at[-1].set(h / 2)
    return jnp.sqrt(wts) * taus


@functools.partial(jax.jit, static_argnames=("n",))
def _newton_data(w, a, T, z, n):
    f = lambda z_: _constraints(w, a, T, z_, n)  # noqa: E731
    return f(z), jax.jacfwd(f)(z)


@functools.partial(jax.jit, static_argnames=("n",))
def _torque_data(w, a, T, z, n):
    r = lambda z_: _torque_residual(w, a, T, z_, n)  # noqa: E731
    return r(z), jax.jacfwd(r)(z)


def solve_gait(
    walker: Walker = DEFAULT_WALKER,
    a: float = DEFAULT_GAIT_A,
    T: float = DEFAULT_GAIT_T,
    degree: int = 1,
    n_steps: int = 1024,
    ext: float = 0.5,
    *,
    tol: float = 1e-12,
    max_iter: int = 40,
) -> Gait:
    """Solves the periodic gait of docs/walking.md §4 by Newton (Gauss–Newton SQP for degree > 1).

    The step's ends are those of ``jaxacro.reference.pseudo_passive_step``; the unknowns z and
    the equations F(z) = 0 are those of the module docstring.

    Args:
      walker: the walker.
      a, T: half inter-leg angle [rad] and duration [s] of the step.
      degree: degree d of w_ref (d ≥ 1; the impact's loss needs w_ref ≠ 0).
      n_steps: RK4 steps over [0, T] (node spacing h = T/n_steps); ext: the grid continues the
        reference ODE to (1 + ext) T.
      tol: tolerance on max |F(z)| (and on the SQP step for d > 1); max_iter: iterations before
        giving up.
    Returns:
      The ``Gait``.
    Raises:
      ReferenceStepError: bad a, T, degree or grid; SolverError: no convergence.
    """
    V.instance("walker", walker, Walker)
    err = ReferenceStepError
    a, T = step_args(a, T)
    degree = V.count("degree of w_ref", degree, error=err)
    n_steps = V.count("n_steps", n_steps, lo=16, error=err)
    ext = V.number("ext", ext, nonneg=True, error=err)
    tol = V.number("tol", tol, positive=True, error=err)
    max_iter = V.count("max_iter", max_iter, error=err)
    # validates a, T and n_steps, and gives the initial velocities (the w ≡ 0 step)
    guess = pseudo_passive_step(walker, a, T, n_steps=max(min(n_steps, 128), 16))
    z = jnp.concatenate([guess.x[0, 2:], jnp.zeros(degree + 1)])
    nz = z.shape[0]
    res = np.inf
    for _ in range(max_iter):
        f, jf = map(np.asarray, _newton_data(walker, a, T, z, n_steps))
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(jf))):
            raise SolverError(f"gait Newton broke down (a = {a}, T = {T}): non-finite residual")
        res = float(np.max(np.abs(f)))
        if nz == 4:
            dz = np.linalg.solve(jf, -f)
        else:
            r, jr = map(np.asarray, _torque_data(walker, a, T, z, n_steps))
            kkt = np.block([[jr.T @ jr, jf.T], [jf, np.zeros((4, 4))]])
            dz = np.linalg.solve(kkt, np.concatenate([-jr.T @ r, -f]))[:nz]
        # damped for safety far from the solution; full steps near it
        step = min(1.0, 2.0 / max(float(np.max(np.abs(dz[:2]))), 1e-300))
        z = z + step * dz
        if res < tol and (nz == 4 or float(np.max(np.abs(dz))) < 1e3 * tol):
            break
    else:
        raise SolverError(
            f"the periodic gait did not converge (a = {a}, T = {T}, degree = {degree}, "
            f"residual {res:.3g})"
        )
    return _sample(walker, a, T, z, n_steps, ext)


def _sample(w: Walker, a: float, T: float, z, n: int, ext: float) -> Gait:
    dq0, c = _split(z)
    x0 = jnp.concatenate([_q_start(a), dq0])
    h = T / n
    n_total = n + int(np.ceil(ext * n))
    xs = _path(w, c, x0, h, n_total)
    if not bool(jnp.all(jnp.isfinite(xs[: n + 1]))):
        raise SolverError(f"the gait left the regular region (a = {a}, T = {T})")
    ts = h * jnp.arange(n_total + 1)
    wts = w_ref(c, ts)
    taus = jax.vmap(lambda x, wt: reference_torque_of(w, x, wt))(xs, wts)
    dxs, xis, dxis = node_fields(w, xs, taus, wts)
    return Gait(
        walker=w,
        a=a,
        T=T,
        x0=x0,
        w_coeffs=c,
        t=ts,
        x=xs,
        dx=dxs,
        xi=xis,
        dxi=dxis,
        tau=taus,
        n_step=n,
    )


def _interp(g: Gait, t, y, dy):
    """Cubic Hermite interpolation of the nodes at scalar t, clipped to the grid."""
    return integrators.interpolate(y, dy, g.t[1] - g.t[0], g.t[-1], t)


def _check_gait_t(g, t) -> None:
    """The arguments (g, t) of ``gait_state`` and friends: a Gait and a real scalar time."""
    V.instance("g", g, Gait, "a gait.Gait (gait.solve_gait)")
    V.number("t", t)


def gait_state(g: Gait, t):
    """x_ref(t), shape (4,), for scalar t in [0, (1 + ext) T]."""
    _check_gait_t(g, t)
    return _interp(g, t, g.x, g.dx)


def gait_xi(g: Gait, t):
    """ξ_ref(t), shape (4,), for scalar t in [0, (1 + ext) T]."""
    _check_gait_t(g, t)
    return _interp(g, t, g.xi, g.dxi)


def gait_torque(g: Gait, t):
    """τ_ref(t) = (w_ref(t) − β)/α at x_ref(t)."""
    _check_gait_t(g, t)
    return reference_torque_of(g.walker, gait_state(g, t), w_ref(g.w_coeffs, t))


def mu_samples(g: Gait, n: int = 279):
    """μ(t) of ``jaxacro.errordyn`` at n equidistant times over [0, T] (both ends included).

    The formulas of the error dynamics hold along any reference (u = w − w_ref).

    Returns:
      (t, mu): numpy arrays of shape (n,) and (n, 3) (``jaxacro.reference.mu_along``).
    """
    V.instance("g", g, Gait)
    return mu_along(g.walker, lambda t: gait_state(g, t), g.T, n)


def step_index(g: Gait) -> int:
    """Index of the node t = T."""
    V.instance("g", g, Gait)
    return g.n_step


def diagnostics(g: Gait, step_min=None) -> dict:
    """What a gait must satisfy, measured (docs/walking.md §4): plain floats and lists.

    Keys: tau_peak, impact_energy_loss (E(x⁻) − E(x⁺)), energy_injected (E(x(T)) − E(x(0)),
    the hip's work over the step), periodicity_residual (max |Δ(x(T)) − x(0)|), impulse {Fx, Fy},
    Fx_over_Fy, lift_off_speed (old stance foot's vertical speed after the impact), scuff_depth
    (deepest dip of the swing foot below the ground while nearer than step_min, ≥ 0),
    early_touchdown (the guard max(h, step_min − x_sw) of docs/walking.md §3 at or below 0 at a
    grid node before T), s_min (min |s(q)|), in_lemma_region (along the whole step),
    swing_foot_speed_down (−dy_sw/dt at T, > 0). step_min [m]: None for the gait's default
    0.1 · 2 l sin a (``impact.default_step_min``).
    """
    from ..model import energy

    V.instance("g", g, Gait)
    w = g.walker
    n = step_index(g)
    xs, ts = g.x[: n + 1], g.t[: n + 1]
    xT = xs[-1]
    r = impact.impact_full(w, xT)
    sm = impact.default_step_min(w, g.a) if step_min is None else step_min
    hts = np.asarray(jax.vmap(lambda x: impact.swing_height(w, x[:2]))(xs))
    ahead = np.asarray(jax.vmap(lambda x: impact.swing_ahead(w, x[:2]))(xs))
    gv = np.asarray(jax.vmap(lambda x: impact.guard_value(w, x[:2], sm))(xs))
    near = ahead < float(sm)
    scuff = float(max(0.0, -np.min(hts[near]))) if np.any(near) else 0.0
    early = bool(np.any(gv[np.asarray(ts) < 0.999 * g.T] <= 0))
    grad_h = jax.grad(lambda q: impact.swing_height(w, q))(xT[:2])
    s = jax.vmap(lambda x: coords.singularity(w, x[:2]))(xs)
    e_minus, e_plus = float(energy(w, xT)), float(energy(w, r.x_plus))
    return {
        "tau_peak": float(jnp.max(jnp.abs(g.tau[: n + 1]))),
        "impact_energy_loss": e_minus - e_plus,
        "energy_injected": e_minus - float(energy(w, xs[0])),
        "periodicity_residual": float(jnp.max(jnp.abs(r.x_plus - g.x0))),
        "impulse": {"Fx": float(r.impulse[0]), "Fy": float(r.impulse[1])},
        "Fx_over_Fy": float(abs(r.impulse[0]) / r.impulse[1]),
        "lift_off_speed": float(r.lift_off[1]),
        "scuff_depth": scuff,
        "early_touchdown": early,
        "swing_foot_speed_down": float(-(grad_h @ xT[2:])),
        "s_min": float(jnp.min(jnp.abs(s))),
        "in_lemma_region": bool(jnp.all(coords.in_lemma_region(xs[:, :2]))),
    }
