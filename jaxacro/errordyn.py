"""Error dynamics along the reference step: μ(t) and the LPV matrices A(μ), B; paper (36)–(47).

With e = ξ − ξ_ref, linearising dξ1 = ξ2/d11(φ2(ξ1, ξ3)) along the reference gives

    de1 = μ1 e1 + μ2 e2 + μ3 e3,   de2 = e3,   de3 = e4,   de4 = u,

    μ1 = ξ2 · ∂(1/d11)/∂q2 · ∂φ2/∂ξ1,   μ2 = 1/d11(q2),   μ3 = ξ2 · ∂(1/d11)/∂q2 · ∂φ2/∂ξ3,

where ∂(1/d11)/∂q2 = 2θ3 sin q2 / d11² and (∂φ/∂(ξ1, ξ3)) = Φ1⁻¹ (22). (μ1, μ2, μ3) is the
gradient of ξ2 / d11(φ2(ξ1, ξ3)) with respect to (ξ1, ξ2, ξ3).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import coords
from .model import Params, theta

__all__ = ["mu", "mu_autodiff", "error_matrices", "B_ERR", "controllability"]

# Input matrix of the error system: de4 = u.
B_ERR = np.array([[0.0], [0.0], [0.0], [1.0]])


def mu(p: Params, x):
    """μ = (μ1, μ2, μ3) at a state x on the reference, closed form of paper (45)–(47).

    Args:
      p: parameters.
      x: reference state (q1, q2, dq1, dq2), shape (4,).
    Returns:
      μ, shape (3,).
    """
    th = theta(p)
    q = x[:2]
    m = coords.phi2(p, q)
    d11, d12, r1, r2 = m[0, 0], m[0, 1], m[1, 0], m[1, 1]
    sigma = d11 * x[2] + d12 * x[3]
    s = r2 - r1 * d12 / d11  # det Φ1 = s(q)
    dinv = 2 * th.theta3 * jnp.sin(q[1]) / d11**2  # ∂(1/d11)/∂q2
    # second row of Φ1⁻¹ = (−r1, 1) / det Φ1
    return jnp.stack([sigma * dinv * (-r1 / s), 1.0 / d11, sigma * dinv / s])


def mu_autodiff(p: Params, x):
    """μ by automatic differentiation of ξ2 / d11(φ2(ξ1, ξ3)) through the Newton inverse."""
    xi = coords.to_xi(p, x)

    def f(z):
        q = coords.q_from_xi13(p, z[0], z[2], q2_guess=x[1])
        return z[1] / coords.d11(p, q[1])

    return jax.grad(f)(xi[:3])


def error_matrices(mu_):
    """A(μ) = [[μ1, μ2, μ3, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]], paper (48).

    Args:
      mu_: shape (..., 3) (numpy or jax).
    Returns:
      A, shape (..., 4, 4); B is ``B_ERR`` (4, 1).
    """
    xp = jnp if isinstance(mu_, jax.Array) else np
    mu_ = xp.asarray(mu_)
    z = xp.zeros(mu_.shape[:-1])
    o = xp.ones(mu_.shape[:-1])
    rows = [
        [mu_[..., 0], mu_[..., 1], mu_[..., 2], z],
        [z, z, o, z],
        [z, z, z, o],
        [z, z, z, z],
    ]
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def controllability(mu_):
    """μ1 μ3 + μ2: (A(μ), B) is controllable iff it is non-zero, paper (52)."""
    mu_ = np.asarray(mu_) if not isinstance(mu_, jax.Array) else mu_
    return mu_[..., 0] * mu_[..., 2] + mu_[..., 1]
