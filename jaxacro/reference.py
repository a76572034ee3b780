"""The walking reference: one pseudo-passive, mirror-symmetric step; paper §4, docs/method.md §3.

Pseudo-passive means w = α τ2 + β ≡ 0, i.e. τ2 = −β/α: ξ4 is constant, ξ3 linear in t (constant
horizontal speed of the centre of mass), ξ2 quadratic, and ξ1 follows dξ1 = ξ2/d11. The step of
half inter-leg angle a and duration T starts at q(0) = (−a, π + 2a) and ends at the mirror
configuration q(T) = (a, π − 2a), with ξ4 = −2 ξ3(0)/T so that ξ3(T) = −ξ3(0). The remaining
unknown σ(0) is found by Newton shooting through the differentiable rollout so that
p(q(T)) = p(a, π − 2a).

The step is integrated on the *full* Acrobot model (fixed-step RK4), so that the constancy of ξ4
along it is a check of α and β, not an assumption. It is stored on a dense grid with the vector
field at every node and evaluated anywhere by cubic Hermite interpolation (error O(h⁴)), so a
rollout can evaluate the reference consistently at every integrator stage time.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

from . import coords, errordyn, integrators
from . import validate as V
from .errors import ReferenceStepError
from .model import DEFAULT_PARAMS, Params, dynamics

__all__ = [
    "DEFAULT_A",
    "DEFAULT_T",
    "Reference",
    "Drive",
    "ReferenceSignal",
    "ReferenceStepError",
    "pseudo_passive_torque",
    "pseudo_passive_step",
    "reference_state",
    "reference_xi",
    "reference_torque",
    "mu_samples",
]

DEFAULT_A = 0.546787  # half inter-leg angle [rad], docs/method.md §10
DEFAULT_T = 0.313679  # step duration [s], docs/method.md §10


class Reference(NamedTuple):
    """A reference step sampled on a uniform grid of n+1 nodes over [0, T] (a pytree).

    Fields:
      params: the model it was computed for.
      a, T: half inter-leg angle [rad] and duration [s].
      sigma0: σ(0), the shooting unknown.
      t: node times, shape (n+1,).
      x: states, shape (n+1, 4); dx: dx/dt at the nodes, shape (n+1, 4).
      xi: ξ = T(x), shape (n+1, 4); dxi: dξ/dt = (ξ2/d11, ξ3, ξ4, 0), shape (n+1, 4).
      tau: pseudo-passive torque τ2 = −β/α at the nodes, shape (n+1,).
    """

    params: Params
    a: float
    T: float
    sigma0: float
    t: jax.Array
    x: jax.Array
    dx: jax.Array
    xi: jax.Array
    dxi: jax.Array
    tau: jax.Array

    def drive(self, t) -> Drive:
        """The :class:`ReferenceSignal` drive: ξ_ref(t) by cubic Hermite interpolation
        (:func:`reference_xi`) and w_ref = 0 (the pseudo-passive step, paper §4)."""
        return Drive(reference_xi(self, t), jnp.zeros_like(t))

    def state(self, t) -> jax.Array:
        """x_ref(t), shape (4,) (:func:`reference_state`)."""
        return reference_state(self, t)


class Drive(NamedTuple):
    """The reference at one time: ξ_ref(t), shape (4,), and the feed-forward w_ref(t) (scalar)."""

    xi: jax.Array
    w: jax.Array


@runtime_checkable
class ReferenceSignal(Protocol):
    """A reference trajectory, as the rollouts take it (a pytree, so a new one never
    recompiles): :class:`Reference` (the pseudo-passive step) and the walker's ``Gait``
    satisfy it, and so does any user type with the three members.

    T: the horizon [s]; ``drive(t)``: :class:`Drive` (ξ_ref(t), w_ref(t)) at a scalar time t
    (vmapped over stage times); ``state(t)``: x_ref(t), shape (4,) (the summary's errors).
    """

    @property
    def T(self) -> jax.Array: ...

    def drive(self, t) -> Drive: ...

    def state(self, t) -> jax.Array: ...


def pseudo_passive_torque(p: Params, x):
    """τ2 = −β(x)/α(x): the torque that keeps w = dξ4/dt = 0."""
    a_, b_ = coords.alpha_beta(p, x)
    return -b_ / a_


def _closed_loop(p: Params, x):
    return dynamics(p, x, pseudo_passive_torque(p, x))


def _rk4_path(p: Params, x0, T, n: int):
    """States at n+1 uniform nodes of fixed-step RK4 for the pseudo-passive loop."""
    h = T / n

    def step(x, _):
        k1 = _closed_loop(p, x)
        k2 = _closed_loop(p, x + 0.5 * h * k1)
        k3 = _closed_loop(p, x + 0.5 * h * k2)
        k4 = _closed_loop(p, x + h * k3)
        x_next = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        return x_next, x_next

    _, xs = jax.lax.scan(step, x0, None, length=n)
    return jnp.concatenate([x0[None], xs])


def _initial_state(p: Params, a, T, sigma0):
    q0 = jnp.stack([-a, jnp.pi + 2 * a])
    xi3_0 = coords.to_xi(p, jnp.concatenate([q0, jnp.zeros(2)]))[2]
    xi4 = -2 * xi3_0 / T
    m = coords.phi2(p, q0)
    dq0 = jnp.linalg.solve(m, jnp.stack([sigma0, xi4]))
    return jnp.concatenate([q0, dq0])


def step_args(a, T) -> tuple[float, float]:
    """(a, T) of a step (of the reference or a gait) as floats: 0 < a < π/4, T > 0, finite;
    ReferenceStepError naming the argument otherwise."""
    a = V.number(
        "half inter-leg angle a", a, lo=0.0, hi=np.pi / 4, open_lo=True, open_hi=True,
        what="a finite number in (0, π/4)", error=ReferenceStepError,
    )  # fmt: skip
    T = V.number(
        "step duration T", T, positive=True, what="positive (a finite number > 0)",
        error=ReferenceStepError,
    )  # fmt: skip
    return a, T


def _validate_step(p: Params, a, T, n_steps) -> tuple[float, float, int]:
    """(a, T, n_steps) checked (ReferenceStepError naming the argument), then the step's two
    configurations: inside Lemma 2.1's region and not singular."""
    if not (isinstance(p, Params) or hasattr(p, "to_theta")):
        V.instance("params", p, Params, "a model.Params (or a walker.Walker)")
    a, T = step_args(a, T)
    n_steps = V.count("n_steps", n_steps, lo=16, error=ReferenceStepError)
    for q in ((-a, np.pi + 2 * a), (a, np.pi - 2 * a)):
        q = jnp.asarray(q)
        if not bool(coords.in_lemma_region(q)):
            raise ReferenceStepError(
                f"step configuration q = {tuple(map(float, q))} lies outside the Lemma 2.1 region"
            )
        if abs(float(coords.singularity(p, q))) < 1e-6:
            raise ReferenceStepError(
                f"step configuration q = {tuple(map(float, q))} is singular (s(q) = 0)"
            )
    return a, T, n_steps


def pseudo_passive_step(
    params: Params = DEFAULT_PARAMS,
    a: float = DEFAULT_A,
    T: float = DEFAULT_T,
    n_steps: int = 4096,
    tol: float = 1e-13,
    max_iter: int = 30,
) -> Reference:
    """The mirror-symmetric pseudo-passive step of docs/method.md §3, by Newton shooting on σ(0).

    Args:
      params: model parameters.
      a: half inter-leg angle [rad]: q(0) = (−a, π + 2a), q(T) = (a, π − 2a).
      T: step duration [s].
      n_steps: RK4 steps (the grid has n_steps + 1 nodes).
      tol: tolerance on the shooting residual p(q(T)) − p(a, π − 2a).
      max_iter: Newton iterations before giving up.
    Returns:
      The sampled ``Reference``.
    Raises:
      ReferenceStepError: bad a or T, a singular or out-of-region configuration, or no convergence.
    """
    a, T, n_steps = _validate_step(params, a, T, n_steps)
    tol = V.number("tol", tol, positive=True, error=ReferenceStepError)
    max_iter = V.count("max_iter", max_iter, error=ReferenceStepError)
    p = params
    p_target = float(coords.p_of_q(p, jnp.array([a, np.pi - 2 * a])))

    @jax.jit
    def residual(sigma0):
        x0 = _initial_state(p, a, T, sigma0)
        xs = _rk4_path(p, x0, T, n_steps)
        return coords.p_of_q(p, xs[-1, :2]) - p_target

    res_and_slope = jax.jit(lambda s: jax.jvp(residual, (s,), (jnp.ones_like(s),)))

    # Initial guess: ξ1(T) − ξ1(0) ≈ ∫ ξ2 dt / d11(π) with ξ2 quadratic in t.
    q0 = jnp.array([-a, np.pi + 2 * a])
    xi3_0 = float(coords.to_xi(p, jnp.concatenate([q0, jnp.zeros(2)]))[2])
    xi4 = -2 * xi3_0 / T
    dp = p_target - float(coords.p_of_q(p, q0))
    sigma0 = dp * float(coords.d11(p, np.pi)) / T - xi3_0 * T / 2 - xi4 * T**2 / 6
    for _ in range(max_iter):
        r, slope = res_and_slope(jnp.asarray(sigma0))
        r, slope = float(r), float(slope)
        if not (np.isfinite(r) and np.isfinite(slope)) or slope == 0:
            raise ReferenceStepError(f"shooting for σ(0) broke down (a = {a}, T = {T})")
        sigma0 -= r / slope
        if abs(r) < tol:
            break
    else:
        raise ReferenceStepError(
            f"shooting for σ(0) did not converge (a = {a}, T = {T}, residual {r:.3g})"
        )
    sigma0 = float(sigma0)
    x0 = _initial_state(p, a, T, sigma0)
    xs = _rk4_path(p, x0, T, n_steps)
    if not bool(jnp.all(jnp.isfinite(xs))):
        raise ReferenceStepError(f"the reference step left the regular region (a = {a}, T = {T})")
    taus = jax.vmap(lambda x: pseudo_passive_torque(p, x))(xs)
    dxs, xis, dxis = node_fields(p, xs, taus, jnp.zeros(n_steps + 1))
    return Reference(
        params=p,
        a=a,
        T=T,
        sigma0=sigma0,
        t=jnp.linspace(0.0, T, n_steps + 1),
        x=xs,
        dx=dxs,
        xi=xis,
        dxi=dxis,
        tau=taus,
    )


def node_fields(p, xs, taus, w):
    """dx/dt, ξ = T(x) and dξ/dt = (ξ2/d11, ξ3, ξ4, w) at the nodes of a reference path.

    Args:
      p: model (``Params`` or ``Walker``).
      xs: states, shape (n+1, 4); taus: torques, shape (n+1,); w: dξ4/dt, shape (n+1,).
    Returns:
      (dx, xi, dxi), each of shape (n+1, 4).
    """
    dxs = jax.vmap(lambda x, u: dynamics(p, x, u))(xs, taus)
    xis = jax.vmap(lambda x: coords.to_xi(p, x))(xs)
    dxis = jnp.stack([xis[:, 1] / coords.d11(p, xs[:, 1]), xis[:, 2], xis[:, 3], w], axis=1)
    return dxs, xis, dxis


def mu_along(p, state, T: float, n: int = 279):
    """μ(t) of ``jaxacro.errordyn`` along a reference x_ref(t) = ``state(t)`` at n equidistant
    times over [0, T] (both ends included).

    Returns:
      (t, mu): numpy arrays of shape (n,) and (n, 3).
    """
    n = V.count("n (samples of μ(t))", n, lo=2)
    ts = jnp.linspace(0.0, T, n)
    xs = jax.vmap(state)(ts)
    mus = jax.vmap(lambda x: errordyn.mu(p, x))(xs)
    return np.asarray(ts), np.asarray(mus)


def _hermite(ref: Reference, t, y, dy):
    """Cubic Hermite interpolation of nodes y with slopes dy at scalar t, clipped to [0, T]."""
    return integrators.interpolate(y, dy, ref.T / (ref.t.shape[0] - 1), ref.T, t)


def reference_state(ref: Reference, t):
    """x_ref(t), shape (4,), for scalar t in [0, T] (cubic Hermite between nodes)."""
    V.instance("ref", ref, Reference)
    V.number("t", t)
    return _hermite(ref, t, ref.x, ref.dx)


def reference_xi(ref: Reference, t):
    """ξ_ref(t), shape (4,), for scalar t in [0, T] (cubic Hermite between nodes)."""
    V.instance("ref", ref, Reference)
    V.number("t", t)
    return _hermite(ref, t, ref.xi, ref.dxi)


def reference_torque(ref: Reference, t):
    """τ_ref(t) = −β/α at x_ref(t)."""
    V.instance("ref", ref, Reference)
    return pseudo_passive_torque(ref.params, reference_state(ref, t))


def mu_samples(ref: Reference, n: int = 279):
    """μ(t) at n equidistant times over [0, T] (both ends included).

    Returns:
      (t, mu): numpy arrays of shape (n,) and (n, 3) (:func:`mu_along`).
    """
    V.instance("ref", ref, Reference)
    return mu_along(ref.params, lambda t: reference_state(ref, t), ref.T, n)
