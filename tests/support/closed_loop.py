"""The reference closed loop of the tests (no test here): the tracking loop of docs/method.md §7
written with jaxacro's core functions only (``coords.to_xi``, ``coords.alpha_beta``,
``reference.reference_xi``, ``model.dynamics``), independent of the rollout's fused kernel,
integrated by scipy's ``solve_ivp`` (DOP853) at tight tolerance.

    e = T(x) − ξ_ref(t),   τ = clip((w_ref(t) + K e − β(x)) / α(x), ±u_max),   ẋ = f(x, τ).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp

from jaxacro import coords
from jaxacro import reference as R
from jaxacro.model import dynamics

TOL = dict(method="DOP853", rtol=1e-10, atol=1e-12)


def rhs(ref, K, u_max=None, w_ref=None):
    """dx/dt(t, x) of the closed loop on ``ref.params`` as a numpy function for ``solve_ivp``.

    Args:
      ref: the reference step (``jaxacro.reference.Reference``).
      K: gain, shape (4,) (u = K e).
      u_max: saturation level [Nm] or None.
      w_ref: feed-forward t ↦ w_ref(t), or None (0).
    """
    p, K = ref.params, jnp.asarray(K)

    @jax.jit
    def field(t, x):
        e = coords.to_xi(p, x) - R.reference_xi(ref, t)
        a, b = coords.alpha_beta(p, x)
        tau = ((0.0 if w_ref is None else w_ref(t)) + K @ e - b) / a
        if u_max is not None:
            tau = jnp.clip(tau, -u_max, u_max)
        return dynamics(p, x, tau)

    return lambda t, x: np.asarray(field(t, x))


def final_state(field, T: float, x0, **tol) -> np.ndarray:
    """x(T) of ``solve_ivp(field, (0, T), x0)`` (DOP853, rtol 1e-10, atol 1e-12 unless given)."""
    sol = solve_ivp(field, (0.0, T), np.asarray(x0, dtype=float), **(TOL | tol))
    assert sol.success, sol.message
    return sol.y[:, -1]
