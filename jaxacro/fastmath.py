"""Vectorisable float64 sin/cos for the rollout kernel.

Why this exists: on XLA:CPU, ``jnp.sin``/``jnp.cos`` in float64 cost about 20 ns per element
(they do not vectorise), which made them ~80% of the closed-loop rollout time; and a polynomial
written with plain ``jnp`` arithmetic is *duplicated* by XLA's fusion pass into every consumer
fusion (about ten per RK4 stage), which wastes the gain. ``sincos`` below is a pure polynomial
(vectorises to AVX-512) whose result is pinned with ``lax.optimization_barrier`` so it is
computed once per stage. Accuracy: within 1e-15 absolute of ``numpy.sin``/``numpy.cos`` for
|x| ≤ 100 (tested in ``tests/test_montecarlo.py``).

Method: u = x − 2π·round(x / 2π) ∈ [−π, π] (two-part 2π); r = u/2 ∈ [−π/2, π/2]; Taylor
polynomials of sin r to degree 21 and cos r to degree 22 (truncation error < (π/2)^23 / 23!
≈ 1.2e-18); then the double-angle formulas sin u = 2 sin r cos r and
cos u = (cos r − sin r)(cos r + sin r).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

__all__ = ["sincos"]

_INV_TWO_PI = 1.0 / (2.0 * math.pi)
# 2π = _TWO_PI_HI + _TWO_PI_LO (Cody–Waite): _TWO_PI_HI has 32 significant bits, so k·_TWO_PI_HI
# is exact for |k| < 2^20 and the reduction loses nothing to the rounding of 2π.
_TWO_PI_HI = 6.2831853069365025
_TWO_PI_LO = 2.430840202602477e-10
# Taylor coefficients in z = r², highest first (Horner).
_SIN = tuple((-1) ** j / math.factorial(2 * j + 1) for j in range(10, -1, -1))
_COS = tuple((-1) ** j / math.factorial(2 * j) for j in range(11, -1, -1))


def _sincos_poly(x):
    k = jnp.floor(x * _INV_TWO_PI + 0.5)
    u = (x - k * _TWO_PI_HI) - k * _TWO_PI_LO
    r = 0.5 * u
    z = r * r
    ps = _SIN[0]
    for c in _SIN[1:]:
        ps = ps * z + c
    pc = _COS[0]
    for c in _COS[1:]:
        pc = pc * z + c
    sh = r * ps
    return 2.0 * sh * pc, (pc - sh) * (pc + sh)


@jax.custom_jvp
def sincos(x):
    """(sin x, cos x) elementwise, float64, polynomial (see the module docstring).

    Differentiable: the derivative rule is the exact d sin = cos dx, d cos = −sin dx (not the
    derivative of the polynomial), so gradients cost one multiply per output.

    Args:
      x: array of any shape (float64).
    Returns:
      (sin x, cos x), each of the shape of x.
    """
    return jax.lax.optimization_barrier(_sincos_poly(x))


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)
